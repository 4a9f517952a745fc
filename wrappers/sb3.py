"""Stable-Baselines3 on a Gymnasium ``VectorEnv``: :class:`SB3VecEnv` and the episode log :class:`VectorMonitor`.

SB3 (2.x) steps a ``VecEnv`` of its own; for a Gymnasium 1.x ``VectorEnv`` it has no adapter
(SB3 issue #1745: users write one). :class:`SB3VecEnv` is that adapter, with exactly the
semantics ``DummyVecEnv`` gives a list of single envs: ``reset()`` returns the observations
only and uses the seeds of :meth:`~stable_baselines3.common.vec_env.VecEnv.seed` (env ``i``
gets ``s + i``, which is what ``VectorEnv.reset(seed=s)`` gives env ``i``) and the options of
``set_options`` once; ``step_wait`` returns ``(obs, rewards float32, dones bool, infos)``,
one info dict per env, where an env that ended has its *new* episode's first observation in
``obs``, its last one in ``info["terminal_observation"]``, ``info["TimeLimit.truncated"] =
truncated and not terminated``, and the final step's info (so ``is_success`` and
``episode`` of the wrappers below are at the done step); its new episode's reset info goes
to ``reset_infos``. The vector env must autoreset in ``SAME_STEP`` mode (the final
observation and step info then come from ``infos["final_obs"]``/``["final_info"]``).

:class:`VectorMonitor` is SB3's ``Monitor`` for every env of a ``VectorEnv`` at once (a
Gymnasium wrapper, so it sits where ``Monitor`` sits in a single-env stack). SB3's own
``VecMonitor`` wraps the SB3 ``VecEnv`` instead, i.e. outside every Gymnasium wrapper, where
it would sum a shaped reward; it also sums in float32 and cannot append to the file of a
resumed run.

This module imports ``stable_baselines3`` (nothing else in :mod:`wrappers` does) and
never ``safe_nav_envs`` or ``agents``.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space
from stable_baselines3.common.monitor import ResultsWriter
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from wrappers.rl_vector import EpisodeVectorWrapper, StepRows, autoreset_mode
from wrappers.vector_info import FINAL_KEYS as _FINAL_KEYS
from wrappers.vector_info import info_rows

__all__ = ["SB3VecEnv", "VectorMonitor", "info_rows"]


def _chain(env: VectorEnv[Any, Any, Any]) -> list[VectorEnv[Any, Any, Any]]:
    """``env`` and every env it wraps, outermost first."""
    chain = [env]
    while isinstance(chain[-1], VectorWrapper):
        chain.append(chain[-1].env)
    return chain


class SB3VecEnv(VecEnv):
    """An SB3 ``VecEnv`` of one Gymnasium ``VectorEnv`` (``SAME_STEP`` autoreset, Box spaces).

    Seeding, reset, step and info semantics are ``DummyVecEnv``'s (see the module
    docstring). The ``N`` envs are one object here, so the per-env helpers act on it once:

    - ``get_attr(name)``: the attribute of the outermost env of the wrapper chain that has it
      (as ``gymnasium.Env.get_wrapper_attr``), repeated for each index;
    - ``set_attr(name, value)``: sets it on the outermost env that has it (else on the
      outermost), once;
    - ``env_method(name, ...)``: calls the method found as ``get_attr`` does, once, and repeats
      its result for each index;
    - ``env_is_wrapped(cls)``: whether a wrapper of the chain is a ``cls``, for each index
      (a single-env wrapper such as SB3's ``Monitor`` is never in it: use
      :class:`VectorMonitor`).

    ``set_attr`` and ``env_method`` refuse an ``indices`` that is not every env.
    ``get_images``/``render`` use the vector env's ``render()`` (one frame per env).

    Args:
        env: A Gymnasium 1.x ``VectorEnv`` whose ``single_observation_space`` and
            ``single_action_space`` are ``Box`` es, batched in its ``observation_space`` and
            ``action_space``, with ``metadata["autoreset_mode"] == AutoresetMode.SAME_STEP``.

    Raises:
        TypeError: ``env`` is not a ``VectorEnv``, or a space is not a Box.
        ValueError: Another autoreset mode, or spaces that are not the batched single spaces.
    """

    def __init__(self, env: VectorEnv[Any, Any, Any]) -> None:
        if not isinstance(env, VectorEnv):
            raise TypeError(f"SB3VecEnv wraps a gymnasium.vector.VectorEnv, got {type(env).__name__}")
        mode = autoreset_mode(env)
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"SB3VecEnv needs a vector env that autoresets in AutoresetMode.SAME_STEP (SB3 reports the "
                f"new episode's first observation at the done step), this one is in {mode}: make it with "
                "gym.make_vec(id, num_envs=N, autoreset_mode=AutoresetMode.SAME_STEP) (SafeNav's vector entry "
                "point), or gym.make_vec(id, N, vectorization_mode='sync', vector_kwargs={'autoreset_mode': "
                "AutoresetMode.SAME_STEP})"
            )
        for what in ("observation", "action"):
            single, batched = getattr(env, f"single_{what}_space"), getattr(env, f"{what}_space")
            if not isinstance(single, spaces.Box) or not isinstance(batched, spaces.Box):
                raise TypeError(
                    f"SB3VecEnv needs Box {what} spaces, got single {type(single).__name__}, "
                    f"batched {type(batched).__name__}"
                )
            if batched != batch_space(single, env.num_envs):
                raise ValueError(
                    f"the {what} space {batched} is not the single {what} space {single} batched for "
                    f"{env.num_envs} envs"
                )
        self.env = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self.metadata = dict(env.metadata)
        self._actions: np.ndarray | None = None

    # --- the VecEnv API ---------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        """Reset every env with the pending seeds and options (used once); returns the observations ``(N, ...)``.

        Raises:
            ValueError: Options that differ between envs (the vector env takes one options dict).
        """
        seed = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._options
        if any(o != options[0] for o in options[1:]):
            raise ValueError("SB3VecEnv passes one options dict to the vector env; set_options gave different ones")
        # A list of seeds is VectorEnv's per-env form (SyncVectorEnv, SafeNavVectorEnv), beyond its annotation.
        obs, infos = self.env.reset(seed=seed, options=dict(options[0]) or None)  # type: ignore[arg-type]
        self.reset_infos = info_rows(infos, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return self._obs(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """Step every env; an env that ended is reset (see the class docstring).

        Returns:
            ``(obs (N, ...), rewards float32 (N,), dones bool (N,), infos)``, ``N`` info dicts.

        Raises:
            RuntimeError: Without a pending ``step_async``, or if an ended env has no ``final_obs``.
        """
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        actions, self._actions = self._actions, None
        obs, rewards, terminated, truncated, vinfos = self.env.step(actions)
        terminated, truncated = np.asarray(terminated, dtype=bool), np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        infos = info_rows(vinfos, self.num_envs, skip=_FINAL_KEYS)
        done = np.flatnonzero(dones)
        if done.size:
            have = vinfos.get("_final_obs", np.zeros(self.num_envs, dtype=bool))
            if not np.all(have[done]):
                raise RuntimeError(
                    f"envs {done[~have[done]].tolist()} ended without infos['final_obs']: not a SAME_STEP autoreset"
                )
            final = info_rows(vinfos.get("final_info", {}), self.num_envs)
            for i in done.tolist():
                self.reset_infos[i] = infos[i]  # the top-level info of an ended env is its reset info
                infos[i] = final[i]
                infos[i]["terminal_observation"] = vinfos["final_obs"][i]
        for i, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return self._obs(obs), np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            warnings.warn(
                f"The render mode is {self.render_mode}, but this method assumes it is `rgb_array` to obtain images.",
                stacklevel=2,
            )
            return [None] * self.num_envs
        frames = self.env.render()
        return [None] * self.num_envs if frames is None else [np.asarray(frame) for frame in frames]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the vector env's wrapper chain, once per index.

        Raises:
            AttributeError: No env of the chain has it.
        """
        value = getattr(self._holder(attr_name), attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._all(indices, "set_attr")
        try:
            holder = self._holder(attr_name)
        except AttributeError:
            holder = self.env
        setattr(holder, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        targets = self._all(indices, "env_method")
        result = getattr(self._holder(method_name), method_name)(*method_args, **method_kwargs)
        return [result for _ in targets]

    def env_is_wrapped(self, wrapper_class: type[Any], indices: VecEnvIndices = None) -> list[bool]:
        wrapped = any(isinstance(env, wrapper_class) for env in _chain(self.env)[:-1])
        return [wrapped for _ in self._get_indices(indices)]

    # --- helpers ----------------------------------------------------------------------
    def _obs(self, obs: Any) -> np.ndarray:
        # DummyVecEnv's buffer holds the observation space's dtype.
        return np.asarray(obs, dtype=self.observation_space.dtype)

    def _holder(self, name: str) -> Any:
        for env in _chain(self.env):
            if hasattr(env, name):
                return env
        raise AttributeError(f"no env of {self.env} has an attribute {name!r}")

    def _all(self, indices: VecEnvIndices, what: str) -> list[int]:
        targets = list(self._get_indices(indices))
        if sorted(targets) != list(range(self.num_envs)):
            raise ValueError(
                f"{what}: the {self.num_envs} envs of a vector env are one object; indices must be every env "
                f"(None), got {targets}"
            )
        return targets


class VectorMonitor(EpisodeVectorWrapper):
    """SB3's ``Monitor`` for every env of a ``VectorEnv``: ``info["episode"]`` at each episode's end, a CSV log.

    Per env, as ``Monitor`` does: the return is the float64 sum of the rewards this wrapper
    sees, and at the end of an episode the step info gets ``episode = {"r": round(return, 6),
    "l": length, "t": seconds since construction, **info_keywords}`` (in ``final_info`` in
    same-step mode) and a row is written to ``filename`` (SB3's ``ResultsWriter``, the format
    ``stable_baselines3.common.monitor.load_results`` reads; the episodes of all envs in one
    file, in the order they end).

    Args:
        env: A vector env.
        filename: Path (prefix) of the ``.monitor.csv`` log, or ``None`` for none.
        info_keywords: Step-info entries to copy into ``episode`` and the log.
        override_existing: Start a new file (``False``: append to an existing one, as a resumed
            run does).
    """

    def __init__(
        self,
        env: VectorEnv[Any, Any, Any],
        filename: str | None = None,
        info_keywords: tuple[str, ...] = (),
        override_existing: bool = True,
    ) -> None:
        super().__init__(env)
        self.t_start = time.time()
        self.info_keywords = tuple(info_keywords)
        self.results_writer: ResultsWriter | None = None
        if filename is not None:
            env_id = env.spec.id if env.spec is not None else None
            self.results_writer = ResultsWriter(
                filename,
                header={"t_start": self.t_start, "env_id": str(env_id)},
                extra_keys=self.info_keywords,
                override_existing=override_existing,
            )
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)

    def start(self, rows: np.ndarray, infos: dict[str, Any]) -> None:
        del infos
        self._returns[rows] = 0.0
        self._lengths[rows] = 0

    def on_step(self, rows: StepRows, rewards: np.ndarray) -> np.ndarray:
        # Sequential float64 sums, as Monitor's sum() of its reward list.
        self._returns = np.where(rows.stepped, self._returns + rewards.astype(np.float64), self._returns)
        self._lengths += rows.stepped
        ended = rows.ended & rows.stepped
        if np.any(ended):
            extra = {key: rows.value(key, ended) for key in self.info_keywords}
            episodes = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                episode = {"r": round(float(self._returns[i]), 6), "l": int(self._lengths[i])}
                episode["t"] = round(time.time() - self.t_start, 6)
                episode.update({key: values[i].item() for key, values in extra.items()})
                if self.results_writer is not None:
                    self.results_writer.write_row(episode)
                episodes[i] = episode
            rows.put("episode", episodes, ended)
        return rewards

    def close(self, **kwargs: Any) -> None:
        """Close the env, then the log (``VectorWrapper.close`` calls no ``close_extras`` of a wrapper)."""
        super().close(**kwargs)
        if self.results_writer is not None:
            self.results_writer.close()
            self.results_writer = None
