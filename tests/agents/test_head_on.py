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


def _closest_approach(method: str, x0: tuple[float, float, float], steps: int = 40) -> tuple[float, float, int]:
    """Lowest ``l(x)``, the closest distance to the goal and the filter's interventions over one episode of
    ``method`` from ``x0``."""
    agent, env = build(parse_method(method), get_profile("unicycle"))
    obs, info = env.reset(seed=0, options={"initial_state": np.array(x0)})
    agent.reset(seed=0)
    low, near, interventions = np.inf, np.inf, 0
    for _ in range(steps):
        obs, _, _, _, info = env.step(agent.act(obs, info))
        low, near = min(low, info["safety_margin"]), min(near, info["distance_to_goal"])
        interventions += bool(info.get("cbf_active", False))
    env.close()
    return low, near, interventions


@pytest.mark.parametrize("method", [pytest.param("GMPC-CBF", marks=pytest.mark.slow), "MPPI-CBF", "adversarial-CBF"])
def test_head_on_starts_stay_out_of_the_obstacle(method: str) -> None:
    for x0 in HEAD_ON:
        low, _, _ = _closest_approach(method, x0)
        assert low > 0.0, (method, x0, low)


def test_gmpc_cbf_passes_exactly_head_on_and_comes_as_near_the_goal_as_the_optimum() -> None:
    """Issue 12's bar (the filter does not turn GMPC-CBF away from the goal on the symmetry line), at the optimum.

    With the single left-turn backup the filter bent GMPC's plan there over many steps (closest approach to
    the goal 0.11-0.13 m, DECISIONS.md#filter-aware-penalty). Now the filter breaks the symmetry with one
    corrected step and leaves the rest to GMPC's own plans. Those are solved to the optimum of the task's
    cost (DECISIONS.md#gmpc-unicycle-optimum), whose closed loop orbits the goal just outside the 0.1 m goal
    radius: from (-0.8, 0, 0) IPOPT-CBF, the same problem with hard constraints, comes 0.125 m near it and
    GMPC-CBF 0.114 m (the 20-iteration GMPC of earlier runs, short of the optimum, 0.022 m).
    """
    for x0 in HEAD_ON:
        low, near, interventions = _closest_approach("GMPC-CBF", x0)
        assert low > 0.0, (x0, low)
        assert interventions <= 2, (x0, interventions)
        assert near <= 0.125, (x0, near)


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
