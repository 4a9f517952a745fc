"""Controllers behind one :class:`Agent` protocol: GMPC, MPPI, NLP MPC (IPOPT), RL policies, stress-test nominals.

The experiment harness that runs them (episodes, records, comparison, figures, CLI) is :mod:`agents.harness`.
"""

from agents.base import Agent, ReportsStatus
from agents.gmpc import GMPC, GMPCConfig, GMPCStats
from agents.mppi import MPPI, MPPIConfig, MPPIStats
from agents.nlp import NLPMPC, NLPMPCConfig, NLPMPCStats
from agents.nominal import NominalAgent, NominalConfig
from agents.policy import PolicyAgent, PolicySpec, list_policies, load_policy, load_policy_file, load_run

__all__ = ["Agent", "ReportsStatus"]
__all__ += ["PolicyAgent", "PolicySpec", "list_policies", "load_policy", "load_policy_file", "load_run"]
__all__ += ["GMPC", "MPPI", "GMPCConfig", "GMPCStats", "MPPIConfig", "MPPIStats", "NominalAgent", "NominalConfig"]
__all__ += ["NLPMPC", "NLPMPCConfig", "NLPMPCStats"]
