"""Gradient-based MPC (paper Problem 4, Algorithm 1 without the filter) solved with L-BFGS.

The plan ``U (B, H, nu)`` is reparametrised as ``U = mid + half * tanh(s * Z)``
(``mid``/``half`` the centre and half-width of the input box, ``s`` the slope per
input, ``reparam_slope``, 1 by default), so every plan the optimiser can produce
is inside the box (``reparam="sin"`` is the alternative); L-BFGS runs on ``Z``
with autograd gradients of the shared
penalised cost (:mod:`agents.planning`): ``torch.autograd.grad`` eagerly,
``torch.func.grad_and_value`` when compiled. Each control step warm-starts from
the previous ``Z`` shifted by one step (last input repeated, ``|s Z|`` clamped to
``warm_start_clamp``); a failed solve (non-finite cost or gradient) falls back
to the unclamped shifted plan and is counted in ``stats.fallbacks``.

Multi-start (``GMPCConfig.initial_plans``, ``perturbed_starts``): each state's
problem is solved from ``K`` initial plans at once, the shifted previous plan
(the single start), the box centre, the backup controller's rollout and
deterministic perturbed copies of the shifted plan; a batch of ``B`` states is
one L-BFGS call on ``B * K`` independent rows, and per state the candidate of
the lowest penalised cost (the objective L-BFGS minimises) is kept: its plan is
the solution, the next step's warm start, ``last_plan`` and ``last_cost``. With
``"shifted"`` among the starts the result is never dearer than the single start
from the same warm start (DECISIONS.md#gmpc-multi-start).

Two backends (``GMPCConfig.backend``): ``"torch"`` is the above (the reference);
``"native"`` runs the same batched L-BFGS, the rollout and the adjoint gradient as
generated C (:mod:`agents.native_planner`: the task's torch functions traced to SymPy and
compiled once, cached on disk), one ``ctypes`` call per solve, equal to the torch path to
rounding (the same iterations; plans to ~1e-8) and tens of times faster per step
(DECISIONS.md#gmpc-native). The default, ``"auto"``, is ``"native"`` wherever the config allows
it. Where the kernel cannot be built (no C compiler, a function the tracer cannot take) the
planner falls back to the torch backend with a ``RuntimeWarning`` and says why in
:attr:`GMPC.native_error`. The filter-aware penalty (``penalty_on="backup"``) is generated too.

Two optimisers:

- ``"batched"`` (default): :mod:`agents.lbfgs`, per-problem curvature and step
  sizes, one value-and-gradient call per iteration (parallel line search over
  ``line_search_steps``), optionally compiled with ``torch.compile``.
- ``"torch"``: ``torch.optim.LBFGS`` with the strong-Wolfe line search, one
  problem at a time (the paper-style reference, used by the benchmark's
  baseline).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from agents.lbfgs import LBFGSState, lbfgs_init, lbfgs_iteration
from agents.native_planner import BACKENDS, PlannerKernel, native_requested, planner_kernel_or_none
from agents.planning import (
    PenalisedCost,
    PenaltyOn,
    action_box,
    backup_plan,
    check_count,
    check_penalty_on,
    compile_solver,
    num_threads,
    shift_plan,
    to_state_batch,
)
from agents.smoothing import check_cost_smoothing
from safe_nav_envs.tasks.base import TaskModel

__all__ = ["BACKENDS", "GMPC", "INITIAL_PLANS", "GMPCConfig", "GMPCStats"]


#: The named initial plans of :attr:`GMPCConfig.initial_plans`: the shifted previous plan (the
#: single start: the box centre on a cold start), the box centre, the backup controller's rollout.
INITIAL_PLANS: tuple[str, ...] = ("shifted", "centre", "backup")


@dataclass(frozen=True)
class GMPCConfig:
    """Settings of :class:`GMPC`.

    Attributes:
        horizon: Planning horizon ``H`` in steps (the paper: 20).
        penalty_weight: ``lambda`` of the soft safety penalty; ``None`` takes the
            task default of :func:`agents.planning.default_penalty`.
        penalty_margin: ``delta`` of the soft safety penalty; ``None`` takes the
            task default.
        penalty_on: What the soft penalty is on: ``"safety"``, ``l(x)`` as in Problem 4
            (default), or ``"backup"``, the task's backup certificate
            ``TaskModel.backup_margin`` (the filter-aware penalty: plans stay where the
            default backup-set filter certifies the state, so the filter rarely bends them;
            DECISIONS.md#filter-aware-penalty; the comparison's rows no longer use it,
            DECISIONS.md#gmpc-cbf-plain-penalty). ``"backup"``
            needs a task with a backup controller and costs a backup rollout per
            predicted state.
        cost_smoothing: ``eps >= 0``: the planner minimises the running and terminal cost with
            every square root and absolute value smoothed by ``eps``, ``sqrt(. + eps^2)``
            (:mod:`agents.smoothing`; the IPOPT agent's ``cost_smoothing``, the same transform), in
            the costs' units (m for the SafeNav distance cost); the records keep the env's exact
            cost. The distance cost has no derivative where a plan meets the goal, and L-BFGS's line
            search stalls there (a hovering quadrotor's plans): the quadrotor's comparison rows use
            1e-2 (DECISIONS.md#gmpc-cost-smoothing). Default 0: Problem 4's exact cost.
        max_iterations: L-BFGS iteration budget per control step.
        history: L-BFGS memory (number of curvature pairs).
        tol_grad: A problem is converged when its gradient max norm (w.r.t.
            the tanh variables) is at most this.
        tol_change: ... or when one iteration changes its cost by at most
            ``tol_change * (1 + |cost|)``. The speed/quality knob: smaller
            values cost more evaluations per step for a lower closed-loop cost.
            Default 1e-5, the compromise of a sweep (DECISIONS.md#gmpc-tol-change).
        line_search_steps: Trial step sizes along the L-BFGS direction, all
            evaluated in one batched call ("batched" optimiser only).
        line_search: Which accepted trial (Armijo) an iteration takes ("batched" optimiser
            only): ``"lowest"`` (the lowest value, default) or ``"first"`` (the first in the order
            of ``line_search_steps``: backtracking). The torch backend evaluates every trial
            either way; the native kernel stops at the first accepted trial under
            ``"first"``, so its iteration costs one or two plan values instead of about
            ``len(line_search_steps)`` (DECISIONS.md#gmpc-backtracking).
        armijo_c1: Sufficient-decrease constant of the line search.
        warm_start: Start each solve from the previous plan shifted by one step
            (else from the box centre every time, the cold start).
        warm_start_clamp: Bound on ``|s Z|`` (the squash's argument, ``s`` of
            ``reparam_slope``) of the shifted warm start (and of a given initial
            plan), so that a saturated input (``tanh`` near +-1) keeps a usable
            gradient (``1 - tanh(1.5)^2 = 0.18``). The fallback plan is the
            unclamped shift. A plan stuck at a saturated torque spins the
            quadrotor up; a lower clamp frees it but costs bang-bang optimality.
            Default 1.5 (chosen by a sweep, DECISIONS.md#gmpc-warm-start-clamp).
        reparam: Box reparametrisation, ``"tanh"`` (``U = mid + half tanh(s Z)``, ``s`` of
            ``reparam_slope``) or ``"sin"`` (``U = mid + half sin(s Z)``, no saturation plateau;
            no better in closed loop, DECISIONS.md#gmpc-reparam). Default ``"tanh"``.
        reparam_slope: The reparametrisation's slope per input channel, ``s`` in
            ``U = mid + half * squash(s * Z)``: ``nu`` finite numbers ``> 0``, or ``()`` (the
            default) for 1 on every channel. The same plans in rescaled variables: it changes
            only how L-BFGS, whose initial inverse Hessian is a multiple of the identity in
            ``Z``, sees the problem's conditioning. The quadrotor's comparison rows use
            ``(1, 3)`` (the torque's variable steeper, DECISIONS.md#gmpc-reparam-slope).
        optimizer: ``"batched"`` (:mod:`agents.lbfgs`) or ``"torch"``
            (``torch.optim.LBFGS``, strong Wolfe, one problem at a time).
        compile: Compile the L-BFGS iterations with ``torch.compile`` ("batched"
            only). The first solve per batch size pays the compile (minutes
            cold, seconds from inductor's on-disk cache); afterwards a step is
            much cheaper than eager (DECISIONS.md#planner-compile-time). Default
            ``False``, so that tests and one-off runs do not wait for a compile.
        unroll: Iterations per compiled call (compiled path only); finished
            problems stay frozen, so this changes the result of neither path
            (the budget is rounded up to a multiple of ``unroll`` in both).
            Default 1: larger graphs compile and run slower
            (DECISIONS.md#gmpc-unroll).
        num_threads: Intra-op threads while solving (set and restored around
            each solve); ``None`` leaves torch's setting. Default 1: the tensors
            are tiny, so more threads only add synchronisation, and on a shared
            machine they contend (DECISIONS.md#planner-threads).
        dtype: Floating dtype of the optimisation.
        initial_plans: The named initial plans each state's problem is solved from, all in
            the same batched L-BFGS call; the lowest penalised cost per state wins (ties: the
            earliest in this tuple, then the perturbed copies). ``"shifted"``: the single
            start (the previous plan shifted and clamped, or the box centre on a cold start
            or with ``warm_start=False``); ``"centre"``: the box centre (``Z = 0``);
            ``"backup"``: the task's backup controller rolled out from the state
            (:func:`agents.planning.backup_plan`, clamped as a warm start; needs a task with a
            backup controller). Non-empty, no repeats. Default ``("shifted",)``, the single
            start (DECISIONS.md#gmpc-multi-start).
        perturbed_starts: How many more starts, each the shifted plan plus its own fixed
            pattern ``perturbation_scale * n_j`` in the tanh variables, ``n_j ~ N(0, I)`` drawn
            once from a generator seeded with ``j`` (the same for every state and batch),
            clamped to ``warm_start_clamp``. Default 0.
        perturbation_scale: The perturbations' standard deviation in the tanh variables
            (``Z``; ``> 0``). Default 0.5.
        backend: Where the batched L-BFGS runs: ``"torch"`` (:mod:`agents.lbfgs` on autograd
            gradients, the reference), ``"native"`` (the same algorithm, rollout and adjoint
            gradient as generated C, :mod:`agents.native_planner`: one ``ctypes`` call per solve,
            equal to torch to rounding, a step well under a millisecond; the kernel is built when the
            planner is, one to a few seconds the first time, DECISIONS.md#gmpc-native) or ``"auto"``
            (default): ``"native"`` unless the config asks for ``optimizer="torch"``,
            ``compile=True`` or another ``dtype`` than float64, then ``"torch"``. ``"native"`` with
            any of those is a ``ValueError``; multi-start works with both. Where the kernel cannot be
            built (no C compiler, an untraceable task function, a backup certificate with a parameter
            box) ``"auto"`` and ``"native"`` run ``"torch"`` with a ``RuntimeWarning``
            (:attr:`GMPC.backend`, :attr:`GMPC.native_error`).
    """

    horizon: int = 20
    penalty_weight: float | None = None
    penalty_margin: float | None = None
    penalty_on: PenaltyOn = "safety"
    cost_smoothing: float = 0.0
    max_iterations: int = 20
    history: int = 8
    tol_grad: float = 1e-4
    tol_change: float = 1e-5
    line_search_steps: tuple[float, ...] = (4.0, 2.0, 1.0, 0.5, 0.25, 0.1, 0.03, 0.01)
    line_search: Literal["lowest", "first"] = "lowest"
    armijo_c1: float = 1e-4
    warm_start: bool = True
    warm_start_clamp: float = 1.5
    optimizer: Literal["batched", "torch"] = "batched"
    reparam: Literal["tanh", "sin"] = "tanh"
    reparam_slope: tuple[float, ...] = ()
    compile: bool = False
    unroll: int = 1
    num_threads: int | None = 1
    dtype: torch.dtype = torch.float64
    initial_plans: tuple[str, ...] = ("shifted",)
    perturbed_starts: int = 0
    perturbation_scale: float = 0.5
    backend: Literal["auto", "torch", "native"] = "auto"

    def __post_init__(self) -> None:
        native_requested(self.backend, self.compile, self.dtype, batched=self.optimizer == "batched")
        plans = self.initial_plans
        if (
            not isinstance(plans, tuple)
            or not plans
            or any(p not in INITIAL_PLANS for p in plans)
            or len(set(plans)) != len(plans)
        ):
            raise ValueError(
                f"initial_plans must be a non-empty tuple of distinct names from {INITIAL_PLANS}, got {plans!r}"
            )
        check_count("perturbed_starts", self.perturbed_starts, 0)
        check_cost_smoothing(self.cost_smoothing)
        scale = self.perturbation_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"perturbation_scale must be finite and > 0, got {self.perturbation_scale!r}")
        check_penalty_on(None, self.penalty_on)
        check_count("horizon", self.horizon, 1)
        check_count("max_iterations", self.max_iterations, 0)
        check_count("history", self.history, 1)
        check_count("unroll", self.unroll, 1)
        if self.num_threads is not None:
            check_count("num_threads", self.num_threads, 1)
        if not self.line_search_steps or any(not (s > 0 and math.isfinite(s)) for s in self.line_search_steps):
            raise ValueError(f"line_search_steps must be non-empty and positive, got {self.line_search_steps}")
        if self.line_search not in ("lowest", "first"):
            raise ValueError(f"line_search must be 'lowest' or 'first', got {self.line_search!r}")
        if self.optimizer not in ("batched", "torch"):
            raise ValueError(f"optimizer must be 'batched' or 'torch', got {self.optimizer!r}")
        if self.compile and self.optimizer != "batched":
            raise ValueError("compile=True needs optimizer='batched'")
        if not self.warm_start_clamp > 0:
            raise ValueError(f"warm_start_clamp must be > 0, got {self.warm_start_clamp}")
        slope = self.reparam_slope
        if not isinstance(slope, tuple) or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0) for v in slope
        ):
            raise ValueError(f"reparam_slope must be a tuple of finite numbers > 0 (or ()), got {slope!r}")


@dataclass
class GMPCStats:
    """Counters since the last :meth:`GMPC.reset` (the batch counts as one solve).

    Attributes:
        solves: Calls of :meth:`GMPC.plan`.
        evaluations: Value-and-gradient calls, summed over solves (one call
            evaluates a whole batch and, for the batched optimiser, all line
            search trials).
        iterations: L-BFGS iterations summed over solves (the max over the batch
            of the chosen candidates).
        fallbacks: Problems whose solve failed (non-finite cost or gradient from
            every start) and fell back to the shifted previous plan.
        last_evaluations: Evaluations of the latest solve.
        last_iterations: Per-problem iterations of the latest solve's chosen
            candidates, ``(B,)``.
        last_starts: Per problem, the index in :attr:`GMPC.start_names` of the
            chosen start in the latest solve, ``(B,)``.
        start_wins: Per start of :attr:`GMPC.start_names`, how many problems it
            won, summed over solves (a fallback counts for none).
    """

    solves: int = 0
    evaluations: int = 0
    iterations: int = 0
    fallbacks: int = 0
    last_evaluations: int = 0
    last_iterations: list[int] = field(default_factory=list)
    last_starts: list[int] = field(default_factory=list)
    start_wins: list[int] = field(default_factory=list)


def _perturbations(count: int, n: int, scale: float, dtype: torch.dtype) -> Tensor:
    """``(count, n)``: row ``j`` is ``scale * N(0, I)`` from a generator seeded with ``j`` (float64, then ``dtype``)."""
    rows = [torch.randn(n, generator=torch.Generator().manual_seed(j), dtype=torch.float64) for j in range(count)]
    return (scale * torch.stack(rows)).to(dtype) if rows else torch.zeros(0, n, dtype=dtype)


class GMPC:
    """Receding-horizon gradient-based MPC on the soft-penalty cost of Problem 4.

    Args:
        task: The task model (dynamics, costs, safety).
        config: Settings; the defaults are the tuned ones.

    Attributes:
        task: The task model.
        config: The settings.
        cost: The shared penalised cost (``lambda``, ``delta`` resolved).
        start_names: The ``K`` starts per state: ``config.initial_plans``, then
            ``"perturbed0"``, ``"perturbed1"``, ...
        stats: Counters, reset by :meth:`reset`.
        backend: The backend in use: ``config.backend``, or ``"torch"`` where the native kernel
            could not be built.
        native_error: Why the native kernel could not be built (``None``: it was, or not asked for).

    Raises:
        ValueError: ``"backup"`` in ``config.initial_plans`` for a task without a
            backup controller.
    """

    def __init__(self, task: TaskModel, config: GMPCConfig | None = None) -> None:
        self.task = task
        self.config = GMPCConfig() if config is None else config
        cfg = self.config
        self.cost = PenalisedCost.for_task(
            task, cfg.penalty_weight, cfg.penalty_margin, cfg.penalty_on, cfg.cost_smoothing
        )
        low, high = action_box(task, cfg.dtype)
        self._low, self._high = low, high
        self._low_np, self._high_np = low.numpy(), high.numpy()  # float64 views for the native path
        self._mid = (high + low) / 2
        self._half = (high - low) / 2
        if len(cfg.reparam_slope) not in (0, task.nu):
            raise ValueError(
                f"reparam_slope needs one slope per input ({task.nu} for {type(task).__name__}), "
                f"got {cfg.reparam_slope!r}"
            )
        # s of U = mid + half squash(s Z) (nu,), ones for () (a product with 1 is exact: the plain
        # reparametrisation bit for bit), and the warm-start clamp on Z (H*nu,): |s Z| <= warm_start_clamp.
        self._slope = torch.tensor(cfg.reparam_slope or (1.0,) * task.nu, dtype=cfg.dtype)
        self._z_bound = (cfg.warm_start_clamp / self._slope).repeat(cfg.horizon)
        self._slope_np = np.ascontiguousarray(self._slope.numpy(), dtype=np.float64)  # the native path's
        self._z_bound_np = np.ascontiguousarray(self._z_bound.numpy(), dtype=np.float64)
        self._steps = torch.tensor(cfg.line_search_steps, dtype=cfg.dtype)
        if "backup" in cfg.initial_plans and not getattr(task, "has_backup", False):
            name = type(task).__name__
            raise ValueError(f"initial_plans 'backup' needs a task with a backup controller; {name} has none")
        self.start_names: tuple[str, ...] = (
            *cfg.initial_plans,
            *(f"perturbed{j}" for j in range(cfg.perturbed_starts)),
        )
        n = cfg.horizon * task.nu
        self._perturbations = _perturbations(cfg.perturbed_starts, n, cfg.perturbation_scale, cfg.dtype)
        self._fg = torch.func.grad_and_value(self._objective, has_aux=True)
        self._iteration: Callable[..., LBFGSState] = functools.partial(
            lbfgs_iteration,
            self._value_and_grad,
            c1=cfg.armijo_c1,
            tol_grad=cfg.tol_grad,
            tol_change=cfg.tol_change,
            first=cfg.line_search == "first",
        )
        self._first_chunk = min(cfg.unroll, cfg.max_iterations)
        self._start: Callable[[Tensor, Tensor, Tensor], LBFGSState] = functools.partial(
            self._start_chunk, iterations=self._first_chunk
        )
        self._chunk: Callable[[LBFGSState, Tensor, Tensor], LBFGSState] = functools.partial(
            self._iterate_chunk, iterations=cfg.unroll
        )
        if cfg.compile:
            self._start = compile_solver(self._start)
            self._chunk = compile_solver(self._chunk)
        self.stats = self._fresh_stats()
        self.backend: str = "torch"
        self.native_error: str | None = None
        self._kernel: PlannerKernel | None = None
        if native_requested(cfg.backend, cfg.compile, cfg.dtype, batched=cfg.optimizer == "batched"):
            self._kernel, self.native_error = planner_kernel_or_none(self.cost, "GMPC")
            self.backend = "torch" if self._kernel is None else "native"
        self._z_prev: Tensor | None = None
        self._last_x: Tensor | None = None
        self._last_cost: Tensor | None = None

    def _fresh_stats(self) -> GMPCStats:
        return GMPCStats(start_wins=[0] * len(self.start_names))

    @classmethod
    def from_env(cls, env: Any, config: GMPCConfig | None = None) -> GMPC:
        """Build from a SafeNav env (its public ``env.unwrapped.task``)."""
        return cls(env.unwrapped.task, config)

    # --- the objective in tanh variables ------------------------------------
    def _to_plan(self, z: Tensor) -> Tensor:
        """``Z (..., H*nu)`` -> ``U (..., H, nu)`` inside the box."""
        z = z.reshape((*z.shape[:-1], self.config.horizon, self.task.nu)) * self._slope
        squash = torch.sin(z) if self.config.reparam == "sin" else torch.tanh(z)
        return self._mid + self._half * squash

    def _to_latent(self, U: Tensor) -> Tensor:
        """``U (..., H, nu)`` -> ``Z (..., H*nu)``, ``|s Z|`` clamped to ``warm_start_clamp``."""
        ratio = ((U - self._mid) / self._half).clamp(-1.0, 1.0)
        c = self.config.warm_start_clamp
        if self.config.reparam == "sin":
            z = torch.asin(ratio.clamp(-math.sin(min(c, math.pi / 2)), math.sin(min(c, math.pi / 2))))
        else:
            z = torch.atanh(ratio.clamp(-math.tanh(c), math.tanh(c)))
        return (z / self._slope).flatten(-2)

    def _clamp_latent(self, z: Tensor) -> Tensor:
        """``z (..., H*nu)`` with ``|s Z|`` clamped to ``warm_start_clamp``."""
        return torch.minimum(torch.maximum(z, -self._z_bound), self._z_bound)

    def _objective(self, z: Tensor, x0: Tensor) -> tuple[Tensor, Tensor]:
        cost, _ = self.cost(x0, self._to_plan(z))
        return cost.sum(), cost

    def _value_and_grad(self, z: Tensor, x0: Tensor) -> tuple[Tensor, Tensor]:
        """``z (..., H*nu)``, ``x0 (..., nx)`` -> ``(cost (...), d cost / d z (..., H*nu))``.

        Eager: ``torch.autograd.grad`` (fewer dispatches than ``torch.func``);
        compiled: ``torch.func.grad_and_value`` (traced into one graph).
        """
        if self.config.compile:
            grad, (_, cost) = self._fg(z, x0)
            return cost, grad
        with torch.enable_grad():
            zr = z.detach().requires_grad_(True)
            cost, _ = self.cost(x0, self._to_plan(zr))
            (grad,) = torch.autograd.grad(cost.sum(), zr)
        return cost.detach(), grad

    # --- Agent protocol -----------------------------------------------------
    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        """Forget the warm start and the counters; ``seed`` (one, or one per problem) is unused (deterministic)."""
        del seed
        self._z_prev = None
        self._last_x = None
        self._last_cost = None
        self.stats = self._fresh_stats()

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """First input of the plan from ``info["state"]`` (or ``obs``), float64 ``(nu,)`` in the box."""
        state = info["state"] if info is not None and "state" in info else obs
        if self._kernel is not None and len(self.start_names) == 1:
            return self._plan_native(self._kernel, state)[0]
        return self.plan(torch.as_tensor(np.asarray(state, dtype=np.float64)))[0].numpy()

    # --- planning -----------------------------------------------------------
    def plan(self, x: Tensor | np.ndarray) -> Tensor:
        """Solve from states ``x (B, nx)`` (or ``(nx,)``), warm-started; returns first inputs ``(B, nu)``.

        Keeps the solution (per state, the best of its starts) as the next
        warm start; ``last_plan`` and ``last_trajectory`` show it. A batch of a
        different size than the previous one starts cold.
        """
        if self._kernel is not None and len(self.start_names) == 1:
            return torch.from_numpy(self._plan_native(self._kernel, x))
        xb, _ = to_state_batch(self.task, x, self.config.dtype)
        B = xb.shape[0]
        H, nu = self.config.horizon, self.task.nu
        cold = xb.new_zeros(B, H * nu)
        if self._z_prev is not None and self._z_prev.shape[0] == B:
            fallback = shift_plan(self._z_prev.view(B, H, nu)).reshape(B, H * nu)
            z0 = self._clamp_latent(fallback) if self.config.warm_start else cold
        else:
            fallback = z0 = cold
        with num_threads(self.config.num_threads):
            z, cost, evaluations, iterations, chosen = self._solve_starts(xb, z0)
        failed = ~torch.isfinite(cost) | ~torch.isfinite(z).all(-1)
        if bool(failed.any()):
            z = torch.where(failed.unsqueeze(-1), fallback, z)
            self.stats.fallbacks += int(failed.sum())
        self._z_prev = z
        self._last_x = xb
        self._last_cost = cost
        st = self.stats
        st.solves += 1
        st.evaluations += evaluations
        st.iterations += int(iterations.max()) if iterations.numel() else 0
        st.last_evaluations = evaluations
        st.last_iterations = iterations.tolist()
        st.last_starts = chosen.tolist()
        wins = torch.bincount(chosen[~failed], minlength=len(self.start_names)).tolist()
        st.start_wins = [a + b for a, b in zip(st.start_wins, wins, strict=True)]
        u0 = self._to_plan(z)[:, 0, :]
        return torch.minimum(torch.maximum(u0, self._low), self._high)

    def solve(self, x: Tensor, U0: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One stateless solve (no warm-start bookkeeping, no fallback).

        Args:
            x: States ``(B, nx)``.
            U0: Initial plans ``(B, H, nu)`` inside the box, clamped as a warm start: the
                ``"shifted"`` start (and the centre of the perturbed ones); ``None`` is the
                box centre.

        Returns:
            ``(U (B, H, nu), cost (B,))``: per state the best of the
            :attr:`start_names` starts.
        """
        xb, _ = to_state_batch(self.task, x, self.config.dtype)
        if U0 is None:
            z0 = xb.new_zeros(xb.shape[0], self.config.horizon * self.task.nu)
        else:
            z0 = self._to_latent(U0.to(self.config.dtype))
        with num_threads(self.config.num_threads):
            z, cost, _, _, _ = self._solve_starts(xb, z0)
        return self._to_plan(z), cost

    def _starts(self, x: Tensor, z0: Tensor) -> Tensor:
        """The ``K`` initial points ``(B, K, H*nu)`` of :attr:`start_names`.

        From the states ``x (B, nx)`` and the single start ``z0 (B, H*nu)`` (used as it is:
        the single start's own point). A non-finite entry of the backup's rollout becomes the
        box centre's 0.
        """
        named: dict[str, Callable[[], Tensor]] = {
            "shifted": lambda: z0,
            "centre": lambda: torch.zeros_like(z0),
            "backup": lambda: self._backup_start(x),
        }
        starts = [named[p]() for p in self.config.initial_plans]
        starts += [self._clamp_latent(z0 + p) for p in self._perturbations]
        return torch.stack(starts, dim=1)

    def _backup_start(self, x: Tensor) -> Tensor:
        """The backup controller's plan from ``x (B, nx)`` in tanh variables ``(B, H*nu)``, clamped; NaN -> 0."""
        kernel = self._kernel
        if kernel is not None and kernel.has_backup_plan:  # the same rollout in C (an eager one costs milliseconds)
            U = torch.from_numpy(kernel.backup_plan(x, self.config.horizon, self._low, self._high)).to(x.dtype)
        else:
            U = backup_plan(self.task, x, self.config.horizon, self._low, self._high)
        z = self._to_latent(U)
        return torch.where(torch.isfinite(z), z, torch.zeros_like(z))

    def _solve_starts(self, x: Tensor, z0: Tensor) -> tuple[Tensor, Tensor, int, Tensor, Tensor]:
        """Solve from every start of every state in one batch; keep the cheapest per state.

        ``x (B, nx)``, ``z0 (B, H*nu)`` the single start; the ``B * K`` problems are rows
        ``b * K + k`` (independent rows: a state's result does not depend on the others).

        Returns:
            ``(z (B, H*nu), cost (B,), evaluations, iterations (B,), chosen (B,))``: the chosen
            start's solution, penalised cost (NaN if every start failed), iterations, and its
            index in :attr:`start_names` (0 if every start failed).
        """
        B, K = x.shape[0], len(self.start_names)
        if K == 1:  # the single start (the default): the solve as it was, nothing stacked or copied
            z, cost, evaluations, iterations = self._solve(x, z0)
            return z, cost, evaluations, iterations, torch.zeros(B, dtype=torch.long)
        with torch.no_grad():
            starts = self._starts(x, z0).reshape(B * K, -1)
        z, cost, evaluations, iterations = self._solve(x.repeat_interleave(K, dim=0), starts)
        cost = cost.view(B, K)
        usable = torch.isfinite(cost) & torch.isfinite(z).all(-1).view(B, K)
        score = torch.where(usable, cost, torch.full_like(cost, float("inf")))
        chosen = score.argmin(-1)  # the first of equal minima: the earliest start
        rows = torch.arange(B) * K + chosen
        return z[rows], cost[torch.arange(B), chosen], evaluations, iterations[rows], chosen

    def _solve(self, x: Tensor, z0: Tensor) -> tuple[Tensor, Tensor, int, Tensor]:
        """Minimise from ``z0 (B, H*nu)``; returns ``(z, cost (B,), evaluations, iterations (B,))``."""
        if self.config.optimizer == "torch":
            return self._solve_torch(x, z0)
        if self._kernel is not None:
            return self._solve_native(self._kernel, x, z0)
        cfg = self.config
        budget = self._budget
        with torch.no_grad():
            if cfg.compile:
                # Chunks of `unroll` iterations per compiled call; rows that are done stay frozen,
                # so the result equals the eager path's, which stops as soon as every row is done.
                state = self._start(z0, x, self._steps)
                iterations, evaluations = self._first_chunk, 1 + self._first_chunk
                while iterations < budget and not bool(state.done.all()):
                    state = self._chunk(state, x, self._steps)
                    iterations += cfg.unroll
                    evaluations += cfg.unroll
            else:
                state = self._start_chunk(z0, x, self._steps, iterations=0)
                evaluations = 1
                for _ in range(budget):
                    if bool(state.done.all()):
                        break
                    state = self._iteration(state, x, self._steps)
                    evaluations += 1
        cost = torch.where(state.failed, torch.full_like(state.f, float("nan")), state.f)
        return state.z, cost, evaluations, state.iterations

    def _plan_native(self, kernel: PlannerKernel, x: Tensor | np.ndarray | object) -> np.ndarray:
        """:meth:`plan` of the single start on the native kernel in numpy: first inputs ``(B, nu)``.

        The same warm start, clamp, fallback and bookkeeping as :meth:`plan` (which is the
        reference); only the torch dispatch around the solve is left out. Raises ``ValueError``
        on a wrong shape or a non-finite state, as :func:`agents.planning.to_state_batch`.
        """
        cfg = self.config
        xa = np.asarray(x.detach() if isinstance(x, Tensor) else x, dtype=np.float64)
        if xa.ndim == 1:
            xa = xa[None]
        if xa.ndim != 2 or xa.shape[-1] != self.task.nx:
            raise ValueError(f"state must have shape ({self.task.nx},) or (B, {self.task.nx}), got {tuple(xa.shape)}")
        if not np.isfinite(xa).all():
            raise ValueError(f"state must be finite, got {xa.tolist()}")
        xa = np.ascontiguousarray(xa)
        B, H, nu = xa.shape[0], cfg.horizon, self.task.nu
        if self._z_prev is not None and self._z_prev.shape[0] == B:
            prev = self._z_prev.numpy().reshape(B, H, nu)
            fallback = np.concatenate((prev[:, 1:], prev[:, -1:]), axis=1).reshape(B, H * nu)
            bound = self._z_bound_np
            z0 = np.minimum(np.maximum(fallback, -bound), bound) if cfg.warm_start else np.zeros((B, H * nu))
        else:
            fallback = z0 = np.zeros((B, H * nu))
        z, cost, iterations, evaluations = self._kernel_solve(kernel, xa, z0)
        bad = ~np.isfinite(cost) | ~np.isfinite(z).all(-1)
        if bad.any():
            z = np.where(bad[:, None], fallback, z)
            self.stats.fallbacks += int(bad.sum())
        self._z_prev = torch.from_numpy(z)
        self._last_x = torch.from_numpy(xa)
        self._last_cost = torch.from_numpy(cost)
        st = self.stats
        st.solves += 1
        st.evaluations += evaluations
        st.iterations += int(iterations.max())
        st.last_evaluations = evaluations
        st.last_iterations = iterations.tolist()
        st.last_starts = [0] * B
        st.start_wins[0] += B - int(bad.sum())
        first = z[:, :nu] * self._slope_np
        squash = np.sin(first) if cfg.reparam == "sin" else np.tanh(first)
        return np.minimum(np.maximum(kernel.mid + kernel.half * squash, self._low_np), self._high_np)

    def _solve_native(self, kernel: PlannerKernel, x: Tensor, z0: Tensor) -> tuple[Tensor, Tensor, int, Tensor]:
        """:meth:`_solve` in the generated C kernel: the same budget, iterations, evaluations, result (to rounding)."""
        z, f, iterations, evaluations = self._kernel_solve(kernel, x, z0)
        return torch.from_numpy(z), torch.from_numpy(f), evaluations, torch.from_numpy(iterations)

    def _kernel_solve(
        self, kernel: PlannerKernel, x: Tensor | np.ndarray, z0: Tensor | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """The kernel's L-BFGS from ``z0 (B, H*nu)`` at ``x (B, nx)`` with this config's settings.

        Returns ``(z, cost (NaN where the start failed), iterations (B,), evaluations)``, as :meth:`_solve`.
        """
        cfg = self.config
        z, f, iterations, loops, failed = kernel.solve(
            x, z0, cfg.horizon, cfg.reparam, self._budget, cfg.history, cfg.line_search_steps, cfg.armijo_c1,
            cfg.tol_grad, cfg.tol_change, cfg.line_search == "first", self._slope_np,
        )  # fmt: skip
        f[failed] = np.nan
        return z, f, iterations, 1 + (int(loops.max()) if loops.size else 0)

    @property
    def _budget(self) -> int:
        """The iteration budget, ``max_iterations`` rounded up to whole chunks of ``unroll``."""
        cfg = self.config
        return -(-cfg.max_iterations // cfg.unroll) * cfg.unroll

    def _start_chunk(self, z0: Tensor, x: Tensor, steps: Tensor, iterations: int) -> LBFGSState:
        """Evaluate ``z0 (B, H*nu)``, initialise L-BFGS and run ``iterations`` iterations."""
        f, g = self._value_and_grad(z0, x)
        state = lbfgs_init(z0, f, g, self.config.history, self.config.tol_grad)
        return self._iterate_chunk(state, x, steps, iterations)

    def _iterate_chunk(self, state: LBFGSState, x: Tensor, steps: Tensor, iterations: int) -> LBFGSState:
        """``iterations`` L-BFGS iterations (done rows unchanged)."""
        for _ in range(iterations):
            state = self._iteration(state, x, steps)
        return state

    def _solve_torch(self, x: Tensor, z0: Tensor) -> tuple[Tensor, Tensor, int, Tensor]:
        """``torch.optim.LBFGS`` (strong Wolfe), one problem after the other."""
        cfg = self.config
        zs, costs, iters = [], [], []
        evaluations = 0
        for b in range(x.shape[0]):
            z = z0[b].clone().requires_grad_(True)
            opt = torch.optim.LBFGS(
                [z],
                lr=1.0,
                max_iter=max(cfg.max_iterations, 1),
                history_size=cfg.history,
                tolerance_grad=cfg.tol_grad,
                tolerance_change=cfg.tol_change,
                line_search_fn="strong_wolfe",
            )

            def closure(z: Tensor = z, xb: Tensor = x[b], opt: torch.optim.LBFGS = opt) -> Tensor:
                opt.zero_grad()
                c, _ = self.cost(xb, self._to_plan(z))
                c.backward()
                return c

            if cfg.max_iterations > 0:
                opt.step(closure)
            state = opt.state[opt._params[0]]
            evaluations += int(state.get("func_evals", 0))
            iters.append(int(state.get("n_iter", 0)))
            with torch.no_grad():
                zs.append(z.detach())
                costs.append(self.cost(x[b], self._to_plan(z.detach()))[0])
        return torch.stack(zs), torch.stack(costs), evaluations, torch.tensor(iters)

    # --- inspection ---------------------------------------------------------
    @property
    def last_plan(self) -> Tensor | None:
        """The latest solution ``U (B, H, nu)`` (before the shift), or None."""
        return None if self._z_prev is None else self._to_plan(self._z_prev)

    @property
    def last_trajectory(self) -> Tensor | None:
        """The trajectory ``(B, H+1, nx)`` the latest plan predicts, or None."""
        if self._z_prev is None or self._last_x is None:
            return None
        with torch.no_grad():
            return self.cost(self._last_x, self._to_plan(self._z_prev))[1]

    @property
    def last_cost(self) -> Tensor | None:
        """The penalised cost ``(B,)`` of the latest solve (NaN where it failed and fell back), or None."""
        return self._last_cost
