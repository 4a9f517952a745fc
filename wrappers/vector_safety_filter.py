"""A Gymnasium vector wrapper that filters every action of a ``VectorEnv`` with one batched CBF-QP call.

:class:`VectorCBFSafetyFilter` is :class:`~wrappers.safety_filter.CBFSafetyFilter` for a
``gymnasium.vector.VectorEnv`` of ``N`` envs: the same constructor arguments (the system from a
task model, duck-typed, or explicit ``f``, ``g``, ``barriers`` / ``backup_set``), the same
filter and config, the same ``info`` fields as arrays with their ``_key`` masks, but one
:class:`~wrappers.cbf.batch.BatchSafetyFilter` call per step instead of ``N`` single ones.

The task model is looked for at ``env.unwrapped.task`` (a vector env that exposes its batched
task model), else in the sub-envs (``env.get_attr("task")``, as for a ``SyncVectorEnv`` of single
SafeNav envs; they must all be of one type and ``barrier_form``, and the first one's
parameters are used). The states come from ``infos["state"]`` ``(N, nx)`` of the last
``reset``/``step`` (only the rows its ``_state`` mask marks are new), or from ``state_fn``.

Autoreset (the vector env's ``metadata["autoreset_mode"]``, Gymnasium's ``NEXT_STEP`` if it is
missing, as Gymnasium's own vector wrappers assume):

- ``NEXT_STEP``: an env that terminated or truncated at the previous step ignores this step's
  action (the vector env resets it), so it is not filtered against its stale state: it gets its
  box-clipped nominal action, ``cbf_status`` ``"autoreset"`` and every other ``cbf_*`` /
  ``action_*`` mask ``False``, exactly as a ``SyncVectorEnv`` of :class:`CBFSafetyFilter` envs
  reports that step (no filter info). The mask is tracked as ``SyncVectorEnv`` does
  (``terminations | truncations``, cleared by ``reset``, per env by ``reset_mask``).
- ``SAME_STEP``: the info state after a terminating step is already the new start: every env
  is filtered at every step. An env that finished this step has this step's filter info in
  ``infos["final_info"]`` (with the rest of that step's info, as a ``SyncVectorEnv`` of
  :class:`CBFSafetyFilter` envs puts it); its top level is the new episode's reset info.
- ``DISABLED``: every env is filtered; the caller resets finished envs with
  ``reset(options={"reset_mask": ...})``, whose new states are read from the masked rows.

At a state the filter has no answer for (non-finite conditions, every solver failed, a backup
action that is not finite) the nominal action is never sent (:meth:`~wrappers.cbf.filter.SafetyFilter.decide`);
the ``RuntimeWarning`` is issued once per episode of each env (its episode ends with its reset:
``reset``, ``reset_mask``, or an autoreset).

Nothing here imports ``safe_nav_envs`` or ``agents``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorActionWrapper, VectorEnv

from wrappers.cbf.barrier import Barrier, Dynamics
from wrappers.cbf.batch import BatchFilterResult, BatchSafetyFilter
from wrappers.cbf.filter import SafetyFilterConfig
from wrappers.safety_filter import BackupSets, build_filter, real_action

__all__ = ["AUTORESET_STATUS", "VectorCBFSafetyFilter", "VectorStateFn"]

#: ``(observations, infos) -> states (N, nx)``: how the vector wrapper reads the current states (every row).
VectorStateFn = Callable[[Any, dict[str, Any]], np.ndarray]
#: The ``cbf_status`` of an env that is being autoreset this step (its action is ignored, not filtered).
AUTORESET_STATUS = "autoreset"
#: The info keys this wrapper adds (each with its ``_key`` mask).
_KEYS = (
    "action_nominal",
    "action_filtered",
    "cbf_active",
    "cbf_infeasible",
    "cbf_fallback",
    "cbf_status",
    "cbf_slack",
    "cbf_solve_time",
    "cbf_backup",
)


def _vector_task(env: VectorEnv) -> Any:
    """The task model of a vector env: its own (``env.unwrapped.task``), else its sub-envs' (one type and form)."""
    task = getattr(env.unwrapped, "task", None)
    if task is not None:
        return task
    get_attr = getattr(env, "get_attr", None)  # SyncVectorEnv / AsyncVectorEnv: ask every sub-env
    if not callable(get_attr):
        return None
    try:
        tasks = tuple(get_attr("task"))
    except Exception:  # no sub-env has one (AttributeError), or the vector env cannot be asked
        return None
    if not tasks or any(t is None for t in tasks):
        return None
    kinds = {(type(t), getattr(t, "barrier_form", None)) for t in tasks}
    if len(kinds) > 1:
        raise ValueError(
            "the sub-envs' task models differ in type or barrier_form; one filter serves all envs: "
            "pass f, g and barriers or backup_set explicitly"
        )
    return tasks[0]


class VectorCBFSafetyFilter(VectorActionWrapper):
    """Filter the actions of every env of a vector env with one :class:`BatchSafetyFilter` call per step.

    Every ``step`` info gains the single wrapper's fields as arrays over the ``N`` envs, each with
    its ``_key`` bool mask (``True`` where the env's action was filtered this step):

    - ``action_nominal`` ``(N, nu)`` float64: the actions as given;
    - ``action_filtered`` ``(N, nu)`` (the action space's dtype): the actions sent to the env;
    - ``cbf_active``, ``cbf_infeasible`` ``(N,)`` bool; ``cbf_fallback``, ``cbf_status`` ``(N,)``
      object arrays of str (``None`` where masked off); ``cbf_slack`` ``(N,)`` float64: as
      :class:`~wrappers.safety_filter.CBFSafetyFilter`. ``cbf_status`` is also set for an env that
      is reset this step under NEXT_STEP (``"autoreset"``: its action is ignored, not filtered);
      under SAME_STEP an env that finished this step has all of them in ``final_info`` (module
      docstring);
    - ``cbf_solve_time`` ``(N,)`` float64: the wall time of this step's one batched filter call
      (all filtered envs together, the same value in every filtered entry), not a per-env time;
    - ``cbf_backup`` ``(N,)`` object array: the chosen backup's name with several backups, else ``None``.

    ``cbf_fallback`` may be ``"safe_action"``, as for the single wrapper; ``step`` raises
    :class:`~wrappers.cbf.filter.NonFiniteConditionError` where the single wrapper would.

    The last :class:`BatchFilterResult` (its rows: the filtered envs, in order) is ``last_result``
    and the envs it covers ``last_filtered`` (``(N,)`` bool).

    Args:
        env: The vector env: a ``gymnasium.vector.VectorEnv`` whose ``single_action_space`` is a
            1-D ``Box`` and whose ``action_space`` is its batched ``(N, nu)`` ``Box``.
        f: Drift ``(..., nx) -> (..., nx)`` (torch); with ``g`` and ``barriers`` or ``backup_set``,
            replaces the task model.
        g: Input matrix ``(..., nx) -> (..., nx, nu)`` (torch).
        barriers: The (higher-order) barriers to enforce.
        backup_set: A backup-set CBF to enforce instead of ``barriers``.
        u_low: Input lower bound ``(nu,)``; default the task model's, else the single action space's.
        u_high: Input upper bound ``(nu,)``; default as ``u_low``.
        state_fn: ``(observations, infos) -> (N, nx)``, every env's current state; default
            ``infos["state"]`` (the rows its ``_state`` mask marks).
        config: Filter settings (:class:`SafetyFilterConfig`).
        state_dim: ``nx``; default the task model's.
        disturbance_matrix: ``D (nx, nd)`` of a robust config's disturbance; default the task
            model's ``disturbance_matrix()``, else the identity (as :class:`CBFSafetyFilter`).

    Raises:
        ValueError: ``env`` is not a ``VectorEnv``; its action spaces are not a 1-D single ``Box``
            batched to ``(N, nu)``; the sub-envs' task models differ; or as
            :class:`~wrappers.safety_filter.CBFSafetyFilter` (system arguments, bounds).
    """

    def __init__(
        self,
        env: VectorEnv,
        f: Dynamics | None = None,
        g: Dynamics | None = None,
        barriers: Sequence[Barrier] | None = None,
        u_low: Sequence[float] | np.ndarray | None = None,
        u_high: Sequence[float] | np.ndarray | None = None,
        state_fn: VectorStateFn | None = None,
        config: SafetyFilterConfig | None = None,
        state_dim: int | None = None,
        backup_set: BackupSets | None = None,
        disturbance_matrix: np.ndarray | None = None,
    ) -> None:
        if not isinstance(env, VectorEnv):
            raise ValueError(
                f"VectorCBFSafetyFilter needs a gymnasium.vector.VectorEnv, got {type(env).__name__} "
                "(wrap a single env with CBFSafetyFilter)"
            )
        super().__init__(env)
        n, single, batched = int(env.num_envs), env.single_action_space, env.action_space
        if not isinstance(single, spaces.Box) or len(single.shape) != 1:
            raise ValueError(f"VectorCBFSafetyFilter needs a 1-D Box single_action_space, got {single}")
        if not isinstance(batched, spaces.Box) or batched.shape != (n, *single.shape):
            raise ValueError(
                f"VectorCBFSafetyFilter needs a batched Box action_space of shape {(n, *single.shape)}, got {batched}"
            )
        flt = build_filter(
            single,
            lambda: _vector_task(env),
            "VectorCBFSafetyFilter",
            "env.unwrapped (and the sub-envs)",
            f=f,
            g=g,
            barriers=barriers,
            backup_set=backup_set,
            u_low=u_low,
            u_high=u_high,
            config=config,
            state_dim=state_dim,
            disturbance_matrix=disturbance_matrix,
        )
        if flt.nx is None:
            raise ValueError("VectorCBFSafetyFilter needs the state dimension: pass state_dim")
        self.filter = BatchSafetyFilter(flt)
        self._n, self._nu, self._dtype = n, int(single.shape[0]), single.dtype
        self._state_fn = state_fn
        self._mode = self._autoreset_mode(env)
        self._states: np.ndarray | None = None
        self._autoreset = np.zeros(n, dtype=bool)
        self.last_result: BatchFilterResult | None = None
        self.last_filtered = np.zeros(n, dtype=bool)
        self._nominal = np.zeros((n, self._nu))
        self._plans: np.ndarray | None = None

    @staticmethod
    def _autoreset_mode(env: VectorEnv) -> AutoresetMode:
        mode = env.metadata.get("autoreset_mode")
        if mode is None:
            warnings.warn(
                f"{env} has no metadata['autoreset_mode']; VectorCBFSafetyFilter assumes AutoresetMode.NEXT_STEP",
                UserWarning,
                stacklevel=3,
            )
            return AutoresetMode.NEXT_STEP
        try:
            return mode if isinstance(mode, AutoresetMode) else AutoresetMode(mode)
        except ValueError as exc:
            raise ValueError(f"unknown metadata['autoreset_mode'] {mode!r}") from exc

    @property
    def autoreset_mode(self) -> AutoresetMode:
        """The vector env's autoreset mode, as this wrapper reads it."""
        return self._mode

    # --- states -------------------------------------------------------------------------------------------------------
    def _new_states(self, obs: Any, infos: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """The states ``(N, nx)`` in ``obs`` / ``infos`` and which rows are new ``(N,)``."""
        n, nx = self._n, self.filter.nx
        if self._state_fn is not None:
            states, fresh = np.array(self._state_fn(obs, infos), dtype=np.float64), np.ones(n, dtype=bool)
        elif "state" in infos:
            states = np.array(infos["state"], dtype=np.float64)
            fresh = np.array(infos.get("_state", np.ones(n, dtype=bool)), dtype=bool)
        else:
            raise ValueError(
                "VectorCBFSafetyFilter reads the states from infos['state'], which this vector env does not provide; "
                "pass state_fn=lambda obs, infos: ... (returning (num_envs, nx)) to say where they are"
            )
        if states.shape != (n, nx) or fresh.shape != (n,):
            who = "state_fn" if self._state_fn is not None else "infos['state']"
            raise ValueError(f"{who} gave states of shape {states.shape}; the filter needs ({n}, {nx})")
        return states, fresh

    def _update_states(self, obs: Any, infos: dict[str, Any], must_cover: np.ndarray) -> None:
        states, fresh = self._new_states(obs, infos)
        missing = must_cover & ~fresh
        if missing.any():
            raise ValueError(f"infos['state'] has no state for envs {np.flatnonzero(missing)[:10].tolist()}")
        if self._states is None:
            self._states = np.zeros_like(states)
        self._states[fresh] = states[fresh]  # a copy: the env may reuse its buffers

    # --- Gymnasium API ------------------------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset (all envs, or those of ``options["reset_mask"]``) and read their new states."""
        mask = None
        if options is not None and "reset_mask" in options:
            mask = np.array(options["reset_mask"], dtype=bool)  # read first: SyncVectorEnv pops it
        obs, infos = self.env.reset(seed=seed, options=options)  # type: ignore[arg-type]  # Sync/Async take lists
        if mask is None or self._states is None:
            self._update_states(obs, infos, np.ones(self._n, dtype=bool))
            self._autoreset[:] = False
            self.filter.reset_episode()
        else:
            self._update_states(obs, infos, mask)
            self._autoreset[mask] = False
            self.filter.reset_episode(np.flatnonzero(mask))
        self.last_result, self.last_filtered, self._plans = None, np.zeros(self._n, dtype=bool), None
        return obs, infos

    def offer_plans(self, plans: Any) -> None:
        """Offer every env's planner inputs ``plans (N, H, nu)`` for the next ``step`` (row ``i``: env ``i``'s).

        Row ``i``'s first input is env ``i``'s action.

        The next step's batched filter call checks each filtered env's plan as
        :meth:`~wrappers.safety_filter.CBFSafetyFilter.offer_plan` does one env's (gatekeeper: the plan
        then the backup from its end, safe and ending certified, lets the action through unchanged,
        ``cbf_status="plan"``); the plans are used once. The evaluation loop offers a batched planner's
        plans (``agent.last_plan``) to a vector env that has this method.

        Raises:
            ValueError: ``plans`` not real numbers of shape ``(N, H, nu)``, ``H >= 1``.
        """
        p = real_action(plans, "plans")
        if p.ndim != 3 or p.shape[0] != self._n or p.shape[2] != self._nu or p.shape[1] < 1:
            raise ValueError(f"plans must have shape ({self._n}, H, {self._nu}) with H >= 1, got {p.shape}")
        if not np.all(np.isfinite(p)):
            bad = np.flatnonzero(~np.isfinite(p).all(axis=(1, 2)))
            raise ValueError(f"plans must be finite; envs {bad[:10].tolist()} are not")
        self._plans = p

    def actions(self, actions: Any) -> np.ndarray:
        """The filtered actions ``(N, nu)`` for the current states (``VectorActionWrapper`` API), recorded.

        Raises:
            gymnasium.error.ResetNeeded: before the first ``reset``.
            ValueError: actions of the wrong shape or not finite.
        """
        if self._states is None:
            raise gym.error.ResetNeeded("call reset() before step(): the filter needs the current states")
        n, nu = self._n, self._nu
        u_nom = real_action(actions, "actions")  # a copy: the caller's array is never modified
        if u_nom.shape != (n, nu):
            if nu == 1 and u_nom.shape == (n,):
                u_nom = u_nom.reshape(n, 1)
            else:
                raise ValueError(f"actions must have shape ({n}, {nu}), got {u_nom.shape}")
        if not np.all(np.isfinite(u_nom)):
            bad = np.flatnonzero(~np.isfinite(u_nom).all(1))
            raise ValueError(f"actions must be finite; envs {bad[:10].tolist()} are not")
        run = ~self._autoreset if self._mode == AutoresetMode.NEXT_STEP else np.ones(n, dtype=bool)
        out = np.clip(u_nom, self.filter.u_low, self.filter.u_high)  # what a resetting env is sent (and ignores)
        result = None
        plans, self._plans = self._plans, None
        if run.any():
            out[run], result = self.filter.filter(
                self._states[run], u_nom[run], keys=np.flatnonzero(run), plans=None if plans is None else plans[run]
            )
        self.last_result, self.last_filtered, self._nominal = result, run, u_nom
        return out.astype(self._dtype)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        filtered = self.actions(actions)
        obs, rewards, terminations, truncations, infos = self.env.step(filtered)
        infos = dict(infos)
        self._add_filter_info(infos, filtered, np.logical_or(terminations, truncations))
        self._update_states(obs, infos, np.ones(self._n, dtype=bool))  # a stale state would be filtered wrongly
        done = np.logical_or(terminations, truncations)
        if self._mode == AutoresetMode.NEXT_STEP:  # as SyncVectorEnv: these envs reset at the next step
            self._autoreset = done
        if self._mode != AutoresetMode.DISABLED and done.any():  # their next states start new episodes
            self.filter.reset_episode(np.flatnonzero(done))
        return obs, rewards, terminations, truncations, infos

    def _add_filter_info(self, infos: dict[str, Any], filtered: np.ndarray, done: np.ndarray) -> None:
        """The single wrapper's fields as arrays with ``_key`` masks, where a ``SyncVectorEnv`` of singles has them.

        Filtered envs get them at the top level; under NEXT_STEP an env being reset gets only
        ``cbf_status = "autoreset"``; under SAME_STEP an env that finished this step gets them in
        ``final_info`` (with that step's other info: its top level is the new episode's reset info).
        """
        n, run, res = self._n, self.last_filtered, self.last_result
        values: dict[str, np.ndarray] = {
            "action_nominal": np.zeros((n, self._nu)),
            "action_filtered": np.zeros((n, self._nu), dtype=self._dtype),
            "cbf_active": np.zeros(n, dtype=bool),
            "cbf_infeasible": np.zeros(n, dtype=bool),
            "cbf_fallback": np.full(n, None, dtype=object),
            "cbf_status": np.full(n, AUTORESET_STATUS, dtype=object),
            "cbf_slack": np.zeros(n),
            "cbf_solve_time": np.zeros(n),
            "cbf_backup": np.full(n, None, dtype=object),
        }
        if res is not None:
            values["action_nominal"][run] = self._nominal[run]
            values["action_filtered"][run] = filtered[run]
            values["cbf_active"][run] = res.active
            values["cbf_infeasible"][run] = res.infeasible
            values["cbf_fallback"][run] = res.fallback
            values["cbf_status"][run] = res.status
            values["cbf_slack"][run] = res.slack
            values["cbf_solve_time"][run] = res.solve_time
            if res.backup is not None:
                values["cbf_backup"][run] = res.backup
        top, status_top = run.copy(), np.ones(n, dtype=bool)
        if self._mode == AutoresetMode.SAME_STEP and done.any():
            final = dict(infos.get("final_info", {}))
            for key in _KEYS:
                final[key], final[f"_{key}"] = _masked(values[key], done & run), done & run
            infos["final_info"] = final
            top, status_top = top & ~done, ~done
        for key in _KEYS:
            mask = status_top if key == "cbf_status" else top
            infos[key], infos[f"_{key}"] = _masked(values[key], mask), mask


def _masked(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``values`` where ``mask``, else what a ``SyncVectorEnv`` fills a missing entry with (0, False, None)."""
    if mask.all():
        return values
    out = np.full_like(values, None) if values.dtype == object else np.zeros_like(values)
    out[mask] = values[mask]
    return out
