"""What the safety filter applies where the QP's input will not do: the one home of the fallback decision.

:class:`FallbackDecisions` is the part of :class:`~wrappers.cbf.filter.SafetyFilter` that runs after
the QPs (:meth:`~wrappers.cbf.filter.SafetyFilter.decide` calls it, for one state and for a batch):

1. the input as the plant receives it (:meth:`FallbackDecisions.as_applied`);
2. the certified nominal (``config.certified_nominal``: the nominal input unchanged where its next
   state is certified);
3. the backup fallback (:meth:`FallbackDecisions.apply_backup`): the backup action where the QP is
   infeasible or its input uncertified, or first the certified blends of it and the QP's input
   (``config.backup_blend``);
4. the states still without an answer (:data:`UNRESOLVED`): ``config.nonfinite`` (hold the
   ``safe_action``, the least-violating input of the finite conditions, or
   :class:`NonFiniteConditionError`), and the once-per-episode ``RuntimeWarning``.

The mixin reads the filter's settings and calls its QP (``_solve``); it holds no state of its own
but the warned episode keys (``_warned``, reset by ``SafetyFilter.reset_episode``).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from wrappers.cbf.config import SafetyFilterConfig

__all__ = ["UNRESOLVED", "FallbackDecisions", "NonFiniteConditionError"]

#: The ``fallback`` of a row :meth:`SafetyFilter.solve_batch` / :meth:`FallbackDecisions.apply_backup` have
#: no input for (NaN there); :meth:`SafetyFilter.decide` never returns it.
UNRESOLVED = "unresolved"


class NonFiniteConditionError(RuntimeError):
    """The filter has no safe input for a state: its conditions are not finite (or no solver answered, or the
    backup action is not finite), there is no finite backup action and ``SafetyFilterConfig.nonfinite`` is
    ``"raise"`` (the default without a ``safe_action``), or ``"least_violation"`` found no finite condition.

    Attributes:
        state: The state ``(nx,)``.
        conditions: The names of the conditions that were not finite there (empty if all were finite).
    """

    def __init__(self, message: str, state: np.ndarray, conditions: tuple[str, ...]) -> None:
        super().__init__(message)
        self.state = state
        self.conditions = conditions


class FallbackDecisions:
    """The fallback decision of :class:`~wrappers.cbf.filter.SafetyFilter` (a mixin: see the module docstring).

    It uses the filter's ``config``, input box ``u_low`` / ``u_high`` ``(nu,)``, ``input_dtype``,
    conditions, backup verification flag and declared ``safe_action``, and its QP ``_solve``.
    """

    config: SafetyFilterConfig
    u_low: np.ndarray
    u_high: np.ndarray
    nu: int
    m: int
    barriers: tuple[Any, ...]
    input_dtype: np.dtype | None
    _conditions: Any
    _verify: bool
    _safe: np.ndarray | None
    _warned: set[int]

    def _solve(
        self, h: np.ndarray, a: np.ndarray, b: np.ndarray, u_nom: np.ndarray, slack: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError  # the filter's QP (SafetyFilter._solve)

    def as_applied(self, u: np.ndarray) -> np.ndarray:
        """``u (N, nu)`` as the plant receives it: rounded to :attr:`input_dtype` (kept in the box), float64.

        Without an ``input_dtype`` (the gym-free filter, or a float64 action space) ``u`` itself. The
        wrappers set it to their action space's dtype, so that the verification checks the input the
        env is given, not the float64 one the QP found (a float32 action moves the next state by ~1e-8,
        which an unstable backup trajectory can amplify past a small margin).
        """
        dtype = self.input_dtype
        if dtype is None:
            return u
        r = u.astype(dtype).astype(np.float64)
        above, below = r > self.u_high, r < self.u_low
        if above.any() or below.any():  # the dtype's nearest value lies just outside the box: step it back in
            inner_high = np.nextafter(self.u_high.astype(dtype), np.asarray(-np.inf, dtype)).astype(np.float64)
            inner_low = np.nextafter(self.u_low.astype(dtype), np.asarray(np.inf, dtype)).astype(np.float64)
            r = np.where(above, inner_high, np.where(below, inner_low, r))
        return r

    def backup_actions(self, x: np.ndarray) -> np.ndarray:
        """The backup controller's inputs ``(K, nu)`` at ``x (K, nx)``, NaN rows where they are not finite.

        Unlike :meth:`~wrappers.cbf.backup.BackupConditions.backup_action` (which makes a
        non-finite entry 0 so that it can always be applied), a non-finite action stays visible
        here, so that :meth:`decide` does not apply it.

        Raises:
            ValueError: the conditions have no ``backup_action``.
        """
        cond = self._conditions
        raw = getattr(cond, "raw_backup_action", None)
        batch = getattr(cond, "batch_backup_action", None)
        if callable(raw):
            out = np.asarray(raw(x), dtype=np.float64)
        elif callable(batch):
            out = np.asarray(batch(x), dtype=np.float64)
        elif callable(getattr(cond, "backup_action", None)):
            out = np.stack([np.asarray(cond.backup_action(xi), np.float64).reshape(self.nu) for xi in x])  # type: ignore[union-attr]
        else:
            raise ValueError("these conditions have no backup_action(x)")
        out = out.reshape(x.shape[0], self.nu)
        return np.where(np.isfinite(out).all(1, keepdims=True), out, np.nan)

    def _certified_nominal(
        self,
        x: np.ndarray,
        u: np.ndarray,
        status: np.ndarray,
        infeasible: np.ndarray,
        fallback: np.ndarray,
        u_nom: np.ndarray,
        accepts: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> np.ndarray:
        """``config.certified_nominal`` at ``N`` solved states, in place: the rows it applied the nominal at.

        Where the QP changed the box-clipped nominal input (or had no input) and the conditions are
        finite, the nominal input is applied unchanged, status ``"certified_nominal"``, if its next
        state is certified (``accepts``); the returned mask ``(N,)`` marks those rows as verified.
        """
        verified = np.zeros(len(u), dtype=bool)
        if not (self._verify and self.config.certified_nominal):
            return verified
        nominal = self.as_applied(np.clip(u_nom, self.u_low, self.u_high))
        rows = np.flatnonzero((status != "nonfinite_condition") & ~np.all(u == nominal, axis=1))
        if rows.size:
            rows = rows[np.asarray(accepts(x[rows], nominal[rows]), dtype=bool)]
            u[rows], status[rows], infeasible[rows], fallback[rows] = nominal[rows], "certified_nominal", False, "none"
            verified[rows] = True
        return verified

    def apply_backup(
        self,
        x: np.ndarray,
        u: np.ndarray,
        status: np.ndarray,
        infeasible: np.ndarray,
        fallback: np.ndarray,
        accepts: Callable[[np.ndarray, np.ndarray], np.ndarray],
        backup_action: Callable[[np.ndarray], np.ndarray],
        verified: np.ndarray | None = None,
    ) -> None:
        """The backup fallback of ``N`` solved states, in place (the one home of the decision).

        An infeasible state (among them every state :meth:`solve_batch` had no answer for), or
        (with ``verify``) a QP input whose next state is not certified, gets the backup action,
        clipped to the box: from a certified state the backup keeps the state on a safe trajectory
        (:mod:`wrappers.cbf.backup`); with ``verify`` and ``config.backup_blend``, rather the first
        certified blend of it and the finite QP input (:meth:`_blend`). A backup action that is not
        finite is not applied: that row is left :data:`UNRESOLVED` (NaN input, status
        ``"nonfinite_backup"`` unless its conditions were not finite) for :meth:`decide`.
        :meth:`decide` calls it for :meth:`filter` and :class:`~wrappers.cbf.batch.BatchSafetyFilter`.

        Args:
            x: States ``(N, nx)``.
            u: The QP inputs ``(N, nu)``; rows are replaced.
            status: ``(N,)`` str, set to ``"backup"`` (infeasible) or ``"uncertified"`` there
                (``"nonfinite_condition"`` stays).
            infeasible: ``(N,)`` bool, from :meth:`solve_batch`.
            fallback: ``(N,)``, set to ``"backup"`` or ``"blend"`` there (:data:`UNRESOLVED` where the action
                is not finite).
            accepts: ``(x (K, nx), u (K, nu)) -> (K,)`` bool: the next state is certified.
            backup_action: ``x (K, nx) -> (K, nu)``: the backup controller's inputs (a row with a
                non-finite entry is not applied).
            verified: ``(N,)`` bool, rows whose input ``accepts`` already certified (not checked
                again); default none.
        """
        backup = infeasible.copy()
        unchecked = ~infeasible if verified is None else ~infeasible & ~verified
        check = np.flatnonzero(unchecked) if self._verify else np.zeros(0, dtype=int)
        if check.size:
            backup[check] = ~np.asarray(accepts(x[check], u[check]), dtype=bool)
        rows = np.flatnonzero(backup)
        if not rows.size:
            return
        act = np.asarray(backup_action(x[rows]), np.float64).reshape(rows.size, self.nu)
        ok = np.isfinite(act).all(1)
        nonfinite = status[rows] == "nonfinite_condition"
        good, bad = rows[ok], rows[~ok]
        blend = self._verify and bool(self.config.backup_blend)
        wanted = u[good].copy() if blend else u[:0]
        u[good] = self.as_applied(np.clip(act[ok], self.u_low, self.u_high))
        fallback[good] = "backup"
        if blend:
            keep = ~nonfinite[ok] & np.isfinite(wanted).all(1)  # a finite QP input at finite conditions
            self._blend(x, u, fallback, good[keep], wanted[keep], accepts)
        status[rows] = np.where(nonfinite, "nonfinite_condition", np.where(infeasible[rows], "backup", "uncertified"))
        if bad.size:
            u[bad] = np.nan
            fallback[bad] = UNRESOLVED
            status[bad] = np.where(nonfinite[~ok], "nonfinite_condition", "nonfinite_backup")

    def _blend(
        self,
        x: np.ndarray,
        u: np.ndarray,
        fallback: np.ndarray,
        rows: np.ndarray,
        u_qp: np.ndarray,
        accepts: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> None:
        """``config.backup_blend`` at ``rows``, whose backup action ``u[rows]`` replaced the finite QP input ``u_qp``.

        In place. Per ``t``, largest first, the blend ``u_b + t (u_qp - u_b)`` (box-clipped and
        rounded as applied) of every row still left is verified in one ``accepts`` call; a row
        takes its first certified blend, ``fallback="blend"``; the others keep the backup action.

        Args:
            x: States ``(N, nx)``.
            u: Inputs ``(N, nu)``, the backup action at ``rows``.
            fallback: ``(N,)``.
            rows: ``(K,)`` indices into ``x``.
            u_qp: ``(K, nu)`` the QP inputs the backup action replaced there.
            accepts: As :meth:`apply_backup`'s.
        """
        left, u_b = rows, u[rows].copy()
        for t in self.config.backup_blend:
            if not left.size:
                return
            candidate = self.as_applied(np.clip(u_b + t * (u_qp - u_b), self.u_low, self.u_high))
            fine = np.asarray(accepts(x[left], candidate), dtype=bool)
            taken = left[fine]
            u[taken], fallback[taken] = candidate[fine], "blend"
            left, u_b, u_qp = left[~fine], u_b[~fine], u_qp[~fine]

    def _resolve(
        self,
        rows: np.ndarray,
        x: np.ndarray,
        h: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        u: np.ndarray,
        status: np.ndarray,
        fallback: np.ndarray,
        u_nom: np.ndarray,
    ) -> None:
        """The states ``rows`` that have no input yet get one as ``config.nonfinite`` says, in place (or it raises)."""
        policy = self.config.nonfinite_policy
        left = rows
        if policy == "least_violation":
            fin = np.isfinite(a[rows]) & np.isfinite(b[rows]).all(-1)  # (R, m): the conditions that can be used
            some = rows[fin.any(1)]
            if some.size:
                use = fin[fin.any(1)]
                # A condition that is not finite becomes the vacuous 0 u >= 0 (and is solved first in sequential mode).
                a2 = np.where(use, a[some], self.config.qp_margin)
                b2 = np.where(use[..., None], b[some], 0.0)
                h2 = np.where(use, h[some], np.inf)
                got, _, _, fb = self._solve(h2, a2, b2, u_nom[some], slack=True)
                done = fb != UNRESOLVED
                u[some[done]] = got[done]
                fallback[some[done]] = "least_violation"
            left = rows[fallback[rows] == UNRESOLVED]
            policy = "hold" if self._safe is not None else "raise"
        if not left.size:
            return
        if policy == "hold":
            assert self._safe is not None  # the config refuses "hold" without a safe_action
            u[left] = self._safe
            fallback[left] = "safe_action"
            return
        i = int(left[0])
        names = self._nonfinite_names(a[i], b[i])
        what = {
            "nonfinite_condition": f"conditions {_listing(names)} are not finite",
            "nonfinite_backup": "the backup action is needed and not finite",
        }.get(str(status[i]), "every solver failed")
        more = f" (and {left.size - 1} more states)" if left.size > 1 else ""
        tried = "the finite conditions give no input, " if self.config.nonfinite == "least_violation" else ""
        raise NonFiniteConditionError(
            f"SafetyFilter: at state x = {x[i].tolist()}{more} {what} (status {status[i]!r}), {tried}there is no "
            "finite backup action and no safe input is declared; the filter will not apply the nominal input. "
            "Declare one (SafetyFilterConfig(safe_action=...), applied by nonfinite='hold'/'auto'), or set "
            "nonfinite='least_violation' to use the finite conditions, or keep f, g and the barriers finite here",
            x[i].copy(),
            names,
        )

    def _warn(
        self,
        rows: np.ndarray,
        x: np.ndarray,
        a: np.ndarray,
        b: np.ndarray,
        status: np.ndarray,
        fallback: np.ndarray,
        keys: np.ndarray | Sequence[int] | None,
    ) -> None:
        """The ``RuntimeWarning`` of the states ``rows`` without an answer, once per episode key."""
        key_of = rows if keys is None else np.asarray(keys, dtype=np.int64)[rows]
        new = [(int(r), int(k)) for r, k in zip(rows, key_of, strict=True) if int(k) not in self._warned]
        if not new:
            return
        self._warned.update(k for _, k in new)
        parts = []
        for r, k in new[:3]:
            names = self._nonfinite_names(a[r], b[r])
            cause = f"conditions {_listing(names)} not finite" if names else f"status {status[r]!r}"
            parts.append(f"state x = {x[r].tolist()} (episode key {k}): {cause}, applied {fallback[r]!r}")
        more = f"; and {len(new) - 3} more" if len(new) > 3 else ""
        warnings.warn(
            "SafetyFilter had no answer at " + "; ".join(parts) + more + " (cbf_fallback says what was applied, "
            "never the nominal input; warned once per episode)",
            RuntimeWarning,
            stacklevel=4,
        )

    def condition_names(self) -> tuple[str, ...]:
        """One label per condition: the barriers' names, the conditions' ``names`` if they have them, else ``"#i"``."""
        if self.barriers:
            return tuple(bar.name for bar in self.barriers)
        names = getattr(self._conditions, "names", None)
        if isinstance(names, tuple | list) and len(names) == self.m:
            return tuple(str(v) for v in names)
        return tuple(f"#{i}" for i in range(self.m))

    def _nonfinite_names(self, a: np.ndarray, b: np.ndarray) -> tuple[str, ...]:
        """The names of one state's conditions that are not finite (``a (m,)``, ``b (m, nu)``)."""
        bad = ~(np.isfinite(a) & np.isfinite(b).all(-1))
        names = self.condition_names()
        return tuple(names[i] for i in np.flatnonzero(bad))


def _listing(names: tuple[str, ...], limit: int = 6) -> str:
    """``names`` for a message: all of them, or the first ``limit`` and how many more."""
    if len(names) <= limit:
        return "[" + ", ".join(names) + "]"
    return "[" + ", ".join(names[:limit]) + f", ... ({len(names)} in all)]"
