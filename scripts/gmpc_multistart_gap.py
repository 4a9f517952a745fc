#!/usr/bin/env python
"""GMPC's closed-loop optimality gap against IPOPT, single start and multi-start, on the same starts.

A thin CLI over :mod:`agents.harness.optimality_gap` (the options are
:class:`~agents.harness.optimality_gap.GapConfig`'s fields): runs the reference
(``IPOPT``) and the GMPC variants per task, caches each run as JSON under
``--out`` and prints the Markdown report (DECISIONS.md#gmpc-multi-start).

Usage::

    python scripts/gmpc_multistart_gap.py --episodes 20 --variants single,backup+p2 --out /tmp/gap
    python scripts/gmpc_multistart_gap.py --tasks unicycle --variants single,p4 --gmpc-overrides max_iterations=40
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from agents.harness.config_cli import parse_config
from agents.harness.optimality_gap import GapConfig, gap_report, run_gap

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    cfg = parse_config(GapConfig, argv, doc=__doc__)
    runs = run_gap(cfg, progress=lambda line: print(line, flush=True))
    print()
    print(gap_report(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
