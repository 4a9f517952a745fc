#!/usr/bin/env python
"""The quadrotor's brake backups: each backup set's invariance and drift, and what each certifies.

The measurement is :func:`agents.harness.brake_study.run` (its docstring says what it does);
DECISIONS.md#quadrotor-backups quotes it.

Usage::

    python scripts/quadrotor_brakes.py
    python scripts/quadrotor_brakes.py --set-states 2000 --states 1000
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import torch

from agents.harness.brake_study import BrakeStudyConfig, run
from agents.harness.config_cli import parse_config

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (one torch thread, as measured); returns the process exit code."""
    torch.set_num_threads(1)
    run(parse_config(BrakeStudyConfig, argv, doc=__doc__))
    return 0


if __name__ == "__main__":
    sys.exit(main())
