"""Several backup controllers: certified by any, steered by the chosen one (:class:`MultiBackupConditions`).

With backups ``pi_1 .. pi_n``, each with its backup set ``S_i`` and its certified set ``C_I(pi_i)``
(:mod:`wrappers.cbf.backup`), the union ``C = C_I(pi_1) u .. u C_I(pi_n)`` is controlled invariant
(design.md 9; Chen, Jankovic, Santillo, Ames, CDC 2021, for one backup): from a state certified by
``pi_i``, applying ``pi_i`` keeps the state on ``pi_i``'s safe trajectory, so certified by ``pi_i``.
The filter therefore

- *chooses* one backup per state (:meth:`MultiBackupConditions.select`): the one with the largest
  certificate (:meth:`~wrappers.cbf.backup.BackupConditions.lowest`), except that the backup chosen
  at the previous step of the same episode is kept while it still certifies the state and no other
  exceeds its certificate by more than ``hysteresis`` (so the choice does not chatter where two
  backups certify about equally, e.g. the unicycle's left and right turns on a head-on approach);
- imposes the chosen backup's conditions in the QP (they only steer);
- *accepts* an input when the next state is certified by **any** backup (the verification, the
  guarantee: :meth:`accepts`), and otherwise applies the chosen backup's action, which certifies the
  state whenever any backup does.

So the induction of :mod:`wrappers.cbf.backup` holds for the union: every state of the closed loop
is certified by some backup, on a plant whose step is the backups' model. Where no backup certifies
a state (a start outside ``C``), the one with the largest certificate is chosen and nothing is
guaranteed, as with one backup.

The choice is remembered per *episode key* (the single filter's one state is key 0, a vector
wrapper's rows their env indices); :meth:`MultiBackupConditions.reset_choice` forgets it (the
filter calls it at every ``reset``). Each member keeps its own compiled kernels and tightening.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from wrappers.cbf.backup import BackupConditions, plan_steps
from wrappers.cbf.backup_spec import BackupSpec
from wrappers.cbf.checks import finite_positive, state_batch
from wrappers.cbf.robust import Disturbance

__all__ = ["DEFAULT_HYSTERESIS", "MultiBackupConditions"]

#: Default ``hysteresis`` in the certificate's units (m for a distance constraint): another backup
#: must certify by this much more than the chosen one before the choice switches
#: (DECISIONS.md#multiple-backups).
DEFAULT_HYSTERESIS = 0.01


class MultiBackupConditions:
    """Several backup-set CBFs as one: the :class:`~wrappers.cbf.backup.BackupConditions` contract, over the union.

    Args:
        members: The backups, one :class:`~wrappers.cbf.backup.BackupConditions` each, ``>= 1``;
            the same ``nx``, ``nu``, input box and number of conditions ``m`` (the QP has ``m``
            rows whichever is chosen), stepped by the same plant. The first is the *primary*
            backup (chosen on a tie).
        names: One name per backup (reported as the chosen backup); default ``"backup0"``, ...
        hysteresis: How much larger (in the certificate's units, ``>= 0``) another backup's
            certificate must be before the choice leaves a backup that still certifies the state.

    Attributes:
        members: The backups' conditions, in order.
        backup_names: Their names.
        nx: State dimension.
        nu: Input dimension.
        m: Conditions per state (the chosen backup's).
        names: The condition labels (the primary's; every member has as many).
        hysteresis: As given.
        last_choice: The index of the backup chosen at the last evaluation of each episode key
            (keys are ints ``>= 0``: the single filter's 0, a vector env's env indices).

    Raises:
        ValueError: no member, a member that is not a ``BackupConditions``, members of different
            ``nx``, ``nu``, ``m``, input box or ``dt``, names of the wrong number or repeated, or a
            bad ``hysteresis``.
    """

    #: The filter passes episode keys to :meth:`batch` and :meth:`reset_choice` (the choice is remembered per key).
    keyed = True

    def __init__(
        self,
        members: Sequence[BackupConditions],
        names: Sequence[str] | None = None,
        hysteresis: float = DEFAULT_HYSTERESIS,
    ) -> None:
        members = tuple(members)
        if not members:
            raise ValueError("MultiBackupConditions needs at least one backup")
        for i, member in enumerate(members):
            if not isinstance(member, BackupConditions):
                raise ValueError(f"backup {i} must be a BackupConditions, got {type(member).__name__}")
        first = members[0]
        for i, member in enumerate(members[1:], 1):
            for attr in ("nx", "nu", "m"):
                if getattr(member, attr) != getattr(first, attr):
                    raise ValueError(
                        f"every backup must have the same {attr}: backup 0 has {getattr(first, attr)}, "
                        f"backup {i} has {getattr(member, attr)} (pad the rollout settings to match)"
                    )
            if not _same_box(first, member):
                raise ValueError(f"every backup must have the same input box; backup {i}'s differs from backup 0's")
            if not math.isclose(member.model.dt, first.model.dt, rel_tol=0, abs_tol=1e-12):
                raise ValueError(f"every backup must step the same plant: backup {i}'s dt differs from backup 0's")
        labels = tuple(f"backup{i}" for i in range(len(members))) if names is None else tuple(map(str, names))
        if len(labels) != len(members) or len(set(labels)) != len(labels):
            raise ValueError(f"names must be {len(members)} distinct names, one per backup, got {list(labels)}")
        self.members = members
        self.backup_names = labels
        self.hysteresis = finite_positive("hysteresis", hysteresis, allow_zero=True)
        self.nx, self.nu, self.m = first.nx, first.nu, first.m
        self.names = first.names
        self.u_low, self.u_high = first.u_low, first.u_high
        #: ``"compiled"`` if every backup's kernels are compiled, else ``"torch"``.
        self.backend = "compiled" if all(m.backend == "compiled" for m in members) else "torch"
        self._memory = np.full(16, -1, dtype=int)  # episode key (>= 0) -> previous choice, -1: none
        # The last evaluation's states and choices (the fallback's choice), and their lookup built on demand.
        self._last_x: np.ndarray | None = None
        self._last_choice: np.ndarray | None = None
        self._recent: dict[bytes, int] | None = None
        self.fallback_reason: str | None = next((m.fallback_reason for m in members if m.fallback_reason), None)

    # --- what the filter and the wrappers read -----------------------------------------------------------------------
    @property
    def model(self) -> Any:
        """The plant's step model (the primary's; every backup steps the same plant)."""
        return self.members[0].model

    @property
    def form(self) -> str:
        """The primary's condition form (``"continuous"`` or ``"discrete"``)."""
        return self.members[0].form

    @property
    def disturbance(self) -> Disturbance | None:
        """The configured disturbance (every member has the same)."""
        return self.members[0].disturbance

    @property
    def tightening(self) -> Disturbance | None:
        """The primary's tightening (:attr:`~wrappers.cbf.backup.BackupConditions.tightening`)."""
        return self.members[0].tightening

    def with_disturbance(self, disturbance: Disturbance | None) -> MultiBackupConditions:
        """A copy with every member tightened against ``disturbance`` (their kernels shared); no choice remembered.

        Raises:
            ValueError: as :meth:`~wrappers.cbf.backup.BackupConditions.with_disturbance`.
        """
        members = [m.with_disturbance(disturbance) for m in self.members]
        return MultiBackupConditions(members, self.backup_names, self.hysteresis)

    # --- the choice --------------------------------------------------------------------------------------------------
    def certificates(self, x: np.ndarray) -> np.ndarray:
        """Every backup's certificate of states ``x (B, nx)`` -> ``(B, n)``: ``>= 0`` where that backup certifies.

        Raises:
            ValueError: ``x`` of the wrong shape.
        """
        x = self._check_batch(x)
        return np.stack([m.lowest(x) for m in self.members], axis=1)

    def select(
        self, x: np.ndarray, keys: Sequence[int] | np.ndarray | None = None, remember: bool = True
    ) -> np.ndarray:
        """The backup chosen at each state ``x (B, nx)`` -> ``(B,)`` int indices into :attr:`members`.

        The largest certificate (the first on a tie); but the previous choice of the state's
        episode key is kept while its certificate is ``>= 0`` and no other exceeds it by more
        than :attr:`hysteresis`. ``remember`` stores the choices as the keys' previous ones.

        Args:
            x: States ``(B, nx)``.
            keys: Each state's episode key ``(B,)``; default ``0 .. B-1``.
            remember: Store the choices for the next call (and for the backup action at these states).

        Raises:
            ValueError: ``x`` or ``keys`` of the wrong shape.
        """
        x = self._check_batch(x)
        keys = self._keys(keys, x.shape[0])
        if x.shape[0] == 1:  # the single filter's path, in scalars
            return np.array([self._select_one(x, int(keys[0]), remember)])
        cert = self.certificates(x)
        finite = np.where(np.isfinite(cert), cert, -math.inf)
        rows = np.arange(x.shape[0])
        best = np.argmax(finite, axis=1)
        prev = self._previous(keys)
        known = prev >= 0
        kept = np.where(known, finite[rows, np.maximum(prev, 0)], -math.inf)
        keep = known & (kept >= 0.0) & (finite[rows, best] <= kept + self.hysteresis)
        choice = np.where(keep, prev, best)
        if remember:
            self._remember(keys, choice)
            self._last_x, self._last_choice, self._recent = x.copy(), choice.copy(), None
        return choice

    def _select_one(self, x: np.ndarray, key: int, remember: bool) -> int:
        """:meth:`select` of one state ``x (1, nx)`` at episode key ``key``."""
        values = [m.lowest_of_one(x) for m in self.members]  # -inf where not finite
        best = max(range(len(values)), key=values.__getitem__)  # the first on a tie
        prev = int(self._memory[key]) if key < self._memory.shape[0] else -1
        choice = best
        if prev >= 0 and prev != best and values[prev] >= 0.0 and values[best] <= values[prev] + self.hysteresis:
            choice = prev
        if remember:
            if key >= self._memory.shape[0]:
                self._remember(np.array([key]), np.array([choice]))
            else:
                self._memory[key] = choice
            self._last_x, self._last_choice, self._recent = x.copy(), np.array([choice]), None
        return choice

    def _previous(self, keys: np.ndarray) -> np.ndarray:
        """The previous choice of each key ``(B,)``, ``-1`` where none."""
        out = np.full(keys.shape[0], -1, dtype=int)
        memory = self._memory
        inside = (keys >= 0) & (keys < memory.shape[0])
        out[inside] = memory[keys[inside]]
        return out

    def _remember(self, keys: np.ndarray, choice: np.ndarray) -> None:
        if keys.size and int(keys.max()) >= self._memory.shape[0]:
            grown = np.full(max(int(keys.max()) + 1, 2 * self._memory.shape[0]), -1, dtype=int)
            grown[: self._memory.shape[0]] = self._memory
            self._memory = grown
        self._memory[keys] = choice

    @property
    def last_choice(self) -> dict[int, int]:
        """The index of the backup chosen at the last evaluation of each episode key that has one."""
        return {int(k): int(c) for k, c in enumerate(self._memory) if c >= 0}

    def reset_choice(self, keys: Iterable[int] | None = None) -> None:
        """Forget the previous choice of every episode key (or of ``keys``): a new episode chooses afresh."""
        if keys is None:
            self._memory[:] = -1
        else:
            ks = np.array([int(k) for k in keys], dtype=int)
            ks = ks[(ks >= 0) & (ks < self._memory.shape[0])]
            self._memory[ks] = -1
        self._last_x, self._last_choice, self._recent = None, None, None

    def chosen(self, key: int = 0) -> str | None:
        """The name of the backup chosen at episode key ``key``'s last evaluation (``None`` before any)."""
        key = int(key)
        index = int(self._memory[key]) if 0 <= key < self._memory.shape[0] else -1
        return None if index < 0 else self.backup_names[index]

    def _choice_of(self, x: np.ndarray) -> np.ndarray:
        """The choice at each state of ``x (B, nx)``: the last evaluation's where it saw the state, else fresh."""
        if self._recent is None and self._last_x is not None and self._last_choice is not None:
            self._recent = {row.tobytes(): int(c) for row, c in zip(self._last_x, self._last_choice, strict=True)}
        recent = self._recent or {}
        known = [recent.get(row.tobytes()) for row in x]
        if all(k is not None for k in known):
            return np.array(known, dtype=int)
        fresh = self.select(x, remember=False)
        return np.array([f if k is None else k for k, f in zip(known, fresh, strict=True)], dtype=int)

    # --- the BarrierConditions contract ------------------------------------------------------------------------------
    def __call__(self, x: np.ndarray, u_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chosen backup's conditions at one state (episode key 0): ``h (m,)``, ``a (m,)``, ``b (m, nu)``.

        Raises:
            ValueError: ``x`` or ``u_ref`` of the wrong shape.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.nx,):
            raise ValueError(f"x must have shape ({self.nx},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            return self.members[0](x, u_ref)  # marked infeasible by the member (h = a = -inf), with its reason
        member = self.members[int(self.select(x[None], (0,))[0])]
        out = member(x, u_ref)
        self.fallback_reason = member.fallback_reason
        return out

    def batch(
        self, x: np.ndarray, u_ref: np.ndarray, keys: Sequence[int] | np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chosen backups' conditions at ``x (B, nx)``: ``h (B, m)``, ``a (B, m)``, ``b (B, m, nu)``.

        Args:
            x: States ``(B, nx)``.
            u_ref: Nominal inputs ``(B, nu)``.
            keys: Episode keys ``(B,)`` (default ``0 .. B-1``) the choice is remembered under.

        Raises:
            ValueError: wrong shapes.
        """
        x = self._check_batch(x)
        u = np.ascontiguousarray(u_ref, dtype=np.float64)
        if u.shape != (x.shape[0], self.nu):
            raise ValueError(f"u_ref must have shape ({x.shape[0]}, {self.nu}), got {u.shape}")
        finite = np.all(np.isfinite(x), axis=1)
        choice = np.zeros(x.shape[0], dtype=int)
        if finite.any():
            keys_ = self._keys(keys, x.shape[0])
            choice[finite] = self.select(x[finite], keys_[finite])
        h = np.empty((x.shape[0], self.m))
        a = np.empty((x.shape[0], self.m))
        b = np.empty((x.shape[0], self.m, self.nu))
        self.fallback_reason = None
        for index in np.unique(choice):
            rows = np.flatnonzero(choice == index)
            member = self.members[int(index)]
            h[rows], a[rows], b[rows] = member.batch(x[rows], u[rows])
            self.fallback_reason = self.fallback_reason or member.fallback_reason
        return h, a, b

    # --- certification and verification ------------------------------------------------------------------------------
    def lowest(self, x: np.ndarray) -> np.ndarray:
        """The union's certificate of states ``x (B, nx)`` -> ``(B,)``: the largest backup's (``-inf``: none finite)."""
        cert = self.certificates(x)
        return np.max(np.where(np.isfinite(cert), cert, -math.inf), axis=1)

    def certified(self, x: np.ndarray) -> np.ndarray:
        """Whether some backup certifies each state ``x (B, nx)``: ``(B,)`` bool."""
        return self.lowest(x) >= 0.0

    def lowest_torch(self, x: Tensor) -> Tensor:
        """:meth:`lowest` in eager torch, differentiable (the largest member's): ``x (..., nx)`` -> ``(...)``."""
        values = [m.lowest_torch(x) for m in self.members]
        return values[0] if len(values) == 1 else torch.stack(values, 0).max(0).values

    def accepts(self, x: np.ndarray, u: np.ndarray) -> bool:
        """Whether ``u (nu,)`` at ``x (nx,)`` leads to a state some backup certifies (the verification)."""
        return any(m.accepts(x, u) for m in self.members)

    def batch_accepts(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`accepts` of ``B`` states and inputs: ``x (B, nx)``, ``u (B, nu)`` -> ``(B,)`` bool.

        Each backup is asked only about the rows no earlier backup accepted.

        Raises:
            ValueError: ``x`` or ``u`` of the wrong shape.
        """
        x = self._check_batch(x)
        u = np.ascontiguousarray(u, dtype=np.float64)
        if u.shape != (x.shape[0], self.nu):
            raise ValueError(f"u must have shape ({x.shape[0]}, {self.nu}), got {u.shape}")
        ok = np.zeros(x.shape[0], dtype=bool)
        for member in self.members:
            rows = np.flatnonzero(~ok)
            if not rows.size:
                break
            ok[rows] = member.batch_accepts(x[rows], u[rows])
        return ok

    @property
    def spec(self) -> BackupSpec:
        """The primary's :class:`~wrappers.cbf.backup_spec.BackupSpec` (constraints and tightening shared)."""
        return self.members[0].spec

    @property
    def plan_kernel(self) -> Any:
        """The primary's compiled plan rollout (every backup steps the same model), ``None`` on the eager path."""
        return self.members[0].plan_kernel

    @property
    def checks_plans(self) -> bool:
        """Every backup can vouch for a plan (:attr:`~wrappers.cbf.backup.BackupConditions.checks_plans`)."""
        return all(m.checks_plans for m in self.members)

    def plan_steps(self, x: np.ndarray, plan: np.ndarray) -> int:
        """:meth:`~wrappers.cbf.backup.BackupConditions.plan_steps`, the hand-over state certified by any backup."""
        return plan_steps(self, x, plan)

    def next_state(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The plant model's step ``F(x, u)`` of ``x (B, nx)`` under ``u (B, nu)`` -> ``(B, nx)``."""
        return self.members[0].next_state(x, u)

    def rollout(self, x: np.ndarray | Tensor) -> np.ndarray:
        """The backup trajectory ``(steps + 1, nx)`` of the backup :meth:`select` would choose at ``x (nx,)`` afresh."""
        xv = self._check_batch(np.asarray(x, dtype=np.float64).reshape(1, self.nx))
        return self.members[int(self.select(xv, remember=False)[0])].rollout(xv[0])

    # --- the backup action -------------------------------------------------------------------------------------------
    def backup_action(self, x: np.ndarray) -> np.ndarray:
        """The chosen backup's input ``(nu,)`` at ``x (nx,)``, clipped to the box, never NaN."""
        return self.batch_backup_action(np.asarray(x, dtype=np.float64).reshape(1, self.nx))[0]

    def batch_backup_action(self, x: np.ndarray) -> np.ndarray:
        """The chosen backup's input at each state ``x (B, nx)`` -> ``(B, nu)``, never NaN.

        The choice of the last evaluation at that state (:meth:`batch`, ``__call__``), else a
        fresh :meth:`select`: the backup action certifies the state whenever any backup does.
        """
        return self._per_choice(self._check_batch(x), "batch_backup_action")

    def raw_backup_action(self, x: np.ndarray) -> np.ndarray:
        """:meth:`batch_backup_action`, NaN rows where the chosen backup's input is not finite (the filter's check)."""
        return self._per_choice(self._check_batch(x), "raw_backup_action")

    def _per_choice(self, x: np.ndarray, method: str) -> np.ndarray:
        out = np.empty((x.shape[0], self.nu))
        finite = np.all(np.isfinite(x), axis=1)
        choice = np.zeros(x.shape[0], dtype=int)
        if finite.any():
            choice[finite] = self._choice_of(x[finite])
        for index in np.unique(choice):
            rows = np.flatnonzero(choice == index)
            out[rows] = getattr(self.members[int(index)], method)(x[rows])
        return out

    # --- checks ------------------------------------------------------------------------------------------------------
    def _check_batch(self, x: object) -> np.ndarray:
        return state_batch(x, self.nx)

    @staticmethod
    def _keys(keys: Sequence[int] | np.ndarray | None, n: int) -> np.ndarray:
        if keys is None:
            return np.arange(n)
        arr = np.asarray(keys)
        if arr.shape != (n,) or not np.issubdtype(arr.dtype, np.integer) or (arr.size and arr.min() < 0):
            raise ValueError(f"keys must be ({n},) ints >= 0, got {arr.dtype} {arr.shape}")
        return arr.astype(int)


def _same_box(a: BackupConditions, b: BackupConditions) -> bool:
    if (a.u_low is None) != (b.u_low is None):
        return False
    if a.u_low is None or b.u_low is None or a.u_high is None or b.u_high is None:
        return True
    return bool(np.array_equal(a.u_low, b.u_low) and np.array_equal(a.u_high, b.u_high))
