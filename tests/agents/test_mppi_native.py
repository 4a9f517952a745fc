"""MPPI on the generated kernel (agents/native_planner.py): equal to the torch backend, seeded, and its fallback."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import wrappers.cbf.compiler as compiler
from agents.mppi import MPPI, MPPIConfig
from agents.native_planner import NativeUnavailableError
from safe_nav_envs.tasks import UnicycleTask


@pytest.mark.parametrize("env_id", ["SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"])
def test_native_mppi_equals_torch_in_closed_loop(env_id: str) -> None:
    """The same noise (the same generator), the samples' costs in C: the plans equal to rounding for 10 steps."""
    env = gym.make(env_id)
    ref, native = MPPI.from_env(env), MPPI.from_env(env, MPPIConfig(backend="native"))
    assert native.backend == "native" and native.native_error is None
    obs, info = env.reset(seed=0)
    ref.reset(0)
    native.reset(0)
    for _ in range(10):
        u_ref, u = ref.act(obs, info), native.act(obs, info)
        np.testing.assert_allclose(u, u_ref, atol=1e-8, rtol=0)
        torch.testing.assert_close(native.last_plan, ref.last_plan, atol=1e-8, rtol=0)
        obs, _, _, _, info = env.step(u_ref)


def test_native_mppi_is_seed_deterministic(closed_loop: Callable[..., Any]) -> None:
    env_id = "SafeNav/Unicycle-v0"
    runs = [closed_loop(env_id, MPPI.from_env(gym.make(env_id), MPPIConfig(backend="native")), 3)[1] for _ in range(2)]
    assert np.array_equal(runs[0], runs[1])


def test_native_mppi_without_a_compiler_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_compiler() -> list[str]:
        raise NativeUnavailableError("no C compiler found (set $CC, or install cc/gcc)")

    monkeypatch.setattr(compiler, "_compiler", no_compiler)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        agent = MPPI(UnicycleTask(), MPPIConfig(backend="native", samples=16))
    assert agent.backend == "torch" and "no C compiler" in (agent.native_error or "")
    x = np.array([-0.7, 0.1, 0.05])
    agent.reset(1)
    ref = MPPI(UnicycleTask(), MPPIConfig(samples=16, backend="torch"))
    ref.reset(1)
    np.testing.assert_array_equal(agent.act(x), ref.act(x))


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"backend": "gpu"}, "backend must be one of"),
        ({"backend": "native", "compile": True}, "compile=False"),
        ({"backend": "native", "dtype": torch.float32}, "float64"),
    ],
)
def test_bad_native_mppi_configurations_are_refused(fields: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MPPIConfig(**fields)
