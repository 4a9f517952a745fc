#!/usr/bin/env python
"""The safety filter's stress suite from the command line: :mod:`agents.harness.stress_suite`.

Usage and options: ``python scripts/stress_filter.py --help`` (generated from
:class:`agents.harness.stress_suite.StressSuiteConfig`).
"""

from __future__ import annotations

import sys

from agents.harness.stress_suite import main

if __name__ == "__main__":
    sys.exit(main())
