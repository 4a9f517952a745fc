"""The episode core: the one evaluation loop for every agent, env, script and the CLI.

Per episode it measures, on the environment's own clock: the cumulative cost
(the env's own ``info["step_cost"]`` of the inputs it applied, plus the task's
terminal cost), whether the trajectory stayed safe, whether it reached the
goal, the minimum safety margin, the length, the agent's wall time per
``act``, the wall time per ``env.step`` and, when the env is wrapped in the
CBF filter, the filter's solve time, interventions, QP infeasibilities,
fallbacks by kind and the change it made to the nominal action (read from
``info``), and, for an agent that reports one (:class:`agents.base.ReportsStatus`,
the IPOPT agent), how often each solver status occurred.

Episode ``i`` of a run with seed ``s`` resets the env and the agent with
:func:`~agents.harness.records.episode_seed` ``(s, i)``, so every method sees
the same starts (or, with ``initial_states``, from the states it gives, after
the same seeded reset); :func:`evaluate` steps one episode at a time,
:func:`evaluate_batched` many in lockstep with one batched ``plan`` call,
seeding the planner per episode so that its records do not depend on the batch
size, and :func:`evaluate_vector` the same on a ``gymnasium.vector.VectorEnv``
(``gym.make_vec``), one vector step per control step for the whole batch.
Records stream to a JSON Lines file (:mod:`agents.harness.records`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv

from agents.base import Agent, ReportsStatus
from agents.harness.records import (
    EpisodeRecord,
    RecordsFile,
    append_record,
    describe,
    episode_seed,
    load_records,
    open_records,
)
from agents.harness.summary import EvaluationResult
from agents.planning import check_count
from safe_nav_envs import profile_for
from wrappers.vector_info import FINAL_KEYS, info_rows

__all__ = [
    "BatchPlanner",
    "InitialStates",
    "evaluate",
    "evaluate_batched",
    "evaluate_vector",
    "open_run",
    "resolve_goal_radius",
    "run_episode",
]

Progress = bool | Callable[[Iterable[int]], Iterable[int]]
#: ``episode index -> start state (nx,)``: per-episode starts, each given to the env as
#: ``reset(seed=episode_seed(seed, i), options={"initial_state": ...})`` (the seeded reset is kept).
InitialStates = Callable[[int], np.ndarray]


def _true_state(info: Mapping[str, Any], row: int | None = None) -> np.ndarray:
    """The true state of an info dict (``true_state`` where the env perturbs what it reports, else ``state``).

    With observation noise ``info["state"]`` is what the agent and the filter see; records,
    costs and the resume check use the state the vehicle is in. ``row``: of a vector env's info arrays.
    """
    value = info["true_state"] if "true_state" in info else info["state"]
    return np.asarray(value if row is None else value[row], dtype=np.float64)


class _Recorder:
    """Accumulates one episode's measurements; shared by the sequential and batched loops."""

    def __init__(
        self, task: Any, episode: int, seed: int, info: dict[str, Any], goal_radius: float, keep: bool
    ) -> None:
        self.task, self.episode, self.seed = task, episode, seed
        self.goal_radius, self.keep = goal_radius, keep
        self.states = [_true_state(info)]
        self.margins = [float(info["safety_margin"])]
        self.reached = float(info["distance_to_goal"]) <= goal_radius
        self.cost = 0.0
        self.agent_times: list[float] = []
        self.step_times: list[float] = []
        self.filter_times: list[float] = []
        self.interventions = self.infeasible = 0
        self.fallbacks: dict[str, int] = {}
        self.action_change = 0.0
        self.solver_status: dict[str, int] = {}
        self.terminated = self.done = False

    def step(
        self,
        agent_time: float,
        step_time: float,
        info: dict[str, Any],
        terminated: bool,
        truncated: bool,
        status: str | None = None,
    ) -> None:
        self.agent_times.append(agent_time)
        if status is not None:
            self.solver_status[status] = self.solver_status.get(status, 0) + 1
        self.step_times.append(step_time)
        # The env charges r(x_k, u_k) dt on the input it applied (filtered, clipped): one home for the cost.
        self.cost += float(info["step_cost"])
        if "cbf_solve_time" in info:
            self.filter_times.append(float(info["cbf_solve_time"]))
            self.interventions += bool(info["cbf_active"])
            self.infeasible += bool(info["cbf_infeasible"])
            fallback = str(info.get("cbf_fallback", "none"))
            if fallback != "none":
                self.fallbacks[fallback] = self.fallbacks.get(fallback, 0) + 1
            if "action_nominal" in info and "action_filtered" in info:
                applied, nominal = (np.asarray(info[k], np.float64) for k in ("action_filtered", "action_nominal"))
                self.action_change += float(np.linalg.norm(applied - nominal))
        self.states.append(_true_state(info))
        self.margins.append(float(info["safety_margin"]))
        self.reached = self.reached or float(info["distance_to_goal"]) <= self.goal_radius
        self.terminated = bool(terminated)
        self.done = bool(terminated or truncated)

    def record(self) -> EpisodeRecord:
        return EpisodeRecord(
            episode=self.episode,
            seed=self.seed,
            cost=self.cost + float(self.task.terminal_cost(torch.as_tensor(self.states[-1]))),
            safe=min(self.margins) > 0.0,
            goal_reached=self.reached,
            min_safety_margin=min(self.margins),
            length=len(self.states) - 1,
            terminated=self.terminated,
            agent_times=self.agent_times,
            step_times=self.step_times,
            filter_times=self.filter_times,
            interventions=self.interventions,
            infeasible=self.infeasible,
            fallbacks=dict(sorted(self.fallbacks.items())),
            action_change=self.action_change,
            trajectory=[list(map(float, s)) for s in self.states] if self.keep else None,
            start=[float(v) for v in self.states[0]],
            solver_status=dict(sorted(self.solver_status.items())),
        )


def _statuses(agent: object) -> tuple[str, ...]:
    """What ``agent`` reported of its latest ``act`` / ``plan`` (:class:`~agents.base.ReportsStatus`), else ``()``."""
    return tuple(agent.last_status) if isinstance(agent, ReportsStatus) else ()


def _row(statuses: tuple[str, ...], j: int) -> str | None:
    """Problem ``j``'s status, or ``None`` when the agent reported none for it."""
    return statuses[j] if j < len(statuses) else None


def _reset(env: gym.Env, reset_seed: int, episode: int, initial_states: InitialStates | None) -> tuple[Any, dict]:
    """``env.reset(seed=reset_seed)``, from ``initial_states(episode)`` if given."""
    if initial_states is None:
        return env.reset(seed=reset_seed)
    start = np.asarray(initial_states(episode), dtype=np.float64)
    return env.reset(seed=reset_seed, options={"initial_state": start})


def _timed_step(env: gym.Env, action: Any) -> tuple[float, dict[str, Any], bool, bool, Any]:
    start = time.perf_counter()
    obs, _, terminated, truncated, info = env.step(action)
    return time.perf_counter() - start, info, bool(terminated), bool(truncated), obs


def resolve_goal_radius(env: gym.Env, goal_radius: float | None) -> float:
    """``goal_radius`` if given, else the env's task profile's.

    Raises:
        ValueError: not finite and positive, or ``None`` for an env without a profile.
    """
    if goal_radius is None:
        profile = profile_for(env)
        if profile is None:
            raise ValueError("this env has no registered task profile: pass goal_radius (in m) explicitly")
        goal_radius = profile.goal_radius
    if not (math.isfinite(goal_radius) and goal_radius > 0):
        raise ValueError(f"goal_radius must be finite and > 0, got {goal_radius!r}")
    return float(goal_radius)


def run_episode(
    agent: Agent,
    env: gym.Env,
    episode: int,
    seed: int,
    goal_radius: float | None = None,
    record_trajectory: bool = False,
    initial_states: InitialStates | None = None,
) -> EpisodeRecord:
    """Run one episode from :func:`episode_seed` ``(seed, episode)`` and measure it.

    The env must expose its task model as ``env.unwrapped.task`` (for the terminal
    cost) and put ``state``, ``safety_margin``, ``distance_to_goal`` and
    ``step_cost`` in ``info``. ``goal_radius`` defaults to the env's task profile's;
    ``initial_states`` as in :func:`evaluate`.
    """
    goal_radius = resolve_goal_radius(env, goal_radius)
    reset_seed = episode_seed(seed, episode)
    obs, info = _reset(env, reset_seed, episode, initial_states)
    agent.reset(seed=reset_seed)
    rec = _Recorder(env.unwrapped.task, episode, reset_seed, info, goal_radius, record_trajectory)  # type: ignore[attr-defined]
    while not rec.done:
        start = time.perf_counter()
        action = agent.act(obs, info)
        elapsed = time.perf_counter() - start
        status = _row(_statuses(agent), 0)
        step_time, info, terminated, truncated, obs = _timed_step(env, action)
        rec.step(elapsed, step_time, info, terminated, truncated, status)
    return rec.record()


def open_run(
    env: gym.Env | VectorEnv,
    agent: object,
    n_episodes: int,
    seed: int,
    goal_radius: float,
    jsonl_path: str | Path | RecordsFile | None,
    initial_states: InitialStates | None,
) -> tuple[Path | None, dict[int, EpisodeRecord]]:
    """Validate a run and read back the episodes a previous run of it already finished.

    The resume check compares each finished episode's start with the env's: a single env is
    reset once per episode, a vector env ``num_envs`` episodes at a time (:func:`_vector_starts`).
    """
    check_count("n_episodes", n_episodes, 1)
    if not hasattr(env.unwrapped, "task"):
        raise ValueError("evaluate needs an env whose unwrapped env exposes its task model as .task")
    if jsonl_path is None:
        return None, {}
    meta = {"agent": describe(agent), "env": describe(env), "goal_radius": repr(goal_radius)}
    if isinstance(env, VectorEnv):
        finished = sorted(i for i in load_records(RecordsFile.of(jsonl_path).path) if i < n_episodes)
        start_of: Callable[[int], np.ndarray] = _vector_starts(env, finished, seed, initial_states).__getitem__
    else:

        def start_of(i: int) -> np.ndarray:
            return _true_state(_reset(env, episode_seed(seed, i), i, initial_states)[1])

    return open_records(jsonl_path, meta, n_episodes, lambda i: episode_seed(seed, i), start_of)


def _progress(todo: list[int], progress: Progress) -> Iterable[int]:
    if progress is True:
        from tqdm.auto import tqdm

        return tqdm(todo, desc="episodes", leave=False)
    return progress(todo) if callable(progress) else todo


def evaluate(
    agent: Agent,
    env: gym.Env,
    n_episodes: int,
    seed: int = 0,
    *,
    goal_radius: float | None = None,
    record_trajectory: bool = False,
    jsonl_path: str | Path | RecordsFile | None = None,
    progress: Progress = False,
    initial_states: InitialStates | None = None,
) -> EvaluationResult:
    """Evaluate ``agent`` on ``env`` for ``n_episodes`` episodes, one after the other.

    Args:
        agent: Any :class:`~agents.Agent`.
        env: A SafeNav env (or any env with ``unwrapped.task`` and SafeNav's info
            keys), filtered or not. For the paper's metrics make it with
            ``terminate_on_collision=False`` so unsafe episodes run to the end.
        n_episodes: Number of episodes, ``>= 1``.
        seed: Run seed; episode ``i`` starts from :func:`episode_seed` ``(seed, i)``.
        goal_radius: Distance to the goal that counts as reached, in m; default the
            env's task profile's.
        record_trajectory: Keep every episode's visited states.
        jsonl_path: If given, every finished episode is appended to this JSON
            Lines file at once; episodes already in it are not run again (lines that are
            not valid records are dropped with a ``RecordsWarning`` and run again). A
            :class:`~agents.harness.records.RecordsFile` adds the run's identity (method,
            task) to its sidecar, or adopts a file without one.
        progress: True for a tqdm progress bar, or a callable wrapping the
            iterable of episode indices.
        initial_states: ``episode index -> start state (nx,)``; episode ``i`` then
            starts from ``reset(seed=episode_seed(seed, i), options={"initial_state":
            initial_states(i)})`` (the env validates it), everything else as without it
            (the same agent seed; the record's ``start`` is that state). ``None``: the
            env's own start distribution.

    Returns:
        The records of episodes ``0 .. n_episodes - 1`` in order.

    Raises:
        ValueError: a bad count or goal radius, an env without a task model.
        RecordsMismatchError: ``jsonl_path`` holds episodes of another run, or records without a
            sidecar (unless adopted).
        RecordsError: ``jsonl_path``'s sidecar is unreadable (unless adopted).
    """
    radius = resolve_goal_radius(env, goal_radius)
    path, done = open_run(env, agent, n_episodes, seed, radius, jsonl_path, initial_states)
    for i in _progress([i for i in range(n_episodes) if i not in done], progress):
        done[i] = run_episode(agent, env, i, seed, radius, record_trajectory, initial_states)
        if path is not None:
            append_record(path, done[i])
    return EvaluationResult([done[i] for i in range(n_episodes)])


@runtime_checkable
class BatchPlanner(Protocol):
    """A planner that solves independent problems for a batch of states at once (GMPC, MPPI, nominal agents)."""

    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        """Forget warm starts; a sequence of seeds gives problem ``b`` of the next batch its own generator."""
        ...

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        """First inputs ``(B, nu)`` for states ``(B, nx)``, warm-started from the previous call."""
        ...


def evaluate_batched(
    planner: BatchPlanner,
    make_env: Callable[[], gym.Env],
    n_episodes: int,
    seed: int = 0,
    *,
    batch_size: int = 100,
    goal_radius: float | None = None,
    record_trajectory: bool = False,
    jsonl_path: str | Path | RecordsFile | None = None,
    progress: Progress = False,
    initial_states: InitialStates | None = None,
) -> EvaluationResult:
    """:func:`evaluate` with up to ``batch_size`` episodes stepped in lockstep and planned in one call.

    Each episode gets its own env from ``make_env`` (filtered or not) and the
    same start as in :func:`evaluate`; the planner is reset with one seed per
    episode of the batch (``episode_seed(seed, i)``, so a sampling planner draws
    episode ``i``'s noise from episode ``i``'s own generator) and solves all of
    them in one batched ``plan``. An episode that ends early keeps its last
    state in the batch (its input is ignored), so the batch, and with it every
    warm start, keeps its shape. ``agent_times`` hold the batched solve's wall
    time divided by the batch size (the amortised cost per episode step). The
    records equal those of :func:`evaluate` to solver rounding, whatever
    ``batch_size``.

    Args:
        planner: A :class:`BatchPlanner`.
        make_env: Builds one env; called ``min(batch_size, episodes to run)`` times.
        n_episodes: Number of episodes, ``>= 1``.
        seed: Run seed, as in :func:`evaluate`.
        batch_size: Episodes per batch, ``>= 1``.
        goal_radius: As in :func:`evaluate`.
        record_trajectory: Keep every episode's visited states.
        jsonl_path: JSON Lines file, as in :func:`evaluate` (resumable).
        progress: True for a tqdm bar over batches, or a callable wrapping the batch start indices.
        initial_states: Per-episode starts, as in :func:`evaluate`.
    """
    check_count("batch_size", batch_size, 1)
    first = make_env()
    radius = resolve_goal_radius(first, goal_radius)
    path, done = open_run(first, planner, n_episodes, seed, radius, jsonl_path, initial_states)
    todo = [i for i in range(n_episodes) if i not in done]
    envs = [first] + [make_env() for _ in range(min(batch_size, len(todo)) - 1)]
    chunks = [todo[k : k + batch_size] for k in range(0, len(todo), batch_size)]
    for k in _progress(list(range(len(chunks))), progress):
        chunk = chunks[k]
        seeds = [episode_seed(seed, i) for i in chunk]
        planner.reset(seed=seeds)
        recorders, infos = [], []
        for env, i, reset_seed in zip(envs, chunk, seeds, strict=False):
            _, info = _reset(env, reset_seed, i, initial_states)
            infos.append(info)
            task = env.unwrapped.task  # type: ignore[attr-defined]
            recorders.append(_Recorder(task, i, reset_seed, info, radius, record_trajectory))
        while not all(r.done for r in recorders):
            x = torch.as_tensor(np.stack([info["state"] for info in infos]))
            start = time.perf_counter()
            actions = planner.plan(x).numpy()
            elapsed = (time.perf_counter() - start) / len(chunk)
            statuses = _statuses(planner)
            for j, (env, rec) in enumerate(zip(envs, recorders, strict=False)):
                if rec.done:
                    continue
                step_time, infos[j], terminated, truncated, _ = _timed_step(env, actions[j])
                rec.step(elapsed, step_time, infos[j], terminated, truncated, _row(statuses, j))
        for rec in recorders:
            done[rec.episode] = rec.record()
            if path is not None:
                append_record(path, done[rec.episode])
    return EvaluationResult([done[i] for i in range(n_episodes)])


def evaluate_vector(
    planner: BatchPlanner,
    env: VectorEnv,
    n_episodes: int,
    seed: int = 0,
    *,
    goal_radius: float | None = None,
    record_trajectory: bool = False,
    jsonl_path: str | Path | RecordsFile | None = None,
    progress: Progress = False,
    initial_states: InitialStates | None = None,
) -> EvaluationResult:
    """:func:`evaluate_batched` on a vector env: ``env.num_envs`` episodes per chunk, one ``env.step`` each step.

    Chunk ``c`` resets the vector env with one seed per env, ``episode_seed(seed, i)`` of
    its episodes ``i`` (a SafeNav vector env seeded so starts env ``j`` exactly where a
    single env seeded alike starts), with ``options={"initial_state": (N, nx)}`` when
    ``initial_states`` is given, resets the planner with the same seeds and plans all
    ``N`` states in one call; the last chunk is padded with copies of its last episode,
    whose rows are stepped but not recorded. An episode that ends before the others is
    no longer recorded (its env autoresets; its later rows are ignored), so each record
    is that of :func:`evaluate` (to the batched filter's rounding), whatever ``num_envs``.
    ``agent_times``, ``step_times`` and ``filter_times`` hold the batched calls' wall
    times (the plan, the vector step, the filter's ``info["cbf_solve_time"]``) divided by
    the chunk's episodes: the amortised cost per episode step.

    Args:
        planner: A :class:`BatchPlanner` (GMPC, MPPI, a nominal controller).
        env: A vector env whose unwrapped env exposes ``.task`` and puts SafeNav's info
            keys (``state``, ``safety_margin``, ``distance_to_goal``, ``step_cost``) in its
            info arrays, filtered or not (``wrappers.VectorCBFSafetyFilter``), in the
            ``NEXT_STEP`` or ``SAME_STEP`` autoreset mode. Make it with
            ``terminate_on_collision=False`` for the paper's metrics.
        n_episodes: Number of episodes, ``>= 1``.
        seed: Run seed, as in :func:`evaluate`.
        goal_radius: As in :func:`evaluate`; default the task profile's.
        record_trajectory: Keep every episode's visited states.
        jsonl_path: JSON Lines file, as in :func:`evaluate` (resumable; a file written by
            the single-env loops is another run: its ``env`` description differs).
        progress: True for a tqdm bar over chunks, or a callable wrapping the chunk indices.
        initial_states: Per-episode starts, as in :func:`evaluate`.

    Raises:
        ValueError: a bad count or goal radius, an env without a task model, the
            ``DISABLED`` autoreset mode.
        RecordsMismatchError: ``jsonl_path`` holds episodes of another run.
    """
    check_count("n_episodes", n_episodes, 1)
    task = getattr(env.unwrapped, "task", None)
    if task is None:
        raise ValueError("evaluate_vector needs a vector env whose unwrapped env exposes its task model as .task")
    mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
    if mode == AutoresetMode.DISABLED:
        raise ValueError(
            "evaluate_vector steps ended envs on to the chunk's end, which autoreset_mode DISABLED refuses: "
            "make the env with autoreset_mode NEXT_STEP or SAME_STEP"
        )
    radius = resolve_goal_radius(env, goal_radius)  # type: ignore[arg-type]
    n = env.num_envs
    path, done = open_run(env, planner, n_episodes, seed, radius, jsonl_path, initial_states)
    todo = [i for i in range(n_episodes) if i not in done]
    chunks = [todo[k : k + n] for k in range(0, len(todo), n)]
    for k in _progress(list(range(len(chunks))), progress):
        chunk = chunks[k]
        rows = chunk + [chunk[-1]] * (n - len(chunk))
        seeds = [episode_seed(seed, i) for i in rows]
        _, infos = _vector_reset(env, rows, seeds, initial_states)
        planner.reset(seed=seeds)
        recorders = [
            _Recorder(task, i, s, row, radius, record_trajectory)
            for i, s, row in zip(chunk, seeds, info_rows(infos, n, skip=FINAL_KEYS), strict=False)
        ]
        while not all(r.done for r in recorders):
            x = torch.as_tensor(np.asarray(infos["state"], dtype=np.float64))
            start = time.perf_counter()
            actions = planner.plan(x).numpy()
            elapsed = (time.perf_counter() - start) / len(chunk)
            statuses = _statuses(planner)
            start = time.perf_counter()
            _, _, terminated, truncated, infos = env.step(actions)
            step_time = (time.perf_counter() - start) / len(chunk)
            step_infos = info_rows(infos, n, skip=FINAL_KEYS)
            # SAME_STEP: an env that ended this step reports its last step in final_info.
            finals = info_rows(infos["final_info"], n) if "final_info" in infos else None
            for j, rec in enumerate(recorders):
                if rec.done:
                    continue
                ended = finals is not None and bool(infos["_final_info"][j])
                info = finals[j] if ended and finals is not None else step_infos[j]
                if "cbf_solve_time" in info:  # the step's one batched call, amortised like the times above
                    info["cbf_solve_time"] = float(info["cbf_solve_time"]) / len(chunk)
                rec.step(elapsed, step_time, info, bool(terminated[j]), bool(truncated[j]), _row(statuses, j))
        for rec in recorders:
            done[rec.episode] = rec.record()
            if path is not None:
                append_record(path, done[rec.episode])
    return EvaluationResult([done[i] for i in range(n_episodes)])


def _vector_reset(
    env: VectorEnv, episodes: list[int], seeds: list[int], initial_states: InitialStates | None
) -> tuple[Any, dict[str, Any]]:
    """Reset every env of ``env``, env ``j`` with ``seeds[j]`` (and ``initial_states(episodes[j])``)."""
    # Gymnasium's stub says int, but vector envs take one seed per env (SyncVectorEnv and SafeNav's).
    per_env: Any = seeds
    if initial_states is None:
        return env.reset(seed=per_env)
    starts = np.stack([np.asarray(initial_states(i), dtype=np.float64) for i in episodes])
    return env.reset(seed=per_env, options={"initial_state": starts})


def _vector_starts(
    env: VectorEnv, episodes: list[int], seed: int, initial_states: InitialStates | None
) -> dict[int, np.ndarray]:
    """The start state of each of ``episodes`` on ``env``, ``num_envs`` resets at a time (the resume check)."""
    out: dict[int, np.ndarray] = {}
    n = env.num_envs
    for k in range(0, len(episodes), n):
        chunk = episodes[k : k + n]
        rows = chunk + [chunk[-1]] * (n - len(chunk))
        _, infos = _vector_reset(env, rows, [episode_seed(seed, i) for i in rows], initial_states)
        for j, i in enumerate(chunk):
            out[i] = _true_state(infos, j)
    return out
