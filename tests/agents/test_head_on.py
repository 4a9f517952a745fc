"""Exact head-on unicycle starts (the symmetry line, where the eq. 9 barrier's L_g vanishes) with the default filter.

Issue 12's regression: from these starts the GMPC-CBF of the comparison and a straight-driving nominal went
through the obstacle with the paper's barrier; with the backup-set filter every one stays out.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.harness.comparison import build, parse_method
from safe_nav_envs import get_profile

torch.set_num_threads(1)

HEAD_ON = [(-1.0, 0.0, 0.0), (-0.8, 0.0, 0.0), (-0.6, 0.0, 0.0), (-0.5, 0.0, 0.0), (-0.45, 0.0, 0.0)]


def _closest_approach(method: str, x0: tuple[float, float, float], steps: int = 40) -> tuple[float, float]:
    """Lowest ``l(x)`` and distance to the goal over one episode of ``method`` from ``x0``."""
    agent, env = build(parse_method(method), get_profile("unicycle"))
    obs, info = env.reset(seed=0, options={"initial_state": np.array(x0)})
    agent.reset(seed=0)
    low, near = np.inf, np.inf
    for _ in range(steps):
        obs, _, _, _, info = env.step(agent.act(obs, info))
        low, near = min(low, info["safety_margin"]), min(near, info["distance_to_goal"])
    env.close()
    return low, near


@pytest.mark.parametrize("method", [pytest.param("GMPC-CBF", marks=pytest.mark.slow), "MPPI-CBF", "adversarial-CBF"])
def test_head_on_starts_stay_out_of_the_obstacle(method: str) -> None:
    for x0 in HEAD_ON:
        low, _ = _closest_approach(method, x0)
        assert low > 0.0, (method, x0, low)


def test_gmpc_cbf_reaches_the_goal_from_exactly_head_on() -> None:
    """Issue 12's bar: from (-0.8, 0, 0) GMPC-CBF (the comparison's settings) still reaches the goal region.

    With the single left-turn backup the filter bent GMPC's plan there (closest approach
    0.11-0.13 m, DECISIONS.md#filter-aware-penalty); with the several backups and the plan
    certificate GMPC's own penalty passes (0.022 m, DECISIONS.md#gmpc-cbf-plain-penalty).
    """
    low, near = _closest_approach("GMPC-CBF", (-0.8, 0.0, 0.0))
    assert low > 0.0
    assert near < get_profile("unicycle").goal_radius, near


def test_straight_nominal_is_turned_away_head_on() -> None:
    """The nominal that drives straight (zero turn rate), through the wrapper."""
    import gymnasium as gym

    from wrappers import CBFSafetyFilter

    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False))
    paper = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False, barrier_form="paper"))
    for x0 in HEAD_ON:
        lows = []
        for e in (env, paper):
            _, info = e.reset(options={"initial_state": np.array(x0)})
            low = np.inf
            for _ in range(40):
                _, _, _, _, info = e.step(np.zeros(1, dtype=np.float32))
                low = min(low, info["safety_margin"])
            lows.append(low)
        assert lows[0] > 0.0, (x0, lows)
        assert lows[1] < 0.0, (x0, lows)  # the contrast: the paper's barrier has no authority on the line
