"""Model predictive path integral control (MPPI) on the same penalised cost as GMPC.

The standard information-theoretic MPPI (Williams et al., 2017): around the
nominal plan ``V (H, nu)`` draw ``K`` Gaussian perturbations ``E ~ N(0, Sigma)``
(diagonal ``Sigma``), clip every perturbed plan into the input box, score each
sample with Problem 4's penalised cost (:class:`agents.planning.PenalisedCost`,
the *same* objective GMPC minimises) plus the control-cost term
``temperature * sum_t v_t' Sigma^-1 e_t`` (optional, off by default), and average::

    w_k = softmax(-(S_k - min S) / temperature),    V <- sum_k w_k clip(V + E_k)

The update is a convex combination of in-box plans, so it stays in the box.
The next step starts from the result shifted by one step. The noise comes from
the agent's own ``torch.Generator`` (seeded by ``reset(seed)``), never from the
global RNG; one state or a batch ``(B, nx)`` of independent problems are planned
at once.

With ``MPPIConfig.backend="native"`` (and ``"auto"``, the default, wherever the config allows
it) the ``K`` samples' rollouts and penalised costs run in the generated C kernel of
:mod:`agents.native_planner` (:meth:`PlannerKernel.values`, the task's torch functions traced
and compiled once); the noise, the clipping and the weighted average stay torch, so the records
stay seed-deterministic and equal the torch backend's to
rounding (DECISIONS.md#gmpc-native). Where the kernel cannot be built the planner falls back to
torch with a ``RuntimeWarning`` (:attr:`MPPI.native_error`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from agents.native_planner import PlannerKernel, native_requested, planner_kernel_or_none
from agents.planning import (
    PenalisedCost,
    PenaltyOn,
    action_box,
    check_count,
    check_penalty_on,
    compile_solver,
    num_threads,
    shift_plan,
    to_state_batch,
)
from safe_nav_envs.tasks.base import TaskModel

__all__ = ["MPPI", "MPPIConfig", "MPPIStats"]


@dataclass(frozen=True)
class MPPIConfig:
    """Settings of :class:`MPPI`.

    Attributes:
        horizon: Planning horizon ``H`` in steps (the paper: 20).
        samples: Number of sampled plans ``K`` per problem and iteration.
        temperature: The MPPI temperature: lower trusts the best samples more.
            Default 0.03 (chosen by a sweep with ``noise_scale``,
            DECISIONS.md#mppi-tuning).
        noise_scale: Standard deviation of the perturbation of each input as a
            fraction of its half range ``(u_high - u_low) / 2``. Default 1.0
            (same sweep, DECISIONS.md#mppi-tuning).
        noise_sigma: Explicit per-input standard deviations ``(nu,)``; overrides
            ``noise_scale`` when given.
        control_cost: Add the information-theoretic control-cost term
            ``temperature * sum_t v_t' Sigma^-1 e_t`` to each sample's cost. Off by
            default: the SafeNav costs have no input term, and this one acts as
            an input penalty that changes the objective away from the one GMPC
            minimises, and it made MPPI less safe (DECISIONS.md#mppi-control-cost).
        include_nominal: Make sample 0 the unperturbed nominal plan, so the
            update can keep it when no perturbation is better.
        iterations: MPPI updates per control step (the standard is 1).
        penalty_weight: ``lambda`` of the soft safety penalty (``None``: task default).
        penalty_margin: ``delta`` of the soft safety penalty (``None``: task default).
        penalty_on: What the soft penalty is on: ``"safety"``, ``l(x)`` as in Problem 4
            (default), or ``"backup"``, the task's backup certificate
            ``TaskModel.backup_margin`` (the filter-aware penalty: plans stay where the
            default backup-set filter certifies the state, so the filter rarely bends them;
            DECISIONS.md#filter-aware-penalty; the comparison's rows no longer use it,
            DECISIONS.md#gmpc-cbf-plain-penalty). ``"backup"``
            needs a task with a backup controller and costs a backup rollout per
            predicted state.
        seed: Seed of the noise generator until ``reset`` is given one.
        compile: Compile the rollout, scoring and averaging with ``torch.compile``
            (the noise is drawn eagerly from the generator, so seeding is
            unchanged). The first update per batch size pays the compile.
        num_threads: Intra-op threads while planning (set and restored); ``None`` leaves torch's.
            Default 1, as for GMPC (DECISIONS.md#planner-threads).
        dtype: Floating dtype of the rollouts.
        noise_dtype: The dtype the standard normal draws of the perturbations are made in,
            ``"float32"`` (default) or ``"float64"``; they are then cast to ``dtype`` and scaled. A
            float32 draw is about 6x cheaper than a float64 one (the largest part of a native MPPI
            step after the rollouts) and its rounding (1e-7 relative) is far below what sampling
            cares about; the draws are seeded as before, so runs repeat, but they are other numbers
            than float64 draws (DECISIONS.md#mppi-noise-dtype).
        backend: Where the samples' rollouts and costs run: ``"torch"`` (:class:`PenalisedCost`,
            the reference), ``"native"`` (the generated C kernel of :mod:`agents.native_planner`,
            equal to rounding; needs ``compile=False`` and ``dtype=torch.float64``, else
            ``ValueError``) or ``"auto"`` (default): ``"native"`` unless the config asks for
            ``compile=True`` or another dtype. Where the kernel cannot be built (no C compiler, an
            untraceable task function) ``"auto"`` and ``"native"`` run ``"torch"`` with a
            ``RuntimeWarning`` (:attr:`MPPI.backend`, :attr:`MPPI.native_error`;
            DECISIONS.md#gmpc-native).
    """

    horizon: int = 20
    samples: int = 1024
    temperature: float = 0.03
    noise_scale: float = 1.0
    noise_sigma: tuple[float, ...] | None = None
    control_cost: bool = False
    include_nominal: bool = True
    iterations: int = 1
    penalty_weight: float | None = None
    penalty_margin: float | None = None
    penalty_on: PenaltyOn = "safety"
    seed: int = 0
    compile: bool = False
    num_threads: int | None = 1
    dtype: torch.dtype = torch.float64
    noise_dtype: Literal["float32", "float64"] = "float32"
    backend: Literal["auto", "torch", "native"] = "auto"

    def __post_init__(self) -> None:
        native_requested(self.backend, self.compile, self.dtype)
        if self.noise_dtype not in ("float32", "float64"):
            raise ValueError(f"noise_dtype must be 'float32' or 'float64', got {self.noise_dtype!r}")
        check_penalty_on(None, self.penalty_on)
        check_count("horizon", self.horizon, 1)
        check_count("samples", self.samples, 1)
        check_count("iterations", self.iterations, 1)
        check_count("seed", self.seed, 0)
        if self.num_threads is not None:
            check_count("num_threads", self.num_threads, 1)
        if not (self.temperature > 0 and math.isfinite(self.temperature)):
            raise ValueError(f"temperature must be finite and > 0, got {self.temperature}")
        if not (self.noise_scale > 0 and math.isfinite(self.noise_scale)):
            raise ValueError(f"noise_scale must be finite and > 0, got {self.noise_scale}")
        if self.noise_sigma is not None and any(not (s > 0 and math.isfinite(s)) for s in self.noise_sigma):
            raise ValueError(f"noise_sigma entries must be finite and > 0, got {self.noise_sigma}")


@dataclass
class MPPIStats:
    """Counters since the last :meth:`MPPI.reset`.

    Attributes:
        solves: Calls of :meth:`MPPI.plan`.
        evaluations: Batched rollout-and-cost calls (``iterations`` per solve;
            each scores ``B * K`` plans).
        fallbacks: Problems whose samples all had a non-finite cost, which kept
            the shifted previous plan.
        last_evaluations: Evaluations of the latest solve.
    """

    solves: int = 0
    evaluations: int = 0
    fallbacks: int = 0
    last_evaluations: int = 0
    #: Effective sample size ``1 / sum w^2`` of the latest update, per problem.
    last_effective_samples: list[float] = field(default_factory=list)


class MPPI:
    """Receding-horizon MPPI over Problem 4's penalised cost.

    Args:
        task: The task model.
        config: Settings; the defaults are the tuned ones.

    Attributes:
        task: The task model.
        config: The settings.
        cost: The shared penalised cost.
        stats: Counters, reset by :meth:`reset`.
        backend: The backend in use: ``config.backend``, or ``"torch"`` where the native kernel
            could not be built.
        native_error: Why the native kernel could not be built (``None``: it was, or not asked for).
    """

    def __init__(self, task: TaskModel, config: MPPIConfig | None = None) -> None:
        self.task = task
        self.config = MPPIConfig() if config is None else config
        cfg = self.config
        self.cost = PenalisedCost.for_task(task, cfg.penalty_weight, cfg.penalty_margin, cfg.penalty_on)
        low, high = action_box(task, cfg.dtype)
        self._low, self._high = low, high
        self._mid = (high + low) / 2
        half = (high - low) / 2
        if cfg.noise_sigma is not None:
            if len(cfg.noise_sigma) != task.nu:
                raise ValueError(f"noise_sigma must have {task.nu} entries, got {len(cfg.noise_sigma)}")
            self._sigma = torch.tensor(cfg.noise_sigma, dtype=cfg.dtype)
        else:
            self._sigma = cfg.noise_scale * half
        self._generators = [torch.Generator().manual_seed(cfg.seed)]
        self._step: Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor, Tensor]] = self._weighted_update
        if cfg.compile:
            self._step = compile_solver(self._weighted_update)
        self.stats = MPPIStats()
        self.backend: str = "torch"
        self.native_error: str | None = None
        self._kernel: PlannerKernel | None = None
        if native_requested(cfg.backend, cfg.compile, cfg.dtype):
            self._kernel, self.native_error = planner_kernel_or_none(self.cost, "MPPI")
            self.backend = "torch" if self._kernel is None else "native"
        self._V: Tensor | None = None
        self._last_x: Tensor | None = None

    @classmethod
    def from_env(cls, env: Any, config: MPPIConfig | None = None) -> MPPI:
        """Build from a SafeNav env (its public ``env.unwrapped.task``)."""
        return cls(env.unwrapped.task, config)

    # --- Agent protocol -----------------------------------------------------
    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        """Forget the warm start and counters; reseed the noise if a seed is given.

        One ``int`` reseeds the single generator every batch draws from. A sequence
        of seeds gives problem ``b`` of the next batches its own generator seeded
        with ``seed[b]``, so that a problem's noise (and so its result) does not
        depend on the batch it is planned in (``evaluate`` on a batch passes the
        episode seeds); problem ``b`` then draws exactly what a single problem
        reset with ``seed[b]`` draws. With ``seed=None`` the generators continue
        their streams.
        """
        if isinstance(seed, int):
            self._generators = [self._generators[0].manual_seed(seed)]
        elif seed is not None:
            seeds = list(seed)
            if not seeds:
                raise ValueError("reset(seed=...) needs at least one seed")
            self._generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        self._V = None
        self._last_x = None
        self.stats = MPPIStats()

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """First input of the plan from ``info["state"]`` (or ``obs``), float64 ``(nu,)`` in the box."""
        state = info["state"] if info is not None and "state" in info else obs
        return self.plan(torch.as_tensor(np.asarray(state, dtype=np.float64)))[0].numpy()

    # --- planning -----------------------------------------------------------
    def plan(self, x: Tensor | np.ndarray) -> Tensor:
        """One MPPI solve from states ``x (B, nx)`` (or ``(nx,)``); returns first inputs ``(B, nu)``.

        Warm-starts from the previous plan shifted by one step (a batch of a
        different size starts from the box centre).
        """
        cfg = self.config
        xb, _ = to_state_batch(self.task, x, cfg.dtype)
        B = xb.shape[0]
        if self._V is not None and self._V.shape[0] == B:
            V = shift_plan(self._V)
        else:
            V = self._mid.expand(B, cfg.horizon, self.task.nu).clone()
        with num_threads(cfg.num_threads), torch.no_grad():
            for _ in range(cfg.iterations):
                V = self.update(xb, V, self.sample_noise(B))
        self._V = V
        self._last_x = xb
        self.stats.solves += 1
        self.stats.evaluations += cfg.iterations
        self.stats.last_evaluations = cfg.iterations
        return torch.minimum(torch.maximum(V[:, 0, :], self._low), self._high)

    def sample_noise(self, batch: int) -> Tensor:
        """Perturbations ``(batch, K, H, nu)`` (sample 0 zero if ``include_nominal``).

        Drawn from the per-problem generators of :meth:`reset` when there is one per
        problem, else from the single generator.

        Raises:
            ValueError: the last reset gave per-problem seeds for another batch size.
        """
        cfg = self.config
        shape = (cfg.samples, cfg.horizon, self.task.nu)
        gens = self._generators
        draw = torch.float32 if cfg.noise_dtype == "float32" else torch.float64
        if len(gens) == 1:
            noise = torch.randn((batch, *shape), generator=gens[0], dtype=draw)
        elif len(gens) == batch:
            noise = torch.stack([torch.randn(shape, generator=g, dtype=draw) for g in gens])
        else:
            raise ValueError(f"reset gave {len(gens)} per-problem seeds, but the batch has {batch} problems")
        noise = noise.to(cfg.dtype) * self._sigma
        if cfg.include_nominal:
            noise[:, 0] = 0.0
        return noise

    def update(self, x: Tensor, V: Tensor, noise: Tensor) -> Tensor:
        """One MPPI update (stateless apart from the counters).

        Args:
            x: States ``(B, nx)``.
            V: Nominal plans ``(B, H, nu)`` inside the box.
            noise: Perturbations ``(B, K, H, nu)``.

        Returns:
            The updated plans ``(B, H, nu)``, inside the box.
        """
        V_new, failed, ess = self._step(x, V, noise)
        self.stats.last_effective_samples = ess.tolist()
        if bool(failed.any()):
            self.stats.fallbacks += int(failed.sum())
            V_new = torch.where(failed.view(-1, 1, 1), V, V_new)
        return V_new

    def _weighted_update(self, x: Tensor, V: Tensor, noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The pure part of :meth:`update`: ``(V_new (B, H, nu), failed (B,), effective samples (B,))``."""
        cfg = self.config
        B = V.shape[0]
        U = torch.minimum(torch.maximum(V.unsqueeze(1) + noise, self._low), self._high)  # (B, K, H, nu)
        if self._kernel is not None:
            costs = torch.from_numpy(self._kernel.values(x, U))  # (B, K), in C
        else:
            costs, _ = self.cost(x.unsqueeze(1), U)  # (B, K)
        if cfg.control_cost:
            E = U - V.unsqueeze(1)
            costs = costs + cfg.temperature * (V.unsqueeze(1) * E / self._sigma**2).sum((-1, -2))
        costs = torch.where(torch.isfinite(costs), costs, torch.full_like(costs, float("inf")))
        best = costs.min(-1, keepdim=True).values
        failed = ~torch.isfinite(best.squeeze(-1))
        weights = torch.softmax(-(costs - torch.where(failed.unsqueeze(-1), 0.0, best)) / cfg.temperature, dim=-1)
        V_new = (weights.view(B, -1, 1, 1) * U).sum(1)
        # A convex combination of in-box inputs, but its rounding can step an ulp outside: clip it back.
        V_new = torch.minimum(torch.maximum(V_new, self._low), self._high)
        return V_new, failed, 1.0 / (weights * weights).sum(-1)

    # --- inspection ---------------------------------------------------------
    @property
    def last_plan(self) -> Tensor | None:
        """The latest nominal plan ``(B, H, nu)`` (before the shift), or None."""
        return self._V

    @property
    def last_trajectory(self) -> Tensor | None:
        """The trajectory ``(B, H+1, nx)`` the latest plan predicts, or None."""
        if self._V is None or self._last_x is None:
            return None
        with torch.no_grad():
            return self.cost(self._last_x, self._V)[1]
