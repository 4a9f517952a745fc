#!/usr/bin/env python
"""Ship trained policies into the package from the command line: :mod:`agents.harness.shipping`.

Usage and options: ``python scripts/ship_policy.py --help``.
"""

from __future__ import annotations

import sys

from agents.harness.shipping import main

if __name__ == "__main__":
    sys.exit(main())
