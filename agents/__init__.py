"""Controllers behind one :class:`Agent` protocol: GMPC, MPPI, NLP MPC (IPOPT), RL policies, stress controllers.

The experiment harness that runs them (episodes, records, comparison, figures, CLI) is :mod:`agents.harness`.
"""

import warnings
from typing import Any

from agents.base import Agent, ReportsStatus
from agents.gmpc import GMPC, GMPCConfig, GMPCStats
from agents.mppi import MPPI, MPPIConfig, MPPIStats
from agents.nlp import NLPMPC, NLPMPCConfig, NLPMPCStats
from agents.policy import PolicyAgent, PolicySpec, list_policies, load_policy, load_policy_file, load_run
from agents.stress_agent import StressAgent, StressAgentConfig

__all__ = ["Agent", "ReportsStatus"]
__all__ += ["PolicyAgent", "PolicySpec", "list_policies", "load_policy", "load_policy_file", "load_run"]
__all__ += ["GMPC", "MPPI", "GMPCConfig", "GMPCStats", "MPPIConfig", "MPPIStats", "StressAgent", "StressAgentConfig"]
__all__ += ["NLPMPC", "NLPMPCConfig", "NLPMPCStats"]

_RENAMED = {"NominalAgent": "StressAgent", "NominalConfig": "StressAgentConfig"}


def __getattr__(name: str) -> Any:
    """``NominalAgent`` / ``NominalConfig``: the old names of the stress controllers' agent, kept one release."""
    if name in _RENAMED:
        warnings.warn(f"agents.{name} is deprecated: use agents.{_RENAMED[name]}", DeprecationWarning, stacklevel=2)
        return globals()[_RENAMED[name]]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
