"""The CBF-QP safety filter for ``N`` states at once: one batched evaluation of the conditions, one batched solve.

:class:`BatchSafetyFilter` is the batched form of one :class:`~wrappers.cbf.filter.SafetyFilter`
(same system, conditions, input box and :class:`~wrappers.cbf.filter.SafetyFilterConfig`), for
vector envs: ``filter(x (N, nx), u_nom (N, nu))`` gives every state the input the single filter
gives it, with the same status, fallback and report, within rounding. It needs no Gymnasium.

One call is three batched passes, each over all ``N`` states:

1. the conditions ``(h, a, b)``: the backup-set CBF's generated C loops over the states in one
   ``ctypes`` call (:meth:`~wrappers.cbf.backup.BackupConditions.batch`), the HOCBF conditions run
   their SymPy-generated numpy code on the whole batch
   (:meth:`~wrappers.cbf.conditions.BarrierConditions.batch`);
2. the QPs: :meth:`~wrappers.cbf.filter.SafetyFilter.solve_batch`, the single filter's own solver
   path vectorised in numpy (inactive check, the scalar input's closed forms, the exact
   enumeration of :func:`~wrappers.cbf.qp.project_2d_batch` for two inputs), OSQP per state only
   for three or more inputs, the least-violation fallback per infeasible state;
3. with the backup fallback: the verification of every QP input (one C call:
   :meth:`~wrappers.cbf.backup.BackupConditions.batch_accepts`) and the backup action of every
   state that needs it (:meth:`~wrappers.cbf.backup.BackupConditions.raw_backup_action`), then the
   non-finite policy for any state still without an input; 2 and 3 are the single filter's
   :meth:`~wrappers.cbf.filter.SafetyFilter.decide`.

Conditions objects without the batched methods (a user's own
:class:`~wrappers.cbf.filter.ConditionEvaluator`) are evaluated state by state, with the same
results. Measurements: ``results/DECISIONS.md#batch-filter``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from wrappers.cbf.filter import FilterResult, SafetyFilter, SafetyFilterConfig

__all__ = ["BatchFilterResult", "BatchSafetyFilter"]


@dataclass(frozen=True)
class BatchFilterResult:
    """What one :meth:`BatchSafetyFilter.filter` call did, per state: :class:`FilterResult`'s fields as arrays.

    Attributes:
        nominal: The nominal inputs ``(N, nu)`` as given (a copy).
        filtered: The applied inputs ``(N, nu)``, finite and inside the box.
        active: ``(N,)`` bool: the filter changed the box-clipped nominal input.
        infeasible: ``(N,)`` bool: no input in the box satisfies the conditions.
        slack: ``(N,)``: the largest condition violation of the applied input (0 if none; ``inf``
            where a condition is not finite).
        status: ``(N,)`` object array of :attr:`FilterResult.status` strings.
        fallback: ``(N,)`` object array of :attr:`FilterResult.fallback` strings.
        solve_time: Wall time in seconds of the whole batched call (all ``N`` states: conditions,
            QPs, verification), not of one state.
        barrier_values: ``h_i(x)`` ``(N, m)``.
        condition_values: ``a_i + b_i u - qp_margin`` at the applied inputs ``(N, m)``.
        timings: Where ``solve_time`` went, in seconds: ``"conditions"`` (the batched evaluation),
            ``"solve"`` (the QPs), ``"verify"`` (verification, backup actions and the non-finite
            policy; next to nothing without the backup fallback) and ``"report"`` (checks, slack and the rest).
        backup: ``(N,)`` object array of the chosen backups' names with several backups
            (:attr:`FilterResult.backup`), else ``None``.
    """

    nominal: np.ndarray
    filtered: np.ndarray
    active: np.ndarray
    infeasible: np.ndarray
    slack: np.ndarray
    status: np.ndarray
    fallback: np.ndarray
    solve_time: float
    barrier_values: np.ndarray = field(repr=False)
    condition_values: np.ndarray = field(repr=False)
    timings: dict[str, float] = field(default_factory=dict, repr=False)
    backup: np.ndarray | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.filtered.shape[0])

    def item(self, i: int) -> FilterResult:
        """State ``i``'s result as a :class:`FilterResult` (its ``solve_time`` is the batch call's)."""
        return FilterResult(
            nominal=self.nominal[i].copy(),
            filtered=self.filtered[i].copy(),
            active=bool(self.active[i]),
            infeasible=bool(self.infeasible[i]),
            slack=float(self.slack[i]),
            status=str(self.status[i]),
            solve_time=self.solve_time,
            barrier_values=self.barrier_values[i].copy(),
            condition_values=self.condition_values[i].copy(),
            fallback=self.fallback[i],
            backup=None if self.backup is None else self.backup[i],
        )


class BatchSafetyFilter:
    """The batched form of a :class:`SafetyFilter`: ``N`` states per call, the same answers.

    Args:
        single: The filter to batch (its conditions, box, weights, config and OSQP problem are
            shared, not copied).
        state_dim: ``nx``, if ``single`` has not compiled its conditions yet.

    Attributes:
        single: The wrapped :class:`SafetyFilter`.
        nu: Input dimension.
        u_low: Lower input bounds ``(nu,)``.
        u_high: Upper input bounds ``(nu,)``.

    Raises:
        ValueError: ``single`` is not a :class:`SafetyFilter`, or its conditions are not built
            and ``state_dim`` is not given (or disagrees with them).
    """

    def __init__(self, single: SafetyFilter, state_dim: int | None = None) -> None:
        if not isinstance(single, SafetyFilter):
            raise ValueError(f"BatchSafetyFilter needs a SafetyFilter, got {type(single).__name__}")
        self.single = single
        self._cond = single.evaluator(state_dim)
        self.nu = single.nu
        self.u_low, self.u_high = single.u_low, single.u_high
        nx = single.nx if single.nx is not None else getattr(self._cond, "nx", state_dim)
        if nx is None:
            raise ValueError("BatchSafetyFilter needs the state dimension: pass state_dim")
        self.nx = int(nx)

    @property
    def config(self) -> SafetyFilterConfig:
        """The single filter's settings."""
        return self.single.config

    @property
    def m(self) -> int:
        """Number of conditions per state."""
        return self.single.m

    @property
    def uses_backup(self) -> bool:
        """The backup fallback is on (:attr:`SafetyFilter.uses_backup`)."""
        return self.single.uses_backup

    @property
    def backend(self) -> str | None:
        """How the conditions are evaluated (``"compiled"`` or ``"torch"``)."""
        return self.single.backend

    # --- evaluation --------------------------------------------------------------------------------------------------
    def conditions(self, x: np.ndarray, u_ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The barrier values and conditions at ``N`` states in one batched evaluation.

        Args:
            x: States ``(N, nx)``.
            u_ref: Linearisation points ``(N, nu)`` of ``frozen_input`` barriers (default zeros).

        Returns:
            ``h (N, m)``, ``a (N, m)``, ``b (N, m, nu)``: the conditions read ``a + b u >= 0``.

        Raises:
            ValueError: wrong shapes or non-finite entries.
        """
        x = self._check("x (the states)", x, self.nx)
        u = np.zeros((x.shape[0], self.nu)) if u_ref is None else self._check("u_ref", u_ref, self.nu, x.shape[0])
        return self._conditions(x, u)

    def _conditions(
        self, x: np.ndarray, u: np.ndarray, keys: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        batch = getattr(self._cond, "batch", None)
        if callable(batch):
            # Several backups remember their choice per episode key (MultiBackupConditions.keyed).
            h, a, b = batch(x, u, keys=keys) if getattr(self._cond, "keyed", False) else batch(x, u)
            return np.asarray(h, np.float64), np.asarray(a, np.float64), np.asarray(b, np.float64)
        rows = [self._cond(x[i], u[i]) for i in range(x.shape[0])]  # a user's evaluator without a batch method
        h, a, b = (np.stack([np.asarray(r[j], np.float64) for r in rows]) for j in range(3))
        return h, a, b.reshape(x.shape[0], self.m, self.nu)

    def _accepts(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        batch = getattr(self._cond, "batch_accepts", None)
        if callable(batch):
            return np.asarray(batch(x, u), dtype=bool)
        return np.array([bool(self._cond.accepts(x[i], u[i])) for i in range(x.shape[0])], dtype=bool)  # type: ignore[attr-defined]

    # --- filtering ---------------------------------------------------------------------------------------------------
    def reset_episode(self, keys: np.ndarray | Sequence[int] | None = None) -> None:
        """A new episode for every key (or those of ``keys``): their next state without an answer warns again.

        :meth:`SafetyFilter.reset_episode` of :attr:`single` (the keys are :meth:`filter`'s ``keys``).
        """
        self.single.reset_episode(None if keys is None else [int(k) for k in np.asarray(keys).reshape(-1)])

    def filter(
        self,
        x: np.ndarray,
        u_nom: np.ndarray,
        keys: np.ndarray | Sequence[int] | None = None,
        plans: np.ndarray | Sequence[np.ndarray | None] | None = None,
    ) -> tuple[np.ndarray, BatchFilterResult]:
        """Minimally correct every ``u_nom[i]`` at state ``x[i]``, as :meth:`SafetyFilter.filter` does each.

        Args:
            x: States ``(N, nx)``, finite.
            u_nom: Nominal inputs ``(N, nu)`` (any finite values; the outputs are in the box).
            keys: The episode key of each state ``(N,)`` (the vector wrapper: its env indices) for the
                once-per-episode non-finite warning (:meth:`SafetyFilter.decide`), each key's committed
                plan and, with several backups, its chosen backup; default ``0 .. N-1``.
            plans: The planners' plans, ``(N, H, nu)`` or one ``(H, nu)`` array (or ``None``) per state:
                row ``i`` is checked as :meth:`SafetyFilter.filter` checks its ``plan`` (gatekeeper:
                accepted, the nominal input passes with status ``"plan"``; a key's committed plan is
                followed at an uncertified state, ``"committed_plan"``). ``None``: no plans (a key's
                committed plan is still followed).

        Returns:
            The filtered inputs ``(N, nu)`` float64 (a new array) and the :class:`BatchFilterResult`.

        Raises:
            ValueError: ``x`` or ``u_nom`` of the wrong shape or not finite, ``keys`` not ``(N,)`` ints, or
                ``plans`` not ``N`` finite ``(H, nu)`` plans.
            NonFiniteConditionError: a state without an answer and no input to give it, as
                :meth:`SafetyFilter.filter` raises. Other solver trouble never raises (see
                ``BatchFilterResult.status``).
        """
        start = time.perf_counter()
        x = self._check("x (the states)", x, self.nx)
        u_nom = self._check("u_nom", u_nom, self.nu, x.shape[0])
        if keys is not None:
            keys = np.asarray(keys)
            if keys.shape != (x.shape[0],) or not np.issubdtype(keys.dtype, np.integer):
                raise ValueError(f"keys must be ({x.shape[0]},) ints, got {keys.dtype} {keys.shape}")
        rows_plans = self._plans(plans, x.shape[0])
        t_cond = time.perf_counter()
        h, a, b = self._conditions(x, u_nom, keys)
        t_solve = time.perf_counter()
        parts: dict[str, float] = {}
        key_of = np.arange(x.shape[0]) if keys is None else keys
        planned = self._planned(x, u_nom, rows_plans, key_of)
        if planned:
            u, status, infeasible, fallback = self._decide_rest(x, h, a, b, u_nom, keys, planned, parts)
        else:
            u, status, infeasible, fallback = self.single.decide(x, h, a, b, u_nom, self._accepts, keys, parts)
        cond, slack, active = self.single.summarise(a, b, u, u_nom)
        end = time.perf_counter()
        result = BatchFilterResult(
            nominal=u_nom.copy(),
            filtered=u.copy(),
            active=active,
            infeasible=infeasible,
            slack=slack,
            status=status,
            fallback=fallback,
            solve_time=end - start,
            barrier_values=h,
            condition_values=cond,
            backup=self._chosen(x.shape[0], keys),
            timings={
                "conditions": t_solve - t_cond,
                "solve": parts["solve"],
                "verify": parts["verify"],
                "report": (end - start) - (t_solve - t_cond) - parts["solve"] - parts["verify"],
            },
        )
        return u, result

    def _plans(self, plans: object, n: int) -> list[np.ndarray | None] | None:
        """``plans`` as ``n`` rows of ``(H, nu)`` float64 arrays or ``None``; ``None`` for no plans at all.

        Raises:
            ValueError: not ``n`` rows, or a row not a finite ``(H, nu)`` array.
        """
        if plans is None:
            return None
        rows = list(np.asarray(plans, dtype=np.float64)) if isinstance(plans, np.ndarray) else list(plans)  # type: ignore[call-overload]
        if len(rows) != n:
            raise ValueError(f"plans must have one plan (or None) per state: {n}, got {len(rows)}")
        out: list[np.ndarray | None] = []
        for i, p in enumerate(rows):
            if p is None:
                out.append(None)
                continue
            arr = np.asarray(p, dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != self.nu or arr.shape[0] < 1 or not np.all(np.isfinite(arr)):
                raise ValueError(f"plans[{i}] must be finite with shape (H, {self.nu}), H >= 1, got shape {arr.shape}")
            out.append(arr)
        return out

    def _planned(
        self, x: np.ndarray, u_nom: np.ndarray, plans: list[np.ndarray | None] | None, keys: np.ndarray
    ) -> dict[int, tuple[np.ndarray, str]]:
        """Row -> (input, status) of the rows the plan path decides (:meth:`SafetyFilter._plan_input`, per row).

        Only rows with a plan or whose key has a committed plan are looked at; the others go to the
        single-step filter, as the single filter's do.
        """
        single = self.single
        out: dict[int, tuple[np.ndarray, str]] = {}
        for i in range(x.shape[0]):
            plan = None if plans is None else plans[i]
            key = int(keys[i])
            if plan is None and not single.has_committed_plan(key):
                continue
            decided = single._plan_input(x[i], u_nom[i], plan, key)
            if decided is not None:
                out[i] = decided
        return out

    def _decide_rest(
        self,
        x: np.ndarray,
        h: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        u_nom: np.ndarray,
        keys: np.ndarray | None,
        planned: dict[int, tuple[np.ndarray, str]],
        parts: dict[str, float],
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`SafetyFilter.decide` on the rows the plan path left, the planned rows' inputs put in place."""
        n = x.shape[0]
        u = np.empty((n, self.nu))
        status = np.empty(n, dtype=object)
        infeasible = np.zeros(n, dtype=bool)
        fallback = np.empty(n, dtype=object)
        for i, (ui, st) in planned.items():
            u[i], status[i], fallback[i] = ui, st, "none" if st == "plan" else "plan"
        rest = np.array([i for i in range(n) if i not in planned], dtype=int)
        parts["solve"] = parts["verify"] = 0.0
        if rest.size:
            sub_keys = rest if keys is None else keys[rest]
            ur, sr, ir, fr = self.single.decide(
                x[rest], h[rest], a[rest], b[rest], u_nom[rest], self._accepts, sub_keys, parts
            )
            u[rest], status[rest], infeasible[rest], fallback[rest] = ur, sr, ir, fr
        return u, status, infeasible, fallback

    def _chosen(self, n: int, keys: np.ndarray | None) -> np.ndarray | None:
        """The chosen backups' names ``(N,)`` (several backups), else ``None``."""
        if not getattr(self._cond, "keyed", False):
            return None
        return np.array(self.single.chosen_backups(np.arange(n) if keys is None else keys), dtype=object)

    @staticmethod
    def _check(name: str, value: object, cols: int, rows: int | None = None) -> np.ndarray:
        arr = np.array(value, dtype=np.float64)  # a copy: the caller's array is never touched
        want = f"({'N' if rows is None else rows}, {cols})"
        if arr.ndim != 2 or arr.shape[1] != cols or (rows is not None and arr.shape[0] != rows):
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = np.flatnonzero(~np.isfinite(arr).all(1))
            raise ValueError(f"{name} must be finite; rows {bad[:10].tolist()} are not")
        return arr
