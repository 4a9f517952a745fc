#!/usr/bin/env python
"""Train an SB3 policy on a SafeNav env from the command line: :mod:`agents.harness.training`.

Usage and options: ``python scripts/train_rl.py --help``.
"""

from __future__ import annotations

import sys

from agents.harness.training import main

if __name__ == "__main__":
    sys.exit(main())
