"""The generated planner kernel (agents/native_planner.py) against the eager torch planner it is generated from.

Values and gradients of Problem 4's cost equal torch autograd's to rounding; the native GMPC solve
equals the torch batched L-BFGS (the same iterations and evaluations, the plan to the solver's own
sensitivity: the torch reference moves by as much from a ``1e-15`` relative change of the state,
DECISIONS.md#gmpc-native); the torch fallback with a warning when there is no compiler; bad
configurations refused.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
import wrappers.cbf.compiler as compiler
from agents.gmpc import GMPC, GMPCConfig
from agents.native_planner import NativeUnavailableError, build_planner_kernel
from agents.planning import PenalisedCost, shift_plan
from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from safe_nav_envs.tasks.base import TaskModel

TASKS: dict[str, Callable[[], TaskModel]] = {"unicycle": UnicycleTask, "quadrotor": QuadrotorRoomTask}
ENVS = {"unicycle": "SafeNav/Unicycle-v0", "quadrotor": "SafeNav/QuadrotorRoom-v0"}


def _states(task: TaskModel, n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.as_tensor(np.stack([task.sample_initial_state(rng) for _ in range(n)]))


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


@pytest.mark.parametrize("name", sorted(TASKS))
def test_values_and_gradients_equal_torch_autograd(name: str) -> None:
    task = TASKS[name]()
    agent = GMPC(task)
    kernel = build_planner_kernel(agent.cost)
    x = _states(task, 6)
    gen = torch.Generator().manual_seed(1)
    z = 1.5 * torch.randn(6, 20 * task.nu, dtype=torch.float64, generator=gen)
    f_ref, g_ref = agent._value_and_grad(z, x)  # autograd through tanh, rollout and penalised cost
    f, g = kernel.value_gradient(x, z, 20, "tanh")
    assert _relative(f, f_ref.numpy()) < 1e-10
    assert _relative(g, g_ref.numpy()) < 1e-10
    # in the inputs themselves (the identity reparametrisation), and the batched values entry
    U = agent._to_plan(z).requires_grad_(True)
    cost, _ = agent.cost(x, U)
    (dU,) = torch.autograd.grad(cost.sum(), U)
    f_u, g_u = kernel.value_gradient(x, U.detach().reshape(6, -1), 20, "identity")
    assert _relative(f_u, cost.detach().numpy()) < 1e-10
    assert _relative(g_u, dU.reshape(6, -1).numpy()) < 1e-10
    # with a reparametrisation slope per input, for both squashes
    slope = np.linspace(0.5, 3.0, task.nu)
    for reparam in ("tanh", "sin"):
        sloped = GMPC(task, GMPCConfig(reparam=reparam, reparam_slope=tuple(slope)))  # type: ignore[arg-type]
        f_ref, g_ref = sloped._value_and_grad(z, x)
        f, g = kernel.value_gradient(x, z, 20, reparam, slope)
        assert _relative(f, f_ref.numpy()) < 1e-10
        assert _relative(g, g_ref.numpy()) < 1e-10
    with pytest.raises(ValueError, match=rf"slope must be a C-contiguous float64 array of shape \({task.nu},\)"):
        kernel.value_gradient(x, z, 20, "tanh", np.ones(task.nu + 1))
    plans = U.detach().unsqueeze(0).expand(6, 6, 20, task.nu).contiguous()  # every plan from every state
    with torch.no_grad():
        want = agent.cost(x.unsqueeze(1), plans)[0]
    assert _relative(kernel.values(x, plans), want.numpy()) < 1e-10


@pytest.mark.parametrize(("line_search", "sloped"), [("lowest", False), ("first", False), ("first", True)])
@pytest.mark.parametrize("name", sorted(TASKS))
def test_native_solve_equals_the_torch_batched_solve(name: str, line_search: str, sloped: bool) -> None:
    """Both line-search rules; under ``"first"`` the kernel evaluates only the trials up to the accepted one.

    ``sloped``: a reparametrisation slope per input (``GMPCConfig.reparam_slope``) on both backends.
    """
    task = TASKS[name]()
    slope = tuple(float(v) for v in np.linspace(0.5, 3.0, task.nu)) if sloped else ()
    cfg = GMPCConfig(line_search=line_search, reparam_slope=slope)  # type: ignore[arg-type]
    ref, native = GMPC(task, cfg), GMPC(task, GMPCConfig(**{**cfg.__dict__, "backend": "native"}))
    assert native.backend == "native" and native.native_error is None
    x = _states(task, 8, seed=2)
    z0 = 0.5 * torch.randn(8, 20 * task.nu, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        z_ref, f_ref, ev_ref, it_ref = ref._solve(x, z0)
    z, f, ev, it = native._solve(x, z0)
    assert ev == ev_ref
    assert it.tolist() == it_ref.tolist()
    assert _relative(f.numpy(), f_ref.numpy()) < 1e-9
    # The plans to the solver's sensitivity (1e-8 on the unicycle, a few 1e-8 on the quadrotor).
    torch.testing.assert_close(native._to_plan(z), ref._to_plan(z_ref), atol=1e-6, rtol=0)


def test_native_closed_loop_equals_torch_on_the_unicycle(closed_loop: Callable[..., Any]) -> None:
    """A whole episode, action for action (the quadrotor's solves are too sensitive to rounding for this)."""
    env_id = ENVS["unicycle"]
    env = gym.make(env_id)
    s_ref, a_ref, _ = closed_loop(env_id, GMPC.from_env(env), 0)
    native = GMPC.from_env(env, GMPCConfig(backend="native"))
    s, a, _ = closed_loop(env_id, native, 0)
    assert a.shape == a_ref.shape
    np.testing.assert_allclose(a, a_ref, atol=1e-8, rtol=0)
    np.testing.assert_allclose(s, s_ref, atol=1e-8, rtol=0)
    assert native.stats.fallbacks == 0 and native.stats.solves == len(a)


@pytest.mark.parametrize("name", sorted(TASKS))
def test_native_plan_keeps_the_torch_bookkeeping(name: str) -> None:
    task = TASKS[name]()
    ref, native = GMPC(task), GMPC(task, GMPCConfig(backend="native"))
    x = _states(task, 1, seed=4)[0].numpy()
    u_ref, u = ref.act(x), native.act(x)
    assert u.dtype == np.float64 and u.shape == (task.nu,)
    np.testing.assert_allclose(u, u_ref, atol=1e-6, rtol=0)
    assert native.stats.last_iterations == ref.stats.last_iterations
    assert native.stats.last_evaluations == ref.stats.last_evaluations
    assert native.stats.start_wins == ref.stats.start_wins == [1]
    assert native.last_trajectory.shape == ref.last_trajectory.shape == (1, 21, task.nx)
    # batches through plan(), the warm start carried over (a second quadrotor solve amplifies the first's
    # rounding to ~1e-6, as a 1e-15 change of the state does to the torch reference)
    xb = _states(task, 3, seed=5)
    torch.testing.assert_close(native.plan(xb), ref.plan(xb), atol=1e-6, rtol=0)
    torch.testing.assert_close(native.plan(xb), ref.plan(xb), atol=1e-4, rtol=0)
    assert native.stats.solves == ref.stats.solves == 3
    # the stateless solve from given plans
    U0 = ref.last_plan
    U_n, c_n = native.solve(xb, U0)
    U_r, c_r = ref.solve(xb, U0)
    torch.testing.assert_close(U_n, U_r, atol=1e-6, rtol=0)
    assert _relative(c_n.numpy(), c_r.numpy()) < 1e-9


@pytest.mark.parametrize("name", sorted(TASKS))
def test_multi_start_runs_on_the_native_kernel(name: str) -> None:
    """With a reparametrisation slope where the task has more than one input (the clamp is on ``|s Z|``)."""
    task = TASKS[name]()
    slope = (1.0, 3.0) if task.nu == 2 else ()
    cfg = GMPCConfig(initial_plans=("shifted", "centre"), perturbed_starts=2, reparam_slope=slope)
    ref, native = GMPC(task, cfg), GMPC(task, GMPCConfig(**{**cfg.__dict__, "backend": "native"}))
    x = _states(task, 2, seed=6)
    torch.testing.assert_close(native.plan(x), ref.plan(x), atol=1e-6, rtol=0)
    assert native.stats.last_starts == ref.stats.last_starts
    # the second solve starts from the shifted plans, clamped on both backends alike
    torch.testing.assert_close(native.plan(x), ref.plan(x), atol=1e-5, rtol=0)
    if slope:
        z0 = ref._clamp_latent(torch.full((1, 20 * task.nu), 10.0, dtype=torch.float64))
        torch.testing.assert_close(z0.view(20, task.nu)[0], cfg.warm_start_clamp / torch.tensor(slope).double())


@pytest.mark.parametrize("name", sorted(TASKS))
def test_the_kernels_backup_plan_is_the_torch_rollout(name: str) -> None:
    """The multi-start's ``"backup"`` start in C equals :func:`agents.planning.backup_plan` (NaN rows too)."""
    from agents.planning import backup_plan

    task = TASKS[name]()
    cfg = GMPCConfig(initial_plans=("shifted", "centre", "backup"))
    native, ref = GMPC(task, cfg), GMPC(task, GMPCConfig(**{**cfg.__dict__, "backend": "torch"}))
    kernel = native._kernel
    assert kernel is not None and kernel.has_backup_plan, native.native_error
    x = torch.cat((_states(task, 12, seed=4), torch.full((1, task.nx), float("nan"), dtype=torch.float64)))
    got = kernel.backup_plan(x, 20, native._low, native._high)
    want = backup_plan(task, x, 20, native._low, native._high).numpy()
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[:-1], want[:-1], rtol=0, atol=1e-12)
    torch.testing.assert_close(native._backup_start(x), ref._backup_start(x), rtol=0, atol=1e-10)
    xs = x[:3]
    torch.testing.assert_close(native.plan(xs), ref.plan(xs), atol=1e-6, rtol=0)
    assert native.stats.last_starts == ref.stats.last_starts


def test_a_kernel_without_a_backup_controller_refuses_a_backup_plan(lq_task: Any) -> None:
    kernel = build_planner_kernel(PenalisedCost.for_task(lq_task, None, None))
    assert not kernel.has_backup_plan
    with pytest.raises(ValueError, match="no backup controller"):
        kernel.backup_plan(np.zeros((1, lq_task.nx)), 5, np.zeros(lq_task.nu), np.ones(lq_task.nu))


def test_no_compiler_falls_back_to_torch_with_a_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    def no_compiler() -> list[str]:
        raise NativeUnavailableError("no C compiler found (set $CC, or install cc/gcc)")

    monkeypatch.setattr(compiler, "_compiler", no_compiler)
    task = UnicycleTask()
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        agent = GMPC(task, GMPCConfig(backend="native", max_iterations=5))
    assert agent.backend == "torch" and "no C compiler" in (agent.native_error or "")
    x = _states(task, 1, seed=7)[0].numpy()
    np.testing.assert_array_equal(agent.act(x), GMPC(task, GMPCConfig(max_iterations=5, backend="torch")).act(x))


@pytest.mark.parametrize("line_search", ["lowest", "first"])
@pytest.mark.parametrize("name", ["unicycle", pytest.param("quadrotor", marks=pytest.mark.slow)])
def test_the_filter_aware_penalty_equals_torch(name: str, line_search: str) -> None:
    """``penalty_on="backup"``: the generated backup certificate's cost and gradient, and the solve, equal torch's."""
    task = TASKS[name]()
    cfg = GMPCConfig(penalty_on="backup", max_iterations=10, line_search=line_search)  # type: ignore[arg-type]
    ref, native = GMPC(task, cfg), GMPC(task, GMPCConfig(**{**cfg.__dict__, "backend": "native"}))
    assert native.backend == "native", native.native_error
    kernel = native._kernel
    assert kernel is not None
    x = _states(task, 6, seed=8)
    z = 1.5 * torch.randn(6, 20 * task.nu, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    f_ref, g_ref = ref._value_and_grad(z, x)
    f, g = kernel.value_gradient(x, z, 20, "tanh")
    assert _relative(f, f_ref.numpy()) < 1e-10
    assert _relative(g, g_ref.numpy()) < 1e-10
    with torch.no_grad():
        z_ref, c_ref, ev_ref, it_ref = ref._solve(x, torch.zeros_like(z))
    z_n, c_n, ev, it = native._solve(x, torch.zeros_like(z))
    assert ev == ev_ref and it.tolist() == it_ref.tolist()
    assert _relative(c_n.numpy(), c_ref.numpy()) < 1e-9
    torch.testing.assert_close(native._to_plan(z_n), ref._to_plan(z_ref), atol=1e-6, rtol=0)


def test_the_certificate_does_not_depend_on_the_order_it_is_evaluated_in() -> None:
    """The backup tried first is the last winner (DECISIONS.md#gmpc-native-trials): only an order.

    States around the unicycle's obstacle, where the backups disagree and the penalty is active, are
    evaluated forwards and backwards (each call starts from another last winner): the same bits, and
    the values and gradients of torch autograd.
    """
    task = UnicycleTask()
    cfg = GMPCConfig(penalty_on="backup", backend="native")
    native, ref = GMPC(task, cfg), GMPC(task, GMPCConfig(penalty_on="backup", backend="torch"))
    kernel = native._kernel
    assert kernel is not None, native.native_error
    rng = np.random.default_rng(11)
    n = 24
    angle = rng.uniform(0.0, 2 * np.pi, n)
    radius = rng.uniform(0.22, 0.5, n)
    x = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-np.pi, np.pi, n)], axis=1)
    z = rng.normal(0.0, 1.0, (n, 20))
    forward = [kernel.value_gradient(x[i : i + 1], z[i : i + 1], 20, "tanh") for i in range(n)]
    backward = [kernel.value_gradient(x[i : i + 1], z[i : i + 1], 20, "tanh") for i in reversed(range(n))][::-1]
    for (f1, g1), (f2, g2) in zip(forward, backward, strict=True):
        np.testing.assert_array_equal(f1, f2)
        np.testing.assert_array_equal(g1, g2)
    f, g = kernel.value_gradient(x, z, 20, "tanh")
    f_ref, g_ref = ref._value_and_grad(torch.as_tensor(z), torch.as_tensor(x))
    assert _relative(f, f_ref.numpy()) < 1e-10
    assert _relative(g, g_ref.numpy()) < 1e-10


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"backend": "cuda"}, "backend must be one of"),
        ({"backend": "native", "optimizer": "torch"}, "optimizer='batched'"),
        ({"backend": "native", "compile": True}, "compile=False"),
        ({"backend": "native", "dtype": torch.float32}, "float64"),
    ],
)
def test_bad_native_configurations_are_refused(fields: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GMPCConfig(**fields)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # the NaN the trace evaluates
def test_non_finite_state_is_refused_and_a_failed_solve_falls_back(lq_task: Any) -> None:
    """A non-finite state: ``ValueError`` (as the torch path). A non-finite cost: the shifted plan, finite actions."""
    agent = GMPC(UnicycleTask(), GMPCConfig(backend="native"))
    with pytest.raises(ValueError, match="finite"):
        agent.act(np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        agent.act(np.zeros(4))
    # The cost is NaN beyond |p| > 2 (traced as a Piecewise), so a start out there fails.
    task = _NanBeyond()
    native = GMPC(task, GMPCConfig(horizon=10, backend="native"))
    assert native.backend == "native", native.native_error
    inside = np.array([0.5, 0.0])
    native.act(inside)
    expected = shift_plan(native.last_plan)
    u = native.act(np.array([5.0, 0.0]))
    assert np.all(np.isfinite(u)) and native.stats.fallbacks == 1
    torch.testing.assert_close(native.last_plan, expected, atol=1e-12, rtol=0)
    assert np.isnan(native.last_cost.item())


class _NanBeyond(TaskModel):
    """The double integrator of ``conftest.LinearQuadraticTask`` whose running cost is NaN where ``|p| > 2``."""

    nx = 2
    nu = 1
    state_names = ("p", "v")
    constraint_names = ("far",)

    def __init__(self) -> None:
        super().__init__(0.1, (-50.0,), (50.0,), (0.0, 0.0))

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), dim=-1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return torch.stack((torch.zeros_like(x[..., :1]), torch.ones_like(x[..., :1])), dim=-2)

    def running_cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        cost = (x * x).sum(-1) + 0.1 * (u * u).sum(-1)
        return torch.where(x[..., 0].abs() > 2.0, torch.full_like(cost, float("nan")), cost)

    def terminal_cost(self, x: torch.Tensor) -> torch.Tensor:
        return (x * x).sum(-1)

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full((*x.shape[:-1], 1), 100.0, dtype=x.dtype)

    def barriers(self) -> list[Any]:
        return []

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1, 1, size=2)


def test_the_kernel_refuses_what_it_cannot_trace() -> None:
    class Untraceable(UnicycleTask):
        def running_cost(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            return torch.cumsum(x, -1)[..., -1]  # an operator the tracer does not take

    with pytest.raises(NativeUnavailableError, match="running_cost"):
        build_planner_kernel(PenalisedCost.for_task(Untraceable()))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        GMPC(UnicycleTask(), GMPCConfig(backend="native"))  # no warning where the kernel builds


#: The comparison's GMPC settings (``agents.harness.experiments``): backtracking, 100 iterations to tight tolerances.
_BACKTRACKING = {"line_search": "first", "max_iterations": 100, "tol_change": 1e-9, "tol_grad": 1e-7}


@pytest.mark.parametrize("settings", [{}, _BACKTRACKING], ids=["default", "backtracking"])
@pytest.mark.parametrize("name", sorted(TASKS))
def test_a_states_native_plan_does_not_depend_on_its_batch(name: str, settings: dict[str, Any]) -> None:
    """Rows are independent in C: a state's plan alone equals, bit for bit, its plan in a batch (cold and warm)."""
    task = TASKS[name]()
    x = _states(task, 4, seed=10)
    batched = GMPC(task, GMPCConfig(backend="native", **settings))
    singles = [GMPC(task, GMPCConfig(backend="native", **settings)) for _ in range(4)]
    for _ in range(2):
        ub = batched.plan(x)
        us = torch.cat([a.plan(x[i : i + 1]) for i, a in enumerate(singles)])
        assert torch.equal(ub, us)
        x = task.step(x, ub)


@pytest.mark.parametrize("name", sorted(TASKS))
def test_the_kernel_follows_a_goal_moved_after_it_was_built(name: str) -> None:
    """The goal moves at reset (``reset(options={"goal": ...})``, ``TaskModel.set_goal``): the kernel's costs
    read the task's current goal at every call, as the torch cost does, never the goal it was built with."""
    from agents.mppi import MPPI, MPPIConfig

    task = TASKS[name]()
    native = GMPC(task, GMPCConfig(backend="native", max_iterations=8))
    mppi = MPPI(task, MPPIConfig(backend="native", samples=64))
    kernel = build_planner_kernel(PenalisedCost.for_task(task, None, None))
    x = _states(task, 3, seed=5)
    z = torch.as_tensor(np.random.default_rng(1).uniform(-1, 1, size=(3, 20 * task.nu)))
    new_goal = task.goal + torch.tensor([0.2, -0.3][: task.goal_dim], dtype=torch.float64)
    task.set_goal(new_goal.numpy())
    reference = GMPC(task, GMPCConfig(backend="torch", max_iterations=8))
    cost = PenalisedCost.for_task(task, None, None)
    want_f = cost(x, cost_plan := native._to_plan(z))[0].numpy()
    got_f, _ = kernel.value_gradient(x, z, 20)
    np.testing.assert_allclose(got_f, want_f, rtol=1e-10)
    np.testing.assert_allclose(kernel.values(x, cost_plan[:, None]), want_f[:, None], rtol=1e-10)
    np.testing.assert_allclose(native.plan(x).numpy(), reference.plan(x).numpy(), atol=1e-6)
    torch_mppi = MPPI(task, MPPIConfig(backend="torch", samples=64))
    mppi.reset(seed=3)
    torch_mppi.reset(seed=3)
    np.testing.assert_allclose(mppi.plan(x).numpy(), torch_mppi.plan(x).numpy(), atol=1e-8)
