"""Smoothed costs (agents/smoothing.py): the transform, its torch evaluation, and the planners that use it."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
import torch

from agents.gmpc import GMPC, GMPCConfig
from agents.planning import PenalisedCost
from agents.smoothing import SmoothedCosts, smoothed
from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask


def test_the_transform_rounds_every_root_and_absolute_value() -> None:
    a, b = sp.symbols("a b", real=True)
    e2 = sp.Float(1e-4)
    assert smoothed(sp.sqrt(a**2 + b**2), 1e-2) == sp.sqrt(a**2 + b**2 + e2)
    assert smoothed(1 / sp.sqrt(a**2 + 1), 1e-2) == 1 / sp.sqrt(a**2 + 1 + e2)
    assert smoothed(sp.Abs(a - b), 1e-2) == sp.sqrt((a - b) ** 2 + e2)
    assert smoothed(a**2 + sp.sin(b), 1e-2) == a**2 + sp.sin(b)  # nothing to smooth
    assert smoothed(sp.sqrt(a), 0.0) == sp.sqrt(a)


def test_the_smoothed_distance_cost_is_the_known_one_and_follows_the_goal() -> None:
    """The SafeNav running cost ``||p - goal||`` becomes ``sqrt(||p - goal||^2 + eps^2)``, at any goal."""
    task = QuadrotorRoomTask()
    costs = SmoothedCosts(task, 1e-2)
    x = torch.randn(4, 3, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    u = torch.randn(4, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for goal in (task.goal.clone(), torch.tensor([0.3, 1.4], dtype=torch.float64)):
        task.goal = goal
        d = task.position(x) - goal
        torch.testing.assert_close(costs.running_cost(x, u), torch.sqrt((d * d).sum(-1) + 1e-4), rtol=0, atol=1e-14)
    # a constant terminal cost (zero for the SafeNav tasks) still has the batch's shape
    assert costs.terminal_cost(x).shape == (4, 3)
    assert float(costs.terminal_cost(x).abs().max()) == 0.0
    # within eps of the exact cost everywhere, and the difference is largest at the goal
    exact = task.running_cost(x, u)
    assert float((costs.running_cost(x, u) - exact).max()) <= 1e-2
    at_goal = torch.cat((task.goal, torch.zeros(4, dtype=torch.float64)))
    assert float(costs.running_cost(at_goal, u[0, 0])) == pytest.approx(1e-2, abs=1e-15)


def test_a_smoothed_cost_has_a_gradient_at_the_goal() -> None:
    task = UnicycleTask()
    x = torch.tensor([0.5, 0.0, 0.3], dtype=torch.float64, requires_grad=True)  # on the goal
    u = torch.zeros(1, dtype=torch.float64)
    (g,) = torch.autograd.grad(SmoothedCosts(task, 1e-2).running_cost(x, u), x)
    assert torch.isfinite(g).all() and float(g.abs().max()) == 0.0  # the smoothed cone's tip is a minimum


@pytest.mark.parametrize("eps", [-1e-3, float("nan"), float("inf")])
def test_a_bad_smoothing_is_refused(eps: float) -> None:
    with pytest.raises(ValueError, match="cost_smoothing must be finite and >= 0"):
        GMPCConfig(cost_smoothing=eps)
    with pytest.raises(ValueError, match="cost_smoothing must be finite and >= 0"):
        PenalisedCost.for_task(UnicycleTask(), cost_smoothing=eps)
    with pytest.raises(ValueError, match="eps must be finite and > 0"):
        SmoothedCosts(UnicycleTask(), 0.0 if eps < 0 else eps)


def test_a_cost_the_tracer_cannot_take_is_a_clear_error() -> None:
    class Branching(UnicycleTask):
        def running_cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            if float(x.sum()) > 0:  # data-dependent control flow: not traceable
                return x[..., 0]
            return x[..., 1]

    with pytest.raises(ValueError, match=r"cost smoothing: cannot trace task\.running_cost"):
        SmoothedCosts(Branching(), 1e-2)


@pytest.mark.parametrize("name", ["unicycle", "quadrotor"])
def test_gmpc_minimises_the_smoothed_cost_on_both_backends(name: str) -> None:
    """GMPC's objective is the smoothed one (torch backend = native kernel), and zero smoothing is the exact cost."""
    task = {"unicycle": UnicycleTask, "quadrotor": QuadrotorRoomTask}[name]()
    native = GMPC(task, GMPCConfig(cost_smoothing=1e-2))
    ref = GMPC(task, GMPCConfig(cost_smoothing=1e-2, backend="torch"))
    assert native.backend == "native", native.native_error
    rng = np.random.default_rng(3)
    x = torch.as_tensor(np.stack([task.sample_initial_state(rng) for _ in range(5)]))
    z = torch.randn(5, 20 * task.nu, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    assert native._kernel is not None
    f, g = native._kernel.value_gradient(x, z, 20, "tanh")
    f_ref, g_ref = ref._value_and_grad(z, x)
    np.testing.assert_allclose(f, f_ref.numpy(), rtol=1e-12, atol=0)
    np.testing.assert_allclose(g, g_ref.numpy(), rtol=1e-10, atol=1e-13)
    exact = GMPC(task, GMPCConfig(backend="torch"))
    f_exact, _ = exact._value_and_grad(z, x)
    assert bool((f_ref > f_exact).all())  # every smoothed stage costs more than its exact one
    with torch.no_grad():
        z_ref, c_ref, ev_ref, it_ref = ref._solve(x, torch.zeros_like(z))
    z_n, c_n, ev, it = native._solve(x, torch.zeros_like(z))
    assert ev == ev_ref and it.tolist() == it_ref.tolist()
    np.testing.assert_allclose(c_n.numpy(), c_ref.numpy(), rtol=1e-9)
    torch.testing.assert_close(native._to_plan(z_n), ref._to_plan(z_ref), atol=1e-6, rtol=0)
