"""``SafetyFilterConfig.certified_nominal``: the one-step gatekeeper, the nominal input for one step and then a backup.

Where the QP of the chosen backup's conditions would change the nominal input, the nominal input is applied
unchanged if its next state is certified (by any backup); the guarantee is the verification's, so every state of
the closed loop stays certified under nominal inputs nobody designed.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from safe_nav_envs.tasks.unicycle import UnicycleTask
from wrappers import BatchSafetyFilter, CBFSafetyFilter, SafetyFilterConfig
from wrappers.cbf.filter import SafetyFilter


def _filter(config: SafetyFilterConfig | None = None) -> tuple[SafetyFilter, UnicycleTask]:
    env = gym.make("SafeNav/Unicycle-v0")
    return CBFSafetyFilter(env, config=config).filter, env.unwrapped.task  # type: ignore[attr-defined]


def _step(task: UnicycleTask, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return task.step(torch.as_tensor(x), torch.as_tensor(u, dtype=torch.float64)).numpy()


def test_a_nominal_input_the_qp_would_change_passes_when_its_next_state_is_certified() -> None:
    """(-0.5, 0, 0) head-on, straight on: the next state (0.45 m out) is certified (the turns certify from 0.4122 m)."""
    flt, task = _filter()
    qp_only, _ = _filter(SafetyFilterConfig(certified_nominal=False))
    x, u_nom = np.array([-0.5, 0.0, 0.0]), np.array([0.0])
    u_qp, qp = qp_only.filter(x, u_nom)
    assert qp.active and u_qp[0] > 0  # the chosen (left) backup's conditions bind
    u, res = flt.filter(x, u_nom)
    assert res.status == "certified_nominal" and not res.active and res.fallback == "none" and not res.infeasible
    assert u.tolist() == [0.0]
    assert task.certifier().lowest(_step(task, x[None], u[None]))[0] >= 0


def test_a_nominal_input_whose_next_state_is_uncertified_is_corrected() -> None:
    """(-0.43, 0, 0) head-on, 2 cm outside where the turns stop certifying: straight on leaves the certified set."""
    flt, task = _filter()
    x, u_nom = np.array([-0.43, 0.0, 0.0]), np.array([0.0])
    assert task.certifier().lowest(_step(task, x[None], u_nom[None]))[0] < 0
    u, res = flt.filter(x, u_nom)
    assert res.status != "certified_nominal" and res.active and u[0] != 0.0
    assert task.certifier().lowest(_step(task, x[None], u[None]))[0] >= 0


@pytest.mark.parametrize("nominal", ["random", "adversarial"])
def test_the_closed_loop_stays_certified_under_nominals_nobody_designed(nominal: str) -> None:
    """200 certified starts of the stress box, 30 steps of uniform-random or turn-into-the-obstacle inputs."""
    flt, task = _filter()
    batch = BatchSafetyFilter(flt)
    rng = np.random.default_rng(7)
    low, high = task.certified_box()
    cert = task.certifier()
    x = rng.uniform(low, high, (4000, 3))
    x = x[cert.lowest(x) >= 0][:200]
    assert len(x) == 200
    passed = 0
    for _ in range(30):
        if nominal == "random":
            u_nom = rng.uniform(task.u_low.numpy(), task.u_high.numpy(), (len(x), task.nu))
        else:
            u_nom = task.adversarial_input(torch.as_tensor(x)).numpy()
        u, res = batch.filter(x, u_nom)
        passed += int(np.sum(res.status == "certified_nominal"))
        x = _step(task, x, u)
        assert (cert.lowest(x) >= 0).all()
        assert (task.safety(torch.as_tensor(x)).numpy() > 0).all()
    assert passed > 0  # the rule was exercised


def test_certified_nominal_must_be_a_bool() -> None:
    with pytest.raises(ValueError, match="certified_nominal must be a bool, got 1"):
        SafetyFilterConfig(certified_nominal=1)  # type: ignore[arg-type]
