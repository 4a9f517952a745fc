"""The CBF-QP safety filter (stage 2 of the paper).

For a control-affine system ``x_dot = f(x) + g(x) u``, barriers ``h_i`` with
their relative degrees and an input box, :class:`SafetyFilter` returns::

    u* = argmin_u  (u - u_nom)^T W (u - u_nom)
         s.t.      a_i(x) + b_i(x) . u >= qp_margin  for every barrier i
                   u_low <= u <= u_high

where ``a_i + b_i . u >= 0`` is the higher-order CBF condition of barrier ``i``
(:func:`wrappers.cbf.barrier.affine_condition`; evaluated by the compiled
:class:`wrappers.cbf.conditions.BarrierConditions`). It needs no Gymnasium.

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
   is flagged ``infeasible`` and its violation reported; the output is always finite and
   inside the box.

A state the filter has no answer for (a condition is inf or NaN there, every solver failed, or
the backup action it needs is not finite) never gets the nominal input: the backup action if
there is one and it is finite, else what ``SafetyFilterConfig.nonfinite`` says (raise
:class:`NonFiniteConditionError`, hold the declared ``safe_action``, or the least-violating input
of the finite conditions), with a ``RuntimeWarning`` the first time per episode
(:meth:`SafetyFilter.decide`, :meth:`SafetyFilter.reset_episode`).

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
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from wrappers.cbf import robust
from wrappers.cbf.barrier import Barrier, Dynamics, check_dynamics
from wrappers.cbf.conditions import BarrierConditions
from wrappers.cbf.config import SafetyFilterConfig
from wrappers.cbf.fallback import UNRESOLVED, FallbackDecisions, NonFiniteConditionError
from wrappers.cbf.qp import PATHS, BoxQP, rowsum

__all__ = [
    "UNRESOLVED",
    "ConditionEvaluator",
    "FilterResult",
    "NonFiniteConditionError",
    "SafetyFilter",
    "SafetyFilterConfig",
]

#: What :attr:`FilterResult.fallback` reports: the QP's own input (``"none"``), the penalised-slack
#: input, the backup controller's input, the declared ``SafetyFilterConfig.safe_action``, or the next input of
#: the planner's plan the filter committed to (:meth:`SafetyFilter.filter`'s ``plan``).
Fallback = Literal["none", "least_violation", "backup", "blend", "safe_action", "plan"]
_PATH_NAMES = np.array(PATHS, dtype=object)
#: Path codes from here on mean that no solver had an answer (left to the backup, else unresolved).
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
            ``sequential`` mode: of some stage), or they could not be used (a state
            without an answer, see ``status``); ``filtered`` is then the
            fallback's input.
        slack: The largest violation ``max_i max(0, qp_margin - a_i - b_i u)`` of the
            applied input over all conditions (0 when every condition holds).
        status: ``"inactive"`` (the clipped nominal input is safe),
            ``"closed_form"``, ``"solved"`` (OSQP), ``"slack"`` (infeasible,
            least-violating input of the penalised-slack problem), ``"backup"`` (infeasible, and
            the backup fallback applied the backup action or a blend), ``"uncertified"`` (the QP's
            input failed the backup verification: the backup action or a blend was applied), ``"certified_nominal"``
            (the QP would have changed the nominal input, whose next state is certified: the
            nominal input, unchanged; ``SafetyFilterConfig.certified_nominal``), ``"fallback"``
            (every solver failed), ``"nonfinite_condition"`` (a condition evaluated to inf/NaN at
            this state) or ``"nonfinite_backup"`` (the backup action was needed and is not
            finite); in these three ``fallback`` says what was applied (the backup action, the
            ``safe_action`` or the least-violating input of the finite conditions, as
            ``SafetyFilterConfig.nonfinite`` says), never the nominal input.
            Sequential mode joins the stages' statuses with ``"+"``. With a planner's plan
            (:meth:`SafetyFilter.filter`): ``"plan"`` (the plan was accepted: the nominal input,
            unchanged) or ``"committed_plan"`` (the committed plan's next input).
        fallback: Where the applied input came from when it is not the QP's:
            ``"least_violation"``, ``"backup"``, ``"blend"`` (a blend of the backup action and
            the QP's input, ``SafetyFilterConfig.backup_blend``), ``"safe_action"``, ``"plan"``
            (the committed plan's); ``"none"`` otherwise.
        solve_time: Wall time of the whole call in seconds (conditions and QP).
        barrier_values: ``h_i(x)`` of every barrier ``(m,)``.
        condition_values: ``a_i + b_i u - qp_margin`` at the applied input ``(m,)``.
        backup: The name of the backup whose conditions were imposed (and whose action is the
            fallback) with several backups (:class:`~wrappers.cbf.backup_choice.MultiBackupConditions`);
            ``None`` otherwise.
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
    backup: str | None = None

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


class SafetyFilter(FallbackDecisions):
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
        input_dtype: The dtype the plant receives the input in (a wrapper's action space dtype, e.g.
            ``float32``): every decision is taken on the input rounded to it (:meth:`as_applied`);
            ``None`` (default) or float64: no rounding.

    Attributes:
        disturbance: The :class:`~wrappers.cbf.robust.Disturbance` the conditions are tightened
            against, ``None`` for the nominal filter (or before the state dimension is known).

    Raises:
        ValueError: empty barrier list, a non-``Barrier`` entry, bounds of the
            wrong shape, non-finite or ``u_low > u_high``, weights of the wrong
            length, a ``config.safe_action`` not of length ``nu`` or outside the box, a
            ``disturbance_matrix`` that is not finite ``(nx, nd)``, a robust config
            with conditions that cannot be tightened, ``mode="sequential"`` with backup conditions,
            or (when the barrier conditions are built) a barrier whose declared relative degree
            its conditions contradict (:class:`~wrappers.cbf.conditions.BarrierConditions`).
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
        input_dtype: np.dtype | type | str | None = None,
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
        self.input_dtype = _input_dtype(input_dtype)
        if self.nu == 0:
            raise ValueError("the input must have at least one dimension")
        w = self.config.weights
        if w is not None and len(w) != self.nu:
            raise ValueError(f"config.weights must have {self.nu} entries (one per input), got {len(w)}")
        self._w = np.ones(self.nu) if w is None else np.asarray(w, dtype=np.float64)
        self._safe: np.ndarray | None = None
        if self.config.safe_action is not None:
            safe = np.asarray(self.config.safe_action, dtype=np.float64)
            if safe.shape != (self.nu,):
                raise ValueError(f"config.safe_action must have {self.nu} entries (one per input), got {safe.size}")
            if np.any(safe < self.u_low) or np.any(safe > self.u_high):
                raise ValueError(
                    f"config.safe_action {safe.tolist()} must lie inside the input box "
                    f"[{self.u_low.tolist()}, {self.u_high.tolist()}]"
                )
            self._safe = safe
        #: The episode keys (:meth:`decide`) that have had their non-finite warning.
        self._warned: set[int] = set()
        #: Per episode key (the single filter: 0), the rest of its last accepted plan (inputs as applied,
        #: ``(K, nu)``), then the backup: the committed plan.
        self._committed: dict[int, np.ndarray] = {}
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
        check_dynamics(self.f, self.g, nx, self.nu)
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
    def filter(
        self, x: np.ndarray, u_nom: np.ndarray, plan: np.ndarray | None = None
    ) -> tuple[np.ndarray, FilterResult]:
        """Minimally correct ``u_nom`` at state ``x``.

        **A planner's plan** (gatekeeper, Agrawal and Panagou, IEEE T-RO 2024): with backup
        conditions that can check plans (``plan_steps``; the untightened backup-set CBF), a
        plan ``(H, nu)`` whose first input is ``u_nom`` is rolled out on the model and accepted
        when its predicted states are safe up to one that is certified, ``x_j`` (the largest
        such ``j``): the plan's first ``j`` inputs followed by the backup from ``x_j`` are then a
        safe trajectory, and ``u_nom`` is applied unchanged (status ``"plan"``). The plan's
        inputs up to ``x_j`` are *committed*: at a later state that no backup
        certifies (the plan's own states need not be), without a new accepted plan, the
        committed plan's next input is applied (status ``"committed_plan"``, fallback
        ``"plan"``) if the committed rest, rolled out from that state, is still safe up to a
        certified state (on the model it always is: the state is the one the plan predicted;
        where observation noise or a plant that is not the model moved the state, a rest that
        no longer holds is dropped and the single-step filter decides), so every state stays on
        a safe trajectory that ends certified; at a certified state the single-step filter
        below decides as without a plan.
        :meth:`reset_episode` forgets the committed plan.

        Args:
            x: State ``(nx,)``.
            u_nom: Nominal input ``(nu,)`` (any finite values; the output is in the box).
            plan: The planner's inputs ``(H, nu)``, ``plan[0]`` the nominal one, or ``None``.

        Returns:
            The filtered input ``(nu,)`` (a new array) and the :class:`FilterResult`.

        Raises:
            ValueError: ``x``, ``u_nom`` or ``plan`` of the wrong shape or not finite.
            NonFiniteConditionError: no safe input is known for ``x`` (:meth:`decide`). Other
                solver trouble never raises (see ``FilterResult.status``).
        """
        start = time.perf_counter()
        x = self._check_state(x)
        u_nom = _as_vector("u_nom", u_nom, self.nu)
        assert self._conditions is not None
        h, a, b = self._conditions(x, u_nom)
        cond_ = self._conditions
        planned = self._plan_input(x, u_nom, plan)
        if planned is not None:
            u, status = planned
            infeasible = False
            fallback: Fallback = "none" if status == "plan" else "plan"
        else:
            us, statuses, infeasibles, fallbacks = self.decide(
                x[None],
                h[None],
                a[None],
                b[None],
                u_nom[None],
                lambda xs, u_: np.array([bool(cond_.accepts(xs[0], u_[0]))]),  # type: ignore[attr-defined]
            )
            u, status, infeasible, fallback = us[0], str(statuses[0]), bool(infeasibles[0]), fallbacks[0]
        cond, slack, active = self.summarise(a[None], b[None], u[None], u_nom[None])
        return u.copy(), FilterResult(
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
            backup=self.chosen_backups(np.zeros(1, dtype=int))[0],
        )

    def _plan_input(
        self, x: np.ndarray, u_nom: np.ndarray, plan: np.ndarray | None, key: int = 0
    ) -> tuple[np.ndarray, str] | None:
        """The input and status of the plan path of :meth:`filter` at episode key ``key``, or ``None`` for the
        single-step filter (:class:`~wrappers.cbf.batch.BatchSafetyFilter` calls it per row with a plan or a
        committed plan)."""
        cond = self._conditions
        if not (self.uses_backup and getattr(cond, "checks_plans", False)):
            self._committed.pop(key, None)
            return None
        if plan is not None:
            p = np.asarray(plan, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != self.nu or p.shape[0] < 1 or not np.all(np.isfinite(p)):
                raise ValueError(f"plan must be finite with shape (H, {self.nu}), H >= 1, got shape {p.shape}")
            applied = self.as_applied(np.clip(p, self.u_low, self.u_high))
            first = self.as_applied(np.clip(u_nom, self.u_low, self.u_high)[None])[0]
            steps = cond.plan_steps(x, applied) if np.array_equal(applied[0], first) else 0  # type: ignore[union-attr]
            if steps:
                self._committed[key] = applied[1:steps]  # then the backup, from a certified state
                return first, "plan"
        rest = self._committed.pop(key, None)
        if rest is not None and rest.shape[0] and not bool(cond.certified(x[None])[0]):  # type: ignore[union-attr]
            # The rest is a certificate of the state the plan predicted; checked again from the state observed, it
            # holds unchanged on the model and is dropped where noise or a plant that is not the model moved it.
            steps = cond.plan_steps(x, rest)  # type: ignore[union-attr]
            if steps:
                self._committed[key] = rest[1:steps]
                return rest[0], "committed_plan"
        return None

    def has_committed_plan(self, key: int = 0) -> bool:
        """Whether episode key ``key`` has a committed plan (:meth:`filter`) that a later state may follow."""
        return key in self._committed

    def reset_episode(self, keys: Iterable[int] | None = None) -> None:
        """Start a new episode: the next state without an answer warns again (every key, or those of ``keys``),
        with several backups the backup is chosen afresh, and no plan is committed.

        The non-finite ``RuntimeWarning`` of :meth:`decide` is issued once per episode key (the
        single filter's one state is key 0, a batch's rows their :meth:`decide` ``keys``); the
        wrappers call this at every ``reset`` (the vector wrapper with the envs being reset). A
        filter used without a wrapper warns once until this is called.
        """
        keys = None if keys is None else [int(k) for k in keys]
        if keys is None:
            self._committed.clear()
            self._warned.clear()
        else:
            for k in keys:
                self._committed.pop(k, None)
            self._warned.difference_update(keys)
        reset_choice = getattr(self._conditions, "reset_choice", None)
        if callable(reset_choice):  # several backups: a new episode chooses its backup afresh
            reset_choice(keys)

    def chosen_backups(self, keys: np.ndarray) -> list[str | None]:
        """The backup chosen at each episode key ``keys (N,)``'s last evaluation (several backups), else ``None``s."""
        chosen = getattr(self._conditions, "chosen", None)
        return [chosen(int(k)) if callable(chosen) else None for k in keys]

    def decide(
        self,
        x: np.ndarray,
        h: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        u_nom: np.ndarray,
        accepts: Callable[[np.ndarray, np.ndarray], np.ndarray],
        keys: np.ndarray | Sequence[int] | None = None,
        timings: dict[str, float] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every decision of the filter at ``N`` states: the one path of :meth:`filter` and
        :class:`~wrappers.cbf.batch.BatchSafetyFilter`, so both take the same decisions.

        :meth:`solve_batch` (the QPs), then with the backup fallback :meth:`apply_backup` (the
        backup action where the QP is infeasible or its input uncertified, and at every state
        without an answer, if the action is finite), then every state still without an input as
        ``config.nonfinite`` says (:attr:`~SafetyFilterConfig.nonfinite_policy`): ``"hold"`` the
        ``safe_action``; ``"least_violation"`` the QP of the finite conditions only, least-violating
        if infeasible (where none is finite or it fails: the ``safe_action`` if declared, else
        raise); ``"raise"``. The nominal input is never applied at such a state. The first such
        state of each episode key is a ``RuntimeWarning`` naming the state and the conditions that
        were not finite (:meth:`reset_episode`).

        Args:
            x: States ``(N, nx)``.
            h: Barrier values ``(N, m)``.
            a: ``(N, m)``.
            b: ``(N, m, nu)``.
            u_nom: Finite nominal inputs ``(N, nu)``.
            accepts: ``(x (K, nx), u (K, nu)) -> (K,)`` bool, the backup verification (called only
                with the backup fallback and ``verify``).
            keys: The episode key of each state ``(N,)`` for the once-per-episode warning (the
                vector wrapper: the env indices); default ``0 .. N-1``.
            timings: If given, gets ``"solve"`` (the QPs) and ``"verify"`` (the backup fallback and
                the rest) wall times in seconds.

        Returns:
            ``u (N, nu)`` finite and in the box, ``status (N,)``, ``infeasible (N,)`` bool and
            ``fallback (N,)`` (object arrays of :class:`FilterResult` strings).

        Raises:
            NonFiniteConditionError: a state without an answer and no input to give it (the
                message names the state, the conditions and what to configure).
        """
        start = time.perf_counter()
        u, status, infeasible, fallback = self.solve_batch(h, a, b, u_nom)
        u = self.as_applied(u)  # verify the input the plant will get
        solved = time.perf_counter()
        if self.uses_backup:
            verified = self._certified_nominal(x, u, status, infeasible, fallback, u_nom, accepts)
            self.apply_backup(x, u, status, infeasible, fallback, accepts, self.backup_actions, verified)
        pending = fallback == UNRESOLVED
        no_answer = pending | (status == "nonfinite_condition")  # with the backup applied at some of them
        if no_answer.any():
            if pending.any():
                self._resolve(np.flatnonzero(pending), x, h, a, b, u, status, fallback, u_nom)
            self._warn(np.flatnonzero(no_answer), x, a, b, status, fallback, keys)
            u[:] = self.as_applied(u)
        if timings is not None:
            timings["solve"], timings["verify"] = solved - start, time.perf_counter() - solved
        return u, status, infeasible, fallback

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
            clipped nominal (rounded as the applied input is, :meth:`as_applied`) by more than
            ``active_tol`` ``(N,)``.
        """
        finite = np.isfinite(a).all(1) & np.isfinite(b).all((1, 2))
        if finite.all():
            cond = a + rowsum(b * u[:, None, :]) - self.config.qp_margin
            slack = np.maximum(0.0, -cond.min(1))
        else:
            with np.errstate(all="ignore"):
                cond = np.where(finite[:, None], a + rowsum(b * u[:, None, :]) - self.config.qp_margin, np.nan)
            slack = np.where(finite, np.maximum(0.0, -np.where(finite[:, None], cond, 0.0).min(1)), np.inf)
        # The clipped nominal input as the plant would receive it: rounding alone is not an intervention.
        clipped = self.as_applied(np.minimum(np.maximum(u_nom, self.u_low), self.u_high))
        active = np.abs(u - clipped).max(1) > self.config.active_tol
        return cond, slack, active

    def solve_batch(
        self, h: np.ndarray, a: np.ndarray, b: np.ndarray, u_nom: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The QPs of :meth:`filter` at ``N`` states at once, before the backup fallback and the non-finite policy.

        :meth:`decide` calls it for :meth:`filter` (``N = 1``) and
        :class:`~wrappers.cbf.batch.BatchSafetyFilter` (one state per env), so both take the same
        decisions: ``"joint"`` mode solves one QP per state (:meth:`~wrappers.cbf.qp.BoxQP.solve_rows`),
        ``"sequential"`` one per barrier in the order of ``sequential_order``, each output the next
        one's reference. A state it has no answer for (a condition not finite:
        ``"nonfinite_condition"``; every solver failed: ``"fallback"``; with the backup fallback
        an infeasible QP, left to the backup) is infeasible with a NaN input and fallback
        :data:`UNRESOLVED`, for :meth:`decide`.

        Args:
            h: Barrier values ``(N, m)`` (the sequential order).
            a: ``(N, m)``.
            b: ``(N, m, nu)``.
            u_nom: Finite nominal inputs ``(N, nu)``.

        Returns:
            ``u (N, nu)`` in the box (NaN rows where unresolved), ``status (N,)`` (object array of
            :attr:`FilterResult.status` strings), ``infeasible (N,)`` bool and ``fallback (N,)``
            (object array: ``"none"``, ``"least_violation"`` or :data:`UNRESOLVED`).
        """
        return self._solve(h, a, b, u_nom, not self.uses_backup)  # with the backup an infeasible QP gets it

    def _solve(
        self, h: np.ndarray, a: np.ndarray, b: np.ndarray, u_nom: np.ndarray, slack: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`solve_batch` with the least-violation problem solved for an infeasible QP or not (``slack``)."""
        n = a.shape[0]
        finite = np.isfinite(a).all(1) & np.isfinite(b).all((1, 2))
        if finite.all() and self.config.mode == "joint":  # the control loop's case: no gathers, no copies
            u, code, infeasible = self._qp.solve_rows(a, b, u_nom, slack)
            status, clipped = _PATH_NAMES[code], code >= _CLIPPED
        else:
            u = np.minimum(np.maximum(u_nom, self.u_low), self.u_high)
            status = np.full(n, "nonfinite_condition", dtype=object)
            infeasible, clipped = ~finite, ~finite  # clipped: no solver had an answer
            idx = np.flatnonzero(finite)
            if idx.size and self.config.mode == "joint":
                u[idx], code, infeasible[idx] = self._qp.solve_rows(a[idx], b[idx], u_nom[idx], slack)
                status[idx], clipped[idx] = _PATH_NAMES[code], code >= _CLIPPED
            elif idx.size:
                seq = self._sequential(h[idx], a[idx], b[idx], u_nom[idx], slack)
                u[idx], status[idx], infeasible[idx], clipped[idx] = seq
        fallback = np.full(n, "none", dtype=object)
        if infeasible.any():
            unresolved = infeasible & clipped
            fallback[unresolved] = UNRESOLVED
            fallback[infeasible & ~clipped] = "least_violation"
            u[unresolved] = np.nan
        return u, status, infeasible, fallback

    def _sequential(
        self, h: np.ndarray, a: np.ndarray, b: np.ndarray, u_nom: np.ndarray, slack: bool
    ) -> tuple[np.ndarray, list[str], np.ndarray, np.ndarray]:
        """``"sequential"`` mode at ``n`` states: ``u``, the joined statuses, infeasible, clipped (any stage)."""
        n = a.shape[0]
        rows = np.arange(n)
        order = np.argsort(-h if self.config.sequential_order == "nearest_last" else h, axis=1, kind="stable")
        ref, codes = u_nom, []
        infeasible, clipped = np.zeros(n, bool), np.zeros(n, bool)
        for stage in range(self.m):
            i = order[:, stage]
            ref, code, inf = self._qp.solve_rows(a[rows, i][:, None], b[rows, i][:, None], ref, slack)
            codes.append(code)
            infeasible, clipped = infeasible | inf, clipped | (code >= _CLIPPED)
        return ref, ["+".join(PATHS[c] for c in row) for row in zip(*codes, strict=True)], infeasible, clipped


def _input_dtype(value: object) -> np.dtype | None:
    """The applied input's dtype: ``None`` (or float64: no rounding) or a floating dtype of lower precision.

    Raises:
        ValueError: not a floating dtype.
    """
    if value is None:
        return None
    try:
        dtype = np.dtype(value)  # type: ignore[call-overload]
    except TypeError as exc:
        raise ValueError(f"input_dtype must be a numpy floating dtype, got {value!r}") from exc
    if dtype.kind != "f":
        raise ValueError(f"input_dtype must be a numpy floating dtype, got {dtype}")
    return None if dtype == np.float64 else dtype
