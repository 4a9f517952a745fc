"""The settings of the CBF-QP safety filter: :class:`SafetyFilterConfig` (used by :mod:`wrappers.cbf.filter`)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from wrappers.cbf.conditions import Backend

__all__ = ["InfeasibleFallback", "Mode", "NonFinitePolicy", "SafetyFilterConfig", "SequentialOrder"]

Mode = Literal["joint", "sequential"]
SequentialOrder = Literal["nearest_last", "nearest_first"]
InfeasibleFallback = Literal["auto", "least_violation", "backup"]
#: What a state gets whose conditions no solver can use (``SafetyFilterConfig.nonfinite``).
NonFinitePolicy = Literal["auto", "raise", "hold", "least_violation"]


@dataclass(frozen=True)
class SafetyFilterConfig:
    """Settings of one :class:`SafetyFilter`.

    Attributes:
        mode: ``"joint"``: one QP with every barrier condition. ``"sequential"``:
            the paper's prioritised QPs, one per barrier, each output the next
            one's reference (see the module docstring).
        sequential_order: Order of the sequential QPs by proximity ``h(x)``:
            ``"nearest_last"`` (default; the nearest barrier's condition is the
            one guaranteed for the applied input) or ``"nearest_first"``.
        weights: Diagonal ``W`` of the weighted norm ``(u - u_nom)^T W (u - u_nom)``,
            one positive entry per input; ``None`` is the identity (the paper's
            ``||u - u_nom||^2``). Use it to make inputs of different units
            (thrust in N, torque in N m) comparably expensive to change.
        qp_margin: Tightening ``a + b u >= qp_margin`` of every condition (units
            of the condition; not ``l(x)``'s ``safety_margin`` nor the planners'
            ``penalty_margin``). ``0`` is the paper's condition; a small positive
            value absorbs the Euler discretisation of a discrete-time plant.
        slack_penalty: Weight ``rho`` of ``rho ||s||^2`` in the slack problem that
            is solved only when the hard QP is infeasible; ``s_i`` is the violation
            of condition ``i`` in its own units (rows are not normalised, so a
            condition the input can hardly move does not dominate). Larger values
            approach the pure least-violating input. Default ``1e3``; the
            quadrotor's safety rates did not depend on it
            (DECISIONS.md#filter-slack-penalty).
        closed_form: Use the exact closed-form solutions where they apply (one
            condition with a scalar input, or a halfspace projection that stays in
            the box). ``False`` sends every active case to OSQP (for testing).
        eps_abs: OSQP absolute tolerance.
        eps_rel: OSQP relative tolerance.
        max_iter: OSQP iteration limit per solve.
        polish: OSQP solution polishing (an exact active-set refinement; cheap at
            this size, it makes the QP match the closed forms to ~1e-10 although
            ADMM itself stops at ``eps_abs``/``eps_rel``).
        active_tol: The filter reports an intervention when the output differs
            from the box-clipped nominal input by more than this (inf-norm).
        infeasible_tol: A condition counts as violated when ``a + b u - qp_margin``
            is below ``-infeasible_tol * (1 + |a|)``.
        backend: How the barrier conditions are evaluated: ``"auto"`` /
            ``"compiled"`` (generated straight-line code, falls back to torch if it
            cannot be built) or ``"torch"`` (eager autograd every call, slow).
            The compiled code captures every number the barriers and dynamics
            read besides the state, such as an obstacle centre or a mass, by
            value when the filter is built: after changing such a parameter,
            build a new filter (or use ``"torch"``). Values taken out of torch
            inside ``h``, ``f`` or ``g`` (``.item()`` on data, ``.numpy()``) are
            frozen too; the probe-state check against autograd catches most
            such cases, not all.
        infeasible_fallback: What an infeasible state gets: ``"least_violation"`` (the
            penalised-slack input), ``"backup"``: the conditions object's ``backup_action(x)``
            (e.g. :class:`~wrappers.cbf.backup.BackupConditions`), reported as status
            ``"backup"``; needs conditions with a ``backup_action`` method; or ``"auto"``
            (default): ``"backup"`` when the conditions have a ``backup_action``, else
            ``"least_violation"``.
        verify: With the backup fallback and conditions that can check an input
            (``accepts(x, u)``, as :class:`~wrappers.cbf.backup.BackupConditions`): apply the QP's
            input only if it leads to a state whose backup trajectory is safe, else the backup
            action (status ``"uncertified"``). This is what makes the backup-set filter safe
            in discrete time (the module docstring of :mod:`wrappers.cbf.backup`).
        disturbance_bound: ``d_max >= 0``, the bound ``||d||_2 <= d_max`` of an additive disturbance
            ``x_dot = f + g u + D d`` (``D``: the filter's ``disturbance_matrix``; units of ``d``,
            e.g. m/s for the unicycle's position rates, m/s^2 for the quadrotor's accelerations).
            ``0`` (default) is the nominal filter, bitwise unchanged. ``> 0`` tightens every
            condition by ``d_max ||grad psi^T D||`` (Jankovic 2018; :mod:`wrappers.cbf.robust` says
            when that is sound), and the backup-set CBF also by the drift of its disturbed backup
            trajectory, in its conditions and its verification (:mod:`wrappers.cbf.backup`). The
            QP may then be infeasible where the nominal one is not: the fallback stays the backup
            action (or the least-violating input), flagged, never NaN. DECISIONS.md#robust-filter.
        parameter_box: Relative ranges ``((name, low, high), ...)`` of a task model's parameters that the
            backup-set filter certifies for, every parameter of the box at once (a factor on the
            model's value: ``(("mass", 0.8, 1.2),)`` is +-20 %); a mapping ``name -> (low, high)`` is
            accepted and stored sorted. ``None`` (default): the model's parameters as they are. Read
            by the wrappers, which ask the task model for ``backup_spec(parameter_box=...)``; an
            explicit :class:`~wrappers.cbf.backup_spec.BackupSpec` carries its own box instead.
        iss_epsilon: ``epsilon > 0`` of the input-to-state-safe tightening ``||grad psi^T D||^2 /
            epsilon`` (Kolathaya & Ames 2019: safety of a set inflated by ``epsilon ||d||^2 / 4``
            through ``alpha^{-1}``, for any bounded ``d``); ``None`` (default) for none. Smaller is
            more conservative. Combines with ``disturbance_bound``.
        nonfinite: What a state gets when the filter has no answer for it: a condition ``(a, b)``
            is inf or NaN there (``f``, ``g`` or a barrier outside its valid range; status
            ``"nonfinite_condition"``), every solver failed (``"fallback"``), or the backup action
            is needed and not finite (``"nonfinite_backup"``). The clipped nominal input is never
            applied then: it is whatever the agent asks (the nominal action), which is how a model
            outside its range pushed a double integrator through its wall. With a backup (the
            conditions have a ``backup_action(x)``, as :class:`~wrappers.cbf.backup.BackupConditions`)
            the backup action comes first, if it is finite; what is left is decided here:
            ``"raise"`` (:class:`~wrappers.cbf.filter.NonFiniteConditionError`, naming the state
            and the conditions), ``"hold"`` (apply ``safe_action``, ``cbf_fallback="safe_action"``),
            ``"least_violation"`` (the filter's QP on the finite conditions only, least-violating
            if infeasible, ``cbf_fallback="least_violation"``: a best effort, the dropped
            conditions are not enforced; where no condition is finite or the solver fails, the
            ``safe_action`` if declared, else raise) or ``"auto"`` (default): ``"hold"`` if a
            ``safe_action`` is declared, else ``"raise"``. The default is the policy that cannot
            silently break safety: without a declared safe input the filter knows no input that is
            safe at such a state, so it stops the caller rather than guess (the least-violating
            input on the finite rows ignores exactly the conditions that could not be evaluated).
            Every such state is flagged infeasible, and the first one per episode is a
            ``RuntimeWarning`` (:meth:`~wrappers.cbf.filter.SafetyFilter.reset_episode`).
        safe_action: A declared safe input ``(nu,)`` inside the input box (checked when the filter is
            built), e.g. full braking: what ``"hold"`` applies and ``"least_violation"`` falls back
            to; ``None`` (default) declares none. Only the user knows one; the filter does not check
            that it is safe.
        backup_hysteresis: With several backups (:class:`~wrappers.cbf.backup_choice.MultiBackupConditions`):
            how much larger, in the certificate's units (m for a distance), another backup's
            certificate must be before the filter leaves the chosen one, ``>= 0``; ``None``
            (default): the task model's ``BACKUP_HYSTERESIS``, else
            :data:`~wrappers.cbf.backup_choice.DEFAULT_HYSTERESIS`. Ignored with one backup.
        certified_nominal: With the backup fallback and ``verify``: where the QP would change the
            (box-clipped) nominal input but the nominal input's next state is certified (by any
            backup), apply the nominal input unchanged (status ``"certified_nominal"``): the
            one-step gatekeeper, the nominal for one step and then the backup. The guarantee is
            the verification's, as for the QP's input; the QP's conditions only steer. Never at a
            state whose conditions are not finite. ``False``: the QP's input wherever its
            conditions bind (DECISIONS.md#certified-nominal).
        backup_blend: With the backup fallback and ``verify``: where the backup action ``u_b`` is
            about to replace a finite QP input ``u_qp`` (infeasible, or uncertified), the blends
            ``u_b + t (u_qp - u_b)`` for each ``t`` of this tuple, in its order, and the first
            whose next state is certified is applied instead (``cbf_fallback="blend"``): the
            backup's correction, only as large as the certificate needs. Every blend applied is
            verified as the QP's input is, so the guarantee is unchanged; each ``t`` tried costs
            one more verification of the rows still left. Strictly decreasing, each in ``(0, 1)``;
            ``()`` applies the backup action itself (the filter before,
            DECISIONS.md#backup-blend).
    """

    mode: Mode = "joint"
    sequential_order: SequentialOrder = "nearest_last"
    weights: tuple[float, ...] | None = None
    qp_margin: float = 0.0
    slack_penalty: float = 1e3
    closed_form: bool = True
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    max_iter: int = 4000
    polish: bool = True
    active_tol: float = 1e-7
    infeasible_tol: float = 1e-6
    backend: Backend = "auto"
    infeasible_fallback: InfeasibleFallback = "auto"
    verify: bool = True
    disturbance_bound: float = 0.0
    iss_epsilon: float | None = None
    parameter_box: tuple[tuple[str, float, float], ...] | None = None
    nonfinite: NonFinitePolicy = "auto"
    safe_action: tuple[float, ...] | None = None
    backup_hysteresis: float | None = None
    certified_nominal: bool = True
    backup_blend: tuple[float, ...] = (0.5, 0.25)
    backup_alpha: float | None = None
    backup_tightening: float | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("joint", "sequential"):
            raise ValueError(f"mode must be 'joint' or 'sequential', got {self.mode!r}")
        if self.sequential_order not in ("nearest_last", "nearest_first"):
            raise ValueError(
                f"sequential_order must be 'nearest_last' or 'nearest_first', got {self.sequential_order!r}"
            )
        if self.weights is not None:
            w = tuple(float(v) for v in self.weights)
            if not w or not all(math.isfinite(v) and v > 0 for v in w):
                raise ValueError(f"weights must be finite and > 0, got {self.weights!r}")
            object.__setattr__(self, "weights", w)
        for name in ("slack_penalty", "eps_abs", "eps_rel", "infeasible_tol"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.qp_margin) and self.qp_margin >= 0):
            raise ValueError(f"qp_margin must be finite and >= 0, got {self.qp_margin!r}")
        if not (math.isfinite(self.active_tol) and self.active_tol >= 0):
            raise ValueError(f"active_tol must be finite and >= 0, got {self.active_tol!r}")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ValueError(f"max_iter must be an int >= 1, got {self.max_iter!r}")
        if self.backend not in ("auto", "compiled", "torch"):
            raise ValueError(f"backend must be 'auto', 'compiled' or 'torch', got {self.backend!r}")
        if self.infeasible_fallback not in ("auto", "least_violation", "backup"):
            raise ValueError(
                f"infeasible_fallback must be 'auto', 'least_violation' or 'backup', got {self.infeasible_fallback!r}"
            )
        if not isinstance(self.verify, bool):
            raise ValueError(f"verify must be a bool, got {self.verify!r}")
        if not isinstance(self.certified_nominal, bool):
            raise ValueError(f"certified_nominal must be a bool, got {self.certified_nominal!r}")
        object.__setattr__(self, "backup_blend", _backup_blend(self.backup_blend))
        d = self.disturbance_bound
        if isinstance(d, bool) or not isinstance(d, int | float) or not (math.isfinite(d) and d >= 0):
            raise ValueError(f"disturbance_bound must be a finite number >= 0, got {d!r}")
        object.__setattr__(self, "parameter_box", _parameter_box(self.parameter_box))
        e = self.iss_epsilon
        if e is not None and (
            isinstance(e, bool) or not isinstance(e, int | float) or not (math.isfinite(e) and e > 0)
        ):
            raise ValueError(f"iss_epsilon must be None or a finite number > 0, got {e!r}")
        if self.nonfinite not in ("auto", "raise", "hold", "least_violation"):
            raise ValueError(f"nonfinite must be 'auto', 'raise', 'hold' or 'least_violation', got {self.nonfinite!r}")
        object.__setattr__(self, "safe_action", _safe_action(self.safe_action))
        if self.nonfinite == "hold" and self.safe_action is None:
            raise ValueError("nonfinite='hold' needs a safe_action (the input to hold)")
        if self.nonfinite == "raise" and self.safe_action is not None:
            raise ValueError("safe_action is never applied with nonfinite='raise'; use 'hold' or 'auto'")
        hy = self.backup_hysteresis
        if hy is not None and (
            isinstance(hy, bool) or not isinstance(hy, int | float) or not (math.isfinite(hy) and hy >= 0)
        ):
            raise ValueError(f"backup_hysteresis must be None or a finite number >= 0, got {hy!r}")
        _check_optional("backup_alpha", self.backup_alpha, allow_zero=False)
        _check_optional("backup_tightening", self.backup_tightening, allow_zero=True)

    @property
    def nonfinite_policy(self) -> Literal["raise", "hold", "least_violation"]:
        """``nonfinite`` with ``"auto"`` resolved: ``"hold"`` if a ``safe_action`` is declared, else ``"raise"``."""
        if self.nonfinite == "auto":
            return "hold" if self.safe_action is not None else "raise"
        return self.nonfinite


def _check_optional(name: str, value: object, allow_zero: bool) -> None:
    """``value`` is ``None`` or a finite real number ``> 0`` (``>= 0`` with ``allow_zero``).

    Raises:
        ValueError: naming ``name`` and the value.
    """
    if value is None:
        return
    bound = ">= 0" if allow_zero else "> 0"
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be None or a finite number {bound}, got {value!r}")
    if value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name} must be None or a finite number {bound}, got {value!r}")


def _safe_action(value: object) -> tuple[float, ...] | None:
    """``safe_action`` as a tuple of finite floats (``None`` stays).

    Raises:
        ValueError: not a non-empty sequence of finite numbers.
    """
    if value is None:
        return None
    try:
        out = tuple(float(v) for v in value)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ValueError(f"safe_action must be a sequence of finite numbers (one per input), got {value!r}") from None
    if isinstance(value, str | bytes) or not out or not all(math.isfinite(v) for v in out):
        raise ValueError(f"safe_action must be a sequence of finite numbers (one per input), got {value!r}")
    return out


def _parameter_box(value: object) -> tuple[tuple[str, float, float], ...] | None:
    """``parameter_box`` as sorted ``(name, low, high)`` rows with finite ``0 < low <= high``; ``None`` stays.

    Raises:
        ValueError: not rows of ``(name, low, high)`` (or a mapping ``name -> (low, high)``), an empty
            box, a repeated name, a factor that is not a finite number > 0, or ``low > high``.
    """
    if value is None:
        return None
    if isinstance(value, Mapping):
        rows: list[Any] = [(k, *v) if isinstance(v, tuple | list) else (k, v) for k, v in value.items()]
    elif isinstance(value, tuple | list):
        rows = list(value)
    else:
        raise ValueError(f"parameter_box must be rows (name, low, high) or a mapping name -> (low, high): {value!r}")
    out: dict[str, tuple[float, float]] = {}
    for row in rows:
        if not isinstance(row, tuple | list) or len(row) != 3 or not isinstance(row[0], str):
            raise ValueError(f"parameter_box rows must be (name, low, high), got {row!r}")
        name, lo, hi = row
        for which, v in (("low", lo), ("high", hi)):
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
                raise ValueError(f"parameter_box[{name!r}] {which} must be a finite factor > 0, got {v!r}")
        if lo > hi:
            raise ValueError(f"parameter_box[{name!r}] is inverted: low {lo} > high {hi}")
        if name in out:
            raise ValueError(f"parameter_box names {name!r} twice")
        out[name] = (float(lo), float(hi))
    if not out:
        raise ValueError("parameter_box is empty; use None for no box")
    return tuple((k, *out[k]) for k in sorted(out))


def _backup_blend(blend: object) -> tuple[float, ...]:
    """``backup_blend`` as a tuple of floats, strictly decreasing, each in ``(0, 1)`` (a ValueError naming it)."""
    values = tuple(blend) if isinstance(blend, tuple | list) else None
    if values is None or any(isinstance(t, bool) or not isinstance(t, int | float) for t in values):
        raise ValueError(f"backup_blend must be a tuple of numbers in (0, 1), got {blend!r}")
    out = tuple(float(t) for t in values)
    if not all(0.0 < t < 1.0 for t in out) or any(a <= b for a, b in itertools.pairwise(out)):
        raise ValueError(f"backup_blend must be strictly decreasing numbers in (0, 1), got {blend!r}")
    return out
