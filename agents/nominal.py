"""Deprecated: the stress controllers' agent moved to :mod:`agents.stress_agent` (kept one release).

``NominalAgent`` is :class:`~agents.stress_agent.StressAgent` and ``NominalConfig`` is
:class:`~agents.stress_agent.StressAgentConfig`; importing them from here warns.
"""

from __future__ import annotations

import warnings
from typing import Any

from agents import stress_agent

__all__: list[str] = []  # deprecated names only, served by __getattr__

_RENAMED = {"NominalAgent": "StressAgent", "NominalConfig": "StressAgentConfig"}


def __getattr__(name: str) -> Any:
    if name in _RENAMED:
        warnings.warn(
            f"agents.nominal.{name} is deprecated: use agents.{_RENAMED[name]}", DeprecationWarning, stacklevel=2
        )
        return getattr(stress_agent, _RENAMED[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
