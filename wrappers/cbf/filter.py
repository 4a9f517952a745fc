"""The CBF-QP safety filter (stage 2 of the paper).

For a control-affine system ``x_dot = f(x) + g(x) u``, barriers ``h_i`` with
their relative degrees and an input box, :class:`SafetyFilter` returns::

    u* = argmin_u  (u - u_nom)^T W (u - u_nom)
         s.t.      a_i(x) + b_i(x) . u >= qp_margin  for every barrier i
                   u_low <= u <= u_high

where ``a_i + b_i . u >= 0`` is the higher-order CBF condition of barrier ``i``
(:func:`wrappers.cbf.barrier.affine_condition`; evaluated by the compiled
:class:`wrappers.cbf.barrier.BarrierConditions`). It needs no Gymnasium.

Solver path, cheapest first (each returns the exact QP solution):

1. the clipped nominal input already satisfies every condition: returned as is;
2. one condition (``joint`` with one barrier, or one stage of ``sequential``)
   and a scalar input, several conditions and a scalar input (an interval), or
   one condition whose halfspace projection stays in the box: closed form;
3. otherwise, for two inputs, the exact enumeration of :func:`wrappers.cbf.qp.project_2d_batch`,
   else OSQP, set up once per filter and updated and warm-started per call;
4. if that QP is infeasible (the box leaves no input that satisfies every
   condition), the penalised-slack problem ``min (u - u_nom)^T W (u - u_nom) +
   slack_penalty ||s||^2`` s.t. ``a + b u + s >= qp_margin``, ``s >= 0`` and the box
   gives the least-violating input. With ``s`` eliminated it is a piecewise
   quadratic in ``u`` alone, solved exactly by a projected Newton method (OSQP
   needs thousands of iterations on it, DECISIONS.md#least-violation-solver). It
   is flagged ``infeasible`` and its violation reported; nothing raises and the
   output is always finite and inside the box.

The path is written once, for ``N`` states (:meth:`SafetyFilter.solve_batch`, over
:meth:`wrappers.cbf.qp.BoxQP.solve_rows`): :meth:`SafetyFilter.filter` runs it with ``N = 1``,
:class:`wrappers.cbf.batch.BatchSafetyFilter` with one state per env of a vector env, so both
take the same decisions (DECISIONS.md#batch-filter).

Modes:

- ``"joint"`` (default): every barrier in one QP.
- ``"sequential"``: the paper's prioritised filtering for the quadrotor
  (section IV-B): "four prioritized CBF-QPs, each associated with a particular
  boundary ... solved sequentially according to proximity, with the solution of
  one QP used as the reference input for the next, thereby producing a
  safety-prioritized filtering mechanism". The paper does not say whether the
  nearest boundary is solved first or last. A later QP can undo an earlier
  one's correction, and only the last QP's condition is guaranteed to hold for
  the applied input, so *safety-prioritised* means the most urgent (nearest)
  boundary must come last. The default ``sequential_order="nearest_last"``
  therefore solves the QPs from the farthest barrier (largest ``h``) to the
  nearest (smallest ``h``); ``"nearest_first"`` is the other reading (the
  nearest boundary's QP solved first, as "solved sequentially according to
  proximity" also reads). Proximity is the barrier value ``h(x)`` (for the room
  walls: the distance to the wall). On the quadrotor the two orders gave about
  the same safety rates (DECISIONS.md#quadrotor-barrier-form).

``frozen_input`` barriers (the paper's eq. 10) are linearised in ``u`` at the
nominal input, once per call and in both modes; this is exact when their
condition is affine in ``u``, as it is for the paper's walls.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from wrappers.cbf import robust
from wrappers.cbf.barrier import Barrier, Dynamics
from wrappers.cbf.conditions import BarrierConditions
from wrappers.cbf.config import SafetyFilterConfig
from wrappers.cbf.qp import PATHS, BoxQP, rowsum

__all__ = ["ConditionEvaluator", "FilterResult", "SafetyFilter", "SafetyFilterConfig"]

#: What :attr:`FilterResult.fallback` reports: the QP's own input (``"none"``), the penalised-slack
#: input, the backup controller's input, or the box-clipped nominal input (no conditions to use).
Fallback = Literal["none", "least_violation", "backup", "clipped_nominal"]
_PATH_NAMES = np.array(PATHS, dtype=object)
#: Path codes from here on mean that no solver had an answer (the clipped reference was returned).
_CLIPPED = PATHS.index("infeasible")


class ConditionEvaluator(Protocol):
    """What :class:`SafetyFilter` needs of its conditions (:class:`BarrierConditions` and
    :class:`~wrappers.cbf.backup.BackupConditions` both have it).

    Attributes:
        m: Number of conditions.
        backend: How they are evaluated (reported by :attr:`SafetyFilter.backend`).
    """

    m: int
    backend: str

    def __call__(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``x (nx,)``, ``u_ref (nu,)`` -> ``h (m,)``, ``a (m,)``, ``b (m, nu)``: the conditions ``a + b u >= 0``."""
        ...


@dataclass(frozen=True)
class FilterResult:
    """What one :meth:`SafetyFilter.filter` call did.

    Attributes:
        nominal: The nominal input ``(nu,)`` as given (a copy).
        filtered: The applied input ``(nu,)``, finite and inside the box.
        active: The filter changed the box-clipped nominal input (by more than
            ``active_tol``); ``intervened`` is an alias.
        infeasible: No input in the box satisfies the barrier conditions (in
            ``sequential`` mode: of some stage); ``filtered`` is then the
            least-violating input.
        slack: The largest violation ``max_i max(0, qp_margin - a_i - b_i u)`` of the
            applied input over all conditions (0 when every condition holds).
        status: ``"inactive"`` (the clipped nominal input is safe),
            ``"closed_form"``, ``"solved"`` (OSQP), ``"slack"`` (infeasible,
            least-violating input of the penalised-slack problem), ``"backup"`` (infeasible, and
            the backup fallback applied the backup action), ``"uncertified"`` (the QP's input
            failed the backup verification: the backup action was applied), ``"fallback"``
            (every solver failed: the clipped nominal input, or the backup action if there is
            one) or ``"nonfinite_condition"`` (a barrier condition evaluated to inf/NaN at
            this state; the clipped nominal input, or the backup action if there is one).
            Sequential mode joins the stages' statuses with ``"+"``.
        fallback: Where the applied input came from when it is not the QP's:
            ``"least_violation"``, ``"backup"``, ``"clipped_nominal"``; ``"none"`` otherwise.
        solve_time: Wall time of the whole call in seconds (conditions and QP).
        barrier_values: ``h_i(x)`` of every barrier ``(m,)``.
        condition_values: ``a_i + b_i u - qp_margin`` at the applied input ``(m,)``.
    """

    nominal: np.ndarray
    filtered: np.ndarray
    active: bool
    infeasible: bool
    slack: float
    status: str
    solve_time: float
    barrier_values: np.ndarray = field(repr=False)
    condition_values: np.ndarray = field(repr=False)
    fallback: Fallback = "none"

    @property
    def intervened(self) -> bool:
        """Alias of ``active``."""
        return self.active


def _as_vector(name: str, value: object, size: int | None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        want = f"({size},)" if size is not None else "(n,)"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


class SafetyFilter:
    """A CBF-QP safety filter for ``x_dot = f(x) + g(x) u`` with an input box.

    Args:
        f: Drift ``(..., nx) -> (..., nx)``, torch, differentiable; may be ``None`` when ``conditions``
            are given (they carry their own model).
        g: Input matrix ``(..., nx) -> (..., nx, nu)``, torch, differentiable (``None`` as ``f``).
        barriers: ``m >= 1`` :class:`~wrappers.cbf.barrier.Barrier` objects (may be empty when
            ``conditions`` is given; ignored then).
        u_low: Lower input bounds ``(nu,)``.
        u_high: Upper input bounds ``(nu,)``, ``>= u_low``.
        config: Solver settings; default :class:`SafetyFilterConfig()`.
        state_dim: ``nx``. If given, the barrier conditions are compiled now;
            otherwise on the first :meth:`filter` call.
        probe_states: States ``(P, nx)`` at which the compiled conditions are
            checked against autograd (see :class:`~wrappers.cbf.barrier.BarrierConditions`).
        conditions: Use these conditions instead of building :class:`BarrierConditions`
            from ``barriers`` (any :class:`ConditionEvaluator`, e.g.
            :class:`~wrappers.cbf.backup.BackupConditions`); ``state_dim`` defaults to its ``nx``.
            With a robust config (``disturbance_bound > 0`` or ``iss_epsilon``) they must have a
            ``with_disturbance(Disturbance | None)`` method (both shipped evaluators do): the
            filter uses the copy it returns (:meth:`evaluator`), so the config decides.
        disturbance_matrix: ``D (nx, nd)`` of the disturbance ``x_dot = f + g u + D d`` that
            ``config.disturbance_bound`` bounds; ``None`` (default) is the identity (every state
            rate disturbed). Validated even for the nominal config.

    Attributes:
        disturbance: The :class:`~wrappers.cbf.robust.Disturbance` the conditions are tightened
            against, ``None`` for the nominal filter (or before the state dimension is known).

    Raises:
        ValueError: empty barrier list, a non-``Barrier`` entry, bounds of the
            wrong shape, non-finite or ``u_low > u_high``, weights of the wrong
            length, a ``disturbance_matrix`` that is not finite ``(nx, nd)``, a robust config
            with conditions that cannot be tightened, or ``mode="sequential"`` with backup conditions.
    """

    def __init__(
        self,
        f: Dynamics | None,
        g: Dynamics | None,
        barriers: Sequence[Barrier],
        u_low: Sequence[float] | np.ndarray,
        u_high: Sequence[float] | np.ndarray,
        config: SafetyFilterConfig | None = None,
        state_dim: int | None = None,
        probe_states: np.ndarray | None = None,
        conditions: ConditionEvaluator | None = None,
        disturbance_matrix: np.ndarray | Sequence[Sequence[float]] | None = None,
    ) -> None:
        self.config = SafetyFilterConfig() if config is None else config
        if not isinstance(self.config, SafetyFilterConfig):
            raise ValueError(f"config must be a SafetyFilterConfig, got {type(self.config).__name__}")
        barriers = [] if conditions is not None else list(barriers)
        has_backup = callable(getattr(conditions, "backup_action", None))
        if conditions is not None:
            if not callable(conditions) or not isinstance(getattr(conditions, "m", None), int) or conditions.m < 1:
                raise ValueError("conditions must be callable (x, u_ref) -> (h, a, b) with an int attribute m >= 1")
            if self.config.infeasible_fallback == "backup" and not has_backup:
                raise ValueError("infeasible_fallback='backup' needs conditions with a backup_action(x) method")
        elif self.config.infeasible_fallback == "backup":
            raise ValueError("infeasible_fallback='backup' needs conditions with a backup_action(x) method")
        elif not barriers:
            raise ValueError("SafetyFilter needs at least one barrier")
        for b in barriers:
            if not isinstance(b, Barrier):
                raise ValueError(f"barriers must be wrappers.Barrier instances, got {type(b).__name__}")
        if conditions is None and (not callable(f) or not callable(g)):
            raise ValueError("f and g must be callables (..., nx) -> (..., nx) and (..., nx) -> (..., nx, nu)")
        if has_backup and self.config.mode == "sequential":
            raise ValueError(
                "mode='sequential' cannot be used with backup conditions: the backup-set CBF's conditions certify "
                "one backup trajectory together (and its verification applies the backup), so prioritising them "
                "one by one has no meaning; use mode='joint'"
            )
        self.u_low = _as_vector("u_low", u_low, None)
        self.u_high = _as_vector("u_high", u_high, self.u_low.shape[0])
        if np.any(self.u_low > self.u_high):
            raise ValueError(
                f"u_low must be <= u_high elementwise, got u_low={self.u_low.tolist()}, u_high={self.u_high.tolist()}"
            )
        self.nu = self.u_low.shape[0]
        if self.nu == 0:
            raise ValueError("the input must have at least one dimension")
        w = self.config.weights
        if w is not None and len(w) != self.nu:
            raise ValueError(f"config.weights must have {self.nu} entries (one per input), got {len(w)}")
        self._w = np.ones(self.nu) if w is None else np.asarray(w, dtype=np.float64)
        self.f, self.g = f, g
        self.barriers = tuple(barriers)
        self.m = len(barriers) if conditions is None else int(conditions.m)
        self._probe_states = probe_states
        self._conditions: ConditionEvaluator | None = conditions
        #: The backup fallback is on (``infeasible_fallback`` "backup", or "auto" with a backup action).
        self.uses_backup = has_backup and self.config.infeasible_fallback in ("auto", "backup")
        self._verify = self.uses_backup and self.config.verify and callable(getattr(conditions, "accepts", None))
        self.nx: int | None = None
        k = self.m if self.config.mode == "joint" else 1
        self._qp = BoxQP(k, self._w, self.u_low, self.u_high, self.config)
        self._disturbance_matrix = robust.disturbance_matrix(disturbance_matrix, None)
        self.disturbance: robust.Disturbance | None = None
        if conditions is not None:
            nx = getattr(conditions, "nx", state_dim)
            self.nx = None if nx is None else int(nx)
            self._conditions = self._robust_conditions(conditions)
        elif state_dim is not None:
            self._compile(int(state_dim))

    def _make_disturbance(self, nx: int | None) -> robust.Disturbance | None:
        """The disturbance model of the config and ``disturbance_matrix`` for ``nx`` states (``None``: nominal)."""
        cfg = self.config
        return robust.make_disturbance(cfg.disturbance_bound, cfg.iss_epsilon, self._disturbance_matrix, nx)

    def _robust_conditions(self, conditions: ConditionEvaluator) -> ConditionEvaluator:
        """``conditions`` tightened as the config says: a copy by their ``with_disturbance`` where it differs."""
        self.disturbance = self._make_disturbance(self.nx)
        rebind = getattr(conditions, "with_disturbance", None)
        current = getattr(conditions, "disturbance", None)
        if self.disturbance is None:
            return conditions.with_disturbance(None) if current is not None and callable(rebind) else conditions  # type: ignore[attr-defined]
        if not callable(rebind):
            raise ValueError(
                "disturbance_bound > 0 or iss_epsilon needs conditions with a with_disturbance(...) method "
                f"(BarrierConditions, BackupConditions); {type(conditions).__name__} has none"
            )
        return conditions if self.disturbance.same_as(current) else rebind(self.disturbance)

    # --- set-up ---------------------------------------------------------------------------------------------------
    def _compile(self, nx: int) -> None:
        if nx < 1:
            raise ValueError(f"state_dim must be >= 1, got {nx}")
        self.nx = nx
        self.disturbance = self._make_disturbance(nx)
        assert self.f is not None and self.g is not None  # checked in __init__ when no conditions are given
        self._conditions = BarrierConditions(
            self.barriers,
            self.f,
            self.g,
            nx,
            self.nu,
            backend=self.config.backend,
            probe_states=self._probe_states,
            disturbance=self.disturbance,
        )

    @property
    def backend(self) -> str | None:
        """How the conditions are evaluated (``"compiled"`` or ``"torch"``); ``None`` before the first call."""
        return None if self._conditions is None else self._conditions.backend

    @property
    def verifies(self) -> bool:
        """The backup verification is on (``verify`` with the backup fallback and conditions that have ``accepts``)."""
        return self._verify

    def evaluator(self, state_dim: int | None = None) -> ConditionEvaluator:
        """The condition evaluator, compiled now for ``state_dim`` if it is not yet.

        Raises:
            ValueError: the conditions are not compiled yet and ``state_dim`` is not given, or it
                differs from the filter's ``nx``.
        """
        if self._conditions is None:
            if state_dim is None:
                raise ValueError("the conditions are not built yet: pass state_dim (the state dimension nx)")
            self._compile(int(state_dim))
        if state_dim is not None and self.nx is not None and int(state_dim) != self.nx:
            raise ValueError(f"state_dim {state_dim} differs from the filter's nx = {self.nx}")
        assert self._conditions is not None
        return self._conditions

    def conditions(self, x: np.ndarray, u_ref: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The barrier values and conditions at one state.

        Args:
            x: State ``(nx,)``.
            u_ref: Linearisation point ``(nu,)`` of ``frozen_input`` barriers (default zeros).

        Returns:
            ``h (m,)``, ``a (m,)``, ``b (m, nu)``: the conditions read ``a + b u >= 0``.
        """
        x = self._check_state(x)
        u_ref = np.zeros(self.nu) if u_ref is None else _as_vector("u_ref", u_ref, self.nu)
        assert self._conditions is not None
        return self._conditions(x, u_ref)

    def _check_state(self, x: object) -> np.ndarray:
        arr = _as_vector("x (the state)", x, self.nx)
        if self._conditions is None:
            self._compile(arr.shape[0])
        return arr

    # --- filtering -------------------------------------------------------------------------------------------------
    def filter(self, x: np.ndarray, u_nom: np.ndarray) -> tuple[np.ndarray, FilterResult]:
        """Minimally correct ``u_nom`` at state ``x``.

        Args:
            x: State ``(nx,)``.
            u_nom: Nominal input ``(nu,)`` (any finite values; the output is in the box).

        Returns:
            The filtered input ``(nu,)`` (a new array) and the :class:`FilterResult`.

        Raises:
            ValueError: ``x`` or ``u_nom`` of the wrong shape or not finite. Solver
                trouble never raises (see ``FilterResult.status``).
        """
        start = time.perf_counter()
        x = self._check_state(x)
        u_nom = _as_vector("u_nom", u_nom, self.nu)
        assert self._conditions is not None
        h, a, b = self._conditions(x, u_nom)
        us, statuses, infeasibles, fallbacks = self.solve_batch(h[None], a[None], b[None], u_nom[None])
        if self.uses_backup:
            cond_ = self._conditions
            self.apply_backup(
                x[None],
                us,
                statuses,
                infeasibles,
                fallbacks,
                lambda xs, u_: np.array([bool(cond_.accepts(xs[0], u_[0]))]),  # type: ignore[attr-defined]
                lambda xs: np.asarray(cond_.backup_action(xs[0]), dtype=np.float64)[None],  # type: ignore[attr-defined]
            )
        u, status, infeasible = us[0], str(statuses[0]), bool(infeasibles[0])
        fallback: Fallback = fallbacks[0]
        cond, slack, active = self.summarise(a[None], b[None], u[None], u_nom[None])
        return u, FilterResult(
            nominal=u_nom.copy(),
            filtered=u.copy(),
            active=bool(active[0]),
            infeasible=infeasible,
            slack=float(slack[0]),
            status=status,
            solve_time=time.perf_counter() - start,
            barrier_values=h,
            condition_values=cond[0],
            fallback=fallback,
        )

    def apply_backup(
        self,
        x: np.ndarray,
        u: np.ndarray,
        status: np.ndarray,
        infeasible: np.ndarray,
        fallback: np.ndarray,
        accepts: Callable[[np.ndarray, np.ndarray], np.ndarray],
        backup_action: Callable[[np.ndarray], np.ndarray],
    ) -> None:
        """The backup fallback of ``N`` solved states, in place (the one home of the decision).

        An infeasible state, or (with ``verify``) a QP input whose next state is not certified,
        gets the backup action, clipped to the box: from a certified state the backup keeps the
        state on a safe trajectory (:mod:`wrappers.cbf.backup`). :meth:`filter` calls it with one
        state, :class:`~wrappers.cbf.batch.BatchSafetyFilter` with its batched evaluations.

        Args:
            x: States ``(N, nx)``.
            u: The QP inputs ``(N, nu)``; rows are replaced.
            status: ``(N,)`` str, set to ``"backup"`` (infeasible) or ``"uncertified"`` there.
            infeasible: ``(N,)`` bool, from :meth:`solve_batch`.
            fallback: ``(N,)``, set to ``"backup"`` there.
            accepts: ``(x (K, nx), u (K, nu)) -> (K,)`` bool: the next state is certified.
            backup_action: ``x (K, nx) -> (K, nu)``: the backup controller's inputs.
        """
        backup = infeasible.copy()
        check = np.flatnonzero(~infeasible) if self._verify else np.zeros(0, dtype=int)
        if check.size:
            backup[check] = ~np.asarray(accepts(x[check], u[check]), dtype=bool)
        rows = np.flatnonzero(backup)
        if rows.size:
            u[rows] = np.clip(
                np.asarray(backup_action(x[rows]), np.float64).reshape(rows.size, self.nu), self.u_low, self.u_high
            )
            status[rows] = np.where(infeasible[rows], "backup", "uncertified")
            fallback[rows] = "backup"

    def summarise(
        self, a: np.ndarray, b: np.ndarray, u: np.ndarray, u_nom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the applied inputs do to the conditions of ``N`` states (the report of :meth:`filter`).

        Args:
            a: ``(N, m)``.
            b: ``(N, m, nu)``.
            u: Applied inputs ``(N, nu)``.
            u_nom: Nominal inputs ``(N, nu)``.

        Returns:
            ``a + b u - qp_margin`` ``(N, m)`` (NaN rows where a condition is not finite), the
            largest violation ``(N,)`` (``inf`` there) and whether the input differs from the
            clipped nominal by more than ``active_tol`` ``(N,)``.
        """
        finite = np.isfinite(a).all(1) & np.isfinite(b).all((1, 2))
        if finite.all():
            cond = a + rowsum(b * u[:, None, :]) - self.config.qp_margin
            slack = np.maximum(0.0, -cond.min(1))
        else:
            with np.errstate(all="ignore"):
                cond = np.where(finite[:, None], a + rowsum(b * u[:, None, :]) - self.config.qp_margin, np.nan)
            slack = np.where(finite, np.maximum(0.0, -np.where(finite[:, None], cond, 0.0).min(1)), np.inf)
        clipped = np.minimum(np.maximum(u_nom, self.u_low), self.u_high)
        active = np.abs(u - clipped).max(1) > self.config.active_tol
        return cond, slack, active

    def solve_batch(
        self, h: np.ndarray, a: np.ndarray, b: np.ndarray, u_nom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The QPs of :meth:`filter` at ``N`` states at once, before the backup fallback and its verification.

        :meth:`filter` calls it with ``N = 1`` and :class:`~wrappers.cbf.batch.BatchSafetyFilter` with one
        state per env, so both take the same decisions: a state whose conditions are not finite
        gets the clipped nominal input (``"nonfinite_condition"``, infeasible); ``"joint"`` mode
        solves one QP per state (:meth:`~wrappers.cbf.qp.BoxQP.solve_rows`), ``"sequential"`` one
        per barrier in the order of ``sequential_order``, each output the next one's reference.

        Args:
            h: Barrier values ``(N, m)`` (the sequential order).
            a: ``(N, m)``.
            b: ``(N, m, nu)``.
            u_nom: Finite nominal inputs ``(N, nu)``.

        Returns:
            ``u (N, nu)`` in the box, ``status (N,)`` (object array of :attr:`FilterResult.status`
            strings), ``infeasible (N,)`` bool and ``fallback (N,)`` (object array: ``"none"``,
            ``"least_violation"`` or ``"clipped_nominal"``).
        """
        n = a.shape[0]
        finite = np.isfinite(a).all(1) & np.isfinite(b).all((1, 2))
        slack = not self.uses_backup  # with the backup fallback an infeasible QP gets the backup action
        if finite.all() and self.config.mode == "joint":  # the control loop's case: no gathers, no copies
            u, code, infeasible = self._qp.solve_rows(a, b, u_nom, slack)
            status, clipped = _PATH_NAMES[code], code >= _CLIPPED
        else:
            u = np.minimum(np.maximum(u_nom, self.u_low), self.u_high)
            status = np.full(n, "nonfinite_condition", dtype=object)
            infeasible, clipped = ~finite, ~finite  # clipped: no solver had an answer (the clipped reference)
            idx = np.flatnonzero(finite)
            if idx.size and self.config.mode == "joint":
                u[idx], code, infeasible[idx] = self._qp.solve_rows(a[idx], b[idx], u_nom[idx], slack)
                status[idx], clipped[idx] = _PATH_NAMES[code], code >= _CLIPPED
            elif idx.size:
                seq = self._sequential(h[idx], a[idx], b[idx], u_nom[idx])
                u[idx], status[idx], infeasible[idx], clipped[idx] = seq
        fallback = np.full(n, "none", dtype=object)
        if infeasible.any():
            fallback[infeasible & clipped] = "clipped_nominal"
            fallback[infeasible & ~clipped] = "least_violation"
        return u, status, infeasible, fallback

    def _sequential(
        self, h: np.ndarray, a: np.ndarray, b: np.ndarray, u_nom: np.ndarray
    ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
        """``"sequential"`` mode at ``n`` states: ``u``, the joined statuses, infeasible, clipped (any stage)."""
        n = a.shape[0]
        rows = np.arange(n)
        order = np.argsort(-h if self.config.sequential_order == "nearest_last" else h, axis=1, kind="stable")
        ref, codes = u_nom, []
        infeasible, clipped = np.zeros(n, bool), np.zeros(n, bool)
        for stage in range(self.m):
            i = order[:, stage]
            ref, code, inf = self._qp.solve_rows(a[rows, i][:, None], b[rows, i][:, None], ref, not self.uses_backup)
            codes.append(code)
            infeasible, clipped = infeasible | inf, clipped | (code >= _CLIPPED)
        return ref, ["+".join(PATHS[c] for c in row) for row in zip(*codes, strict=True)], infeasible, clipped
