"""The episode core: the one evaluation loop for every agent, env, script and the CLI.

Per episode it measures, on the environment's own clock: the cumulative cost
(the env's own ``info["step_cost"]`` of the inputs it applied, plus the task's
terminal cost), whether the trajectory stayed safe, whether it reached the
goal, the minimum safety margin, the length, the agent's wall time per
``act``, the wall time per ``env.step`` and, when the env is wrapped in the
CBF filter, the filter's solve time, interventions, QP infeasibilities,
fallbacks by kind and the change it made to the nominal action (its sum and largest
step, read from ``info``), and, for an agent that reports one (:class:`agents.base.ReportsStatus`,
the IPOPT agent), how often each solver status occurred.

Episode ``i`` of a run with seed ``s`` resets the env and the agent with
:func:`~agents.harness.records.episode_seed` ``(s, i)``, so every method sees
the same starts (or, with ``initial_states``, from the states it gives, after
the same seeded reset). :func:`evaluate` is the one loop: on a single env it steps one
episode at a time through ``agent.act``; on a ``gymnasium.vector.VectorEnv``
(``gym.make_vec``) or an env factory it steps a chunk of episodes in lockstep and plans
them in one batched ``plan`` call, seeding the planner per episode so that its records do
not depend on the chunk size. Its options are one :class:`RunOptions`. Records stream to a
JSON Lines file (:mod:`agents.harness.records`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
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
    "Progress",
    "RunOptions",
    "StepObserver",
    "evaluate",
    "evaluate_batched",
    "evaluate_vector",
    "in_action_dtype",
    "open_run",
    "resolve_goal_radius",
    "run_episode",
]

Progress = bool | Callable[[Iterable[int]], Iterable[int]]
#: ``(episode, info, action)``: called with an episode's reset info (``action`` ``None``), then with each of its
#: steps' infos and the input that step gave the env (as :func:`in_action_dtype` made it), in order.
StepObserver = Callable[[int, Mapping[str, Any], Any], None]
#: ``episode index -> start state (nx,)``: per-episode starts, each given to the env as
#: ``reset(seed=episode_seed(seed, i), options={"initial_state": ...})`` (the seeded reset is kept).
InitialStates = Callable[[int], np.ndarray]


def in_action_dtype(space: gym.Space, action: Any) -> Any:
    """``action`` in ``space``'s dtype when ``space`` is a ``Box`` (else ``action`` itself): what the loop steps.

    Every input the loop gives an env is cast to its action space's dtype (float32 for the
    package's envs), so that a planner's float64 plan reaches the plant as a policy's float32
    action or a safety filter's output does. A filtered and an unfiltered run of one agent then
    apply the same input wherever the filter leaves the nominal alone (before, the filter's
    float32 rounding alone parted them by ~1e-9 at the first step; DECISIONS#action-dtype).
    The one exception is an input on a bound the dtype cannot hold (the quadrotor's thrust limit
    ``2 m g = 19.62`` N): unfiltered, the env clips ``float32(19.62)`` back to the bound; the filter
    sends the float32 value just inside it, the input it certified whatever the plant does with one
    outside its box, one float32 step (2e-6 N) lower.

    Only real numbers (ints, floats) are cast: anything else (``None``, booleans, complex
    numbers, strings, ragged lists) reaches the env as the agent gave it, so that the env's own
    check names it instead of a cast turning it into a number (``None`` into NaN, ``True`` into 1);
    and only into a floating dtype (an integer ``Box`` gets the input as given, not truncated). A
    finite input beyond the dtype's range (``1e39`` for float32) is kept as given too, for the env
    to clip, never made ``inf``.
    """
    if not isinstance(space, gym.spaces.Box) or action is None or not np.issubdtype(space.dtype, np.floating):
        return action
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError):
        return action
    if raw.dtype == space.dtype:
        return raw
    if raw.dtype.kind not in "iuf":
        return action
    cast = raw.astype(space.dtype)
    return cast if np.array_equal(np.isfinite(cast), np.isfinite(raw)) else action


def _true_state(info: Mapping[str, Any], row: int | None = None) -> np.ndarray:
    """The true state of an info dict (``true_state`` where the env perturbs what it reports, else ``state``).

    With observation noise ``info["state"]`` is what the agent and the filter see; records,
    costs and the resume check use the state the vehicle is in. ``row``: of a vector env's info arrays.
    """
    value = info["true_state"] if "true_state" in info else info["state"]
    return np.asarray(value if row is None else value[row], dtype=np.float64)


class _Recorder:
    """Accumulates one episode's measurements, one :meth:`step` per control step."""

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
        self.action_change = self.correction_max = 0.0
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
                correction = float(np.linalg.norm(applied - nominal))
                self.action_change += correction
                self.correction_max = max(self.correction_max, correction)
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
            correction_max=self.correction_max,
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


@dataclass(frozen=True)
class RunOptions:
    """How :func:`evaluate` runs and records episodes; every field has the default of a plain run.

    Attributes:
        goal_radius: Distance to the goal that counts as reached, in m; ``None``: the env's
            task profile's.
        record_trajectory: Keep every episode's visited states in its record.
        jsonl_path: If given, every finished episode is appended to this JSON Lines file at
            once; episodes already in it are not run again (lines that are not valid records
            are dropped with a ``RecordsWarning`` and run again). A
            :class:`~agents.harness.records.RecordsFile` adds the run's identity (method, task)
            to its sidecar, or adopts a file without one.
        progress: True for a tqdm progress bar over the run's chunks of episodes (one episode
            each on a single env), or a callable wrapping the iterable of chunk indices.
        initial_states: ``episode index -> start state (nx,)``; episode ``i`` then starts from
            ``reset(seed=episode_seed(seed, i), options={"initial_state": initial_states(i)})``
            (the env validates it), everything else as without it (the same agent seed; the
            record's ``start`` is that state). ``None``: the env's own start distribution.
        offer_plans: Offer a planner's plan (``agent.last_plan``, ``(B, H, nu)``) to each env's safety
            filter before every step (``CBFSafetyFilter.offer_plan``: gatekeeper-style, the plan
            then the backup lets the action through unchanged; a vector env's
            ``VectorCBFSafetyFilter.offer_plans``, every row at once); ``False``: the single-step
            filter only.
        batch_size: Episodes per chunk when ``env`` is an env factory (``>= 1``); a single env
            runs one episode at a time, a vector env ``num_envs``.
        observer: A :data:`StepObserver` called with ``(episode, info, None)`` for each episode's
            reset info and then ``(episode, info, action)`` for each of its steps (the info the
            step returned and the input it was given; per row on a vector env), in order, on
            every path; what it keeps is the caller's (the animation's per-step filter flags,
            :mod:`agents.harness.animation`; the stress suite's replay,
            :func:`agents.harness.stress.replay`). Episodes resumed from ``jsonl_path`` are not
            run, so not observed. ``None``: nothing is called.
    """

    goal_radius: float | None = None
    record_trajectory: bool = False
    jsonl_path: str | Path | RecordsFile | None = None
    progress: Progress = False
    initial_states: InitialStates | None = None
    batch_size: int = 100
    offer_plans: bool = True
    observer: StepObserver | None = None


@runtime_checkable
class BatchPlanner(Protocol):
    """A planner that solves independent problems for a batch of states at once (GMPC, MPPI, stress controllers)."""

    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        """Forget warm starts; a sequence of seeds gives problem ``b`` of the next batch its own generator."""
        ...

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        """First inputs ``(B, nu)`` for states ``(B, nx)``, warm-started from the previous call."""
        ...


#: What one row of a chunk returned from its step: (step time in s, info, terminated, truncated, the input given).
_Step = tuple[float, dict[str, Any], bool, bool, Any]


class _Envs:
    """The rows of a run on single envs: one env per episode of a chunk (one env: a sequential run)."""

    def __init__(self, envs: list[gym.Env]) -> None:
        self.envs = envs
        self.width = len(envs)
        self.obs: list[Any] = []
        self.infos: list[dict[str, Any]] = []

    def reset(self, chunk: list[int], seeds: list[int], initial_states: InitialStates | None) -> list[int]:
        """Reset env ``j`` for episode ``chunk[j]``; the seeds the planner is reset with."""
        pairs = [_reset(env, s, i, initial_states) for env, i, s in zip(self.envs, chunk, seeds, strict=False)]
        self.obs, self.infos = [p[0] for p in pairs], [p[1] for p in pairs]
        return seeds

    def states(self) -> torch.Tensor:
        return torch.as_tensor(np.stack([info["state"] for info in self.infos]))

    def step(self, actions: Any, live: list[bool]) -> list[_Step | None]:
        """Step the live rows (an ended row keeps its last state in the batch; its input is ignored)."""
        out: list[_Step | None] = []
        for j, alive in enumerate(live):
            if not alive:
                out.append(None)
                continue
            action = in_action_dtype(self.envs[j].action_space, actions[j])
            start = time.perf_counter()
            self.obs[j], _, terminated, truncated, self.infos[j] = self.envs[j].step(action)
            out.append((time.perf_counter() - start, self.infos[j], bool(terminated), bool(truncated), action))
        return out


class _Vector:
    """The rows of a run on a vector env: ``num_envs`` episodes per chunk, one ``env.step`` per control step."""

    def __init__(self, env: VectorEnv) -> None:
        mode = env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP)
        if mode == AutoresetMode.DISABLED:
            raise ValueError(
                "evaluate steps a vector env's ended envs on to the chunk's end, which autoreset_mode DISABLED "
                "refuses: make the env with autoreset_mode NEXT_STEP or SAME_STEP"
            )
        self.env = env
        self.width = env.num_envs
        self.infos: dict[str, Any] = {}
        self.live = 1

    def reset(self, chunk: list[int], seeds: list[int], initial_states: InitialStates | None) -> list[int]:
        """Reset every env, the chunk padded to ``num_envs`` with its last episode (rows stepped, not recorded)."""
        rows = chunk + [chunk[-1]] * (self.width - len(chunk))
        padded = seeds + [seeds[-1]] * (self.width - len(chunk))
        _, self.infos = _vector_reset(self.env, rows, padded, initial_states)
        self.live = len(chunk)
        return padded

    def first_infos(self) -> list[dict[str, Any]]:
        return info_rows(self.infos, self.width, skip=FINAL_KEYS)

    def states(self) -> torch.Tensor:
        return torch.as_tensor(np.asarray(self.infos["state"], dtype=np.float64))

    def step(self, actions: Any, live: list[bool]) -> list[_Step | None]:
        """One vector step; an ended episode's env autoresets and its later rows are ignored."""
        actions = in_action_dtype(self.env.action_space, actions)
        start = time.perf_counter()
        _, _, terminated, truncated, self.infos = self.env.step(actions)
        step_time = (time.perf_counter() - start) / self.live
        rows = info_rows(self.infos, self.width, skip=FINAL_KEYS)
        # SAME_STEP: an env that ended this step reports its last step in final_info.
        finals = info_rows(self.infos["final_info"], self.width) if "final_info" in self.infos else None
        out: list[_Step | None] = []
        for j, alive in enumerate(live):
            if not alive:
                out.append(None)
                continue
            ended = finals is not None and bool(self.infos["_final_info"][j])
            info = finals[j] if ended and finals is not None else rows[j]
            if "cbf_solve_time" in info:  # the step's one batched call, amortised like the step time
                info["cbf_solve_time"] = float(info["cbf_solve_time"]) / self.live
            out.append((step_time, info, bool(terminated[j]), bool(truncated[j]), actions[j]))
        return out


def _run_chunk(
    agent: Any, rows: _Envs | _Vector, chunk: list[int], seed: int, radius: float, options: RunOptions, act: bool
) -> list[EpisodeRecord]:
    """Run the episodes ``chunk`` in lockstep on ``rows`` and return their records.

    ``act``: one episode on one env, decided by ``agent.act(obs, info)``; otherwise every row by
    one ``agent.plan(states)`` (the wall time divided by the chunk's episodes).
    """
    seeds = [episode_seed(seed, i) for i in chunk]
    planner_seeds = rows.reset(chunk, seeds, options.initial_states)
    agent.reset(seed=seeds[0] if act else planner_seeds)
    first = rows.infos if isinstance(rows, _Envs) else rows.first_infos()
    task = _task(rows)
    recorders = [
        _Recorder(task, i, s, info, radius, options.record_trajectory)
        for i, s, info in zip(chunk, seeds, first, strict=False)
    ]
    observe = options.observer
    if observe is not None:
        for i, info in zip(chunk, first, strict=False):
            observe(i, info, None)
    while not all(r.done for r in recorders):
        start = time.perf_counter()
        if act:
            assert isinstance(rows, _Envs)
            actions: Any = [agent.act(rows.obs[0], rows.infos[0])]
        else:
            actions = agent.plan(rows.states()).numpy()
        elapsed = (time.perf_counter() - start) / len(chunk)
        if options.offer_plans:
            _offer_plans(agent, rows.envs if isinstance(rows, _Envs) else rows.env)
        statuses = _statuses(agent)
        steps = rows.step(actions, [not r.done for r in recorders] + [False] * (rows.width - len(chunk)))
        for j, rec in enumerate(recorders):
            step = steps[j]
            if step is not None:
                rec.step(elapsed, step[0], step[1], step[2], step[3], _row(statuses, j))
                if observe is not None:
                    observe(rec.episode, step[1], step[4])
    return [rec.record() for rec in recorders]


def _offer_plans(agent: Any, envs: Sequence[gym.Env] | VectorEnv) -> None:
    """Hand the agent's latest plans ``(B, H, nu)`` to the safety filters that take plans, where both exist.

    Single envs: row ``j`` to env ``j``'s ``offer_plan``; a vector env: all rows to its ``offer_plans``.
    """
    plan = getattr(agent, "last_plan", None)
    if plan is None:
        return
    plans = plan.detach().cpu().numpy() if isinstance(plan, torch.Tensor) else np.asarray(plan)
    if plans.ndim != 3:
        return
    if isinstance(envs, VectorEnv):
        layer: Any = envs
        while layer is not None and not callable(getattr(type(layer), "offer_plans", None)):
            layer = getattr(layer, "env", None)  # vector wrappers keep the wrapped env in .env
        if layer is not None and plans.shape[0] == envs.num_envs:
            layer.offer_plans(plans)
        return
    for j, env in enumerate(envs[: plans.shape[0]]):
        try:
            offer = env.get_wrapper_attr("offer_plan")
        except AttributeError:
            return  # no filter that takes plans (the same for every env of the run)
        offer(plans[j])


def _task(rows: _Envs | _Vector) -> Any:
    env: Any = rows.envs[0] if isinstance(rows, _Envs) else rows.env
    return env.unwrapped.task


def run_episode(
    agent: Agent,
    env: gym.Env,
    episode: int,
    seed: int,
    goal_radius: float | None = None,
    record_trajectory: bool = False,
    initial_states: InitialStates | None = None,
    observer: StepObserver | None = None,
) -> EpisodeRecord:
    """Run one episode from :func:`episode_seed` ``(seed, episode)`` and measure it (:func:`evaluate`'s step).

    The env must expose its task model as ``env.unwrapped.task`` (for the terminal
    cost) and put ``state``, ``safety_margin``, ``distance_to_goal`` and
    ``step_cost`` in ``info``. ``goal_radius`` defaults to the env's task profile's;
    ``initial_states`` and ``observer`` as in :class:`RunOptions`; a planner's plans
    are offered to the env's filter (``RunOptions.offer_plans``).
    """
    options = RunOptions(goal_radius, record_trajectory, initial_states=initial_states, observer=observer)
    return _run_chunk(agent, _Envs([env]), [episode], seed, resolve_goal_radius(env, goal_radius), options, True)[0]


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
    agent: Agent | BatchPlanner,
    env: gym.Env | VectorEnv | Callable[[], gym.Env],
    n_episodes: int,
    seed: int = 0,
    options: RunOptions | None = None,
    **fields: Any,
) -> EvaluationResult:
    """Evaluate ``agent`` on ``env`` for ``n_episodes`` episodes: the one episode loop.

    Three ways to step the same episodes, with the same records (to the batched solvers'
    rounding), whatever the chunk size:

    * ``env`` a single env: one episode after the other, each input from
      ``agent.act(obs, info)`` (any :class:`~agents.Agent`: planners, policies, humans).
    * ``env`` a ``gymnasium.vector.VectorEnv`` (``gym.make_vec``): ``num_envs`` episodes per
      chunk, one vector step per control step, the inputs of all from one
      ``agent.plan(states)`` (a :class:`BatchPlanner`; the last chunk is padded with copies of
      its last episode, stepped but not recorded). Chunk episodes that end before the others
      are no longer recorded (their env autoresets). ``NEXT_STEP`` or ``SAME_STEP``
      autoreset mode.
    * ``env`` an env factory (a callable returning one env): up to ``options.batch_size``
      episodes per chunk, each on its own env, planned in one ``plan`` call; an episode that
      ends early keeps its last state in the batch (its input ignored), so every warm start
      keeps its shape.

    A planner is reset with one seed per row of the chunk (``episode_seed(seed, i)``), so a
    sampling planner draws episode ``i``'s noise from episode ``i``'s own generator; chunked
    ``agent_times``, ``step_times`` and ``filter_times`` are the batched calls' wall times
    divided by the chunk's episodes (the amortised cost per episode step).

    Args:
        agent: An :class:`~agents.Agent` (single env) or a :class:`BatchPlanner` (vector env,
            env factory).
        env: A SafeNav env (or any env with ``unwrapped.task`` and SafeNav's info keys:
            ``state``, ``safety_margin``, ``distance_to_goal``, ``step_cost``), filtered or
            not, a vector env of them, or an env factory. For the paper's metrics make it
            with ``terminate_on_collision=False`` so unsafe episodes run to the end.
        n_episodes: Number of episodes, ``>= 1``.
        seed: Run seed; episode ``i`` starts from :func:`episode_seed` ``(seed, i)``.
        options: A :class:`RunOptions`; default ``RunOptions()``.
        **fields: :class:`RunOptions` fields replacing those of ``options``
            (``evaluate(agent, env, 3, jsonl_path="run.jsonl")``).

    Returns:
        The records of episodes ``0 .. n_episodes - 1`` in order.

    Raises:
        TypeError: a keyword that is not a :class:`RunOptions` field; an agent without
            ``plan`` for a vector env or an env factory.
        ValueError: a bad count or goal radius, an env without a task model, a vector env
            in the ``DISABLED`` autoreset mode.
        RecordsMismatchError: ``jsonl_path`` holds episodes of another run, or records without a
            sidecar (unless adopted).
        RecordsError: ``jsonl_path``'s sidecar is unreadable (unless adopted).
    """
    options = replace(options or RunOptions(), **fields)
    act = isinstance(env, gym.Env)
    if not act and not isinstance(agent, BatchPlanner):
        raise TypeError(
            f"evaluate on a vector env or an env factory plans every row at once: {type(agent).__name__} "
            "has no plan(x) / reset(seed=[...]) (a BatchPlanner); run it on a single env"
        )
    vector = _Vector(env) if isinstance(env, VectorEnv) else None  # refuses the DISABLED mode up front
    if vector is not None:
        check_count("n_episodes", n_episodes, 1)
        if getattr(vector.env.unwrapped, "task", None) is None:
            raise ValueError("evaluate needs a vector env whose unwrapped env exposes its task model as .task")
        first: Any = env
    elif act:
        first = env
    else:
        check_count("batch_size", options.batch_size, 1)
        first = env()  # type: ignore[operator]
    radius = resolve_goal_radius(first, options.goal_radius)
    path, done = open_run(first, agent, n_episodes, seed, radius, options.jsonl_path, options.initial_states)
    todo = [i for i in range(n_episodes) if i not in done]
    if vector is not None:
        rows: _Envs | _Vector = vector
    elif act:
        rows = _Envs([first])
    else:  # one env per episode of a chunk: the first, and the rest the chunks need
        rows = _Envs([first] + [env() for _ in range(min(options.batch_size, len(todo)) - 1)])  # type: ignore[operator]
    chunks = [todo[k : k + rows.width] for k in range(0, len(todo), rows.width)]
    for k in _progress(list(range(len(chunks))), options.progress):
        for record in _run_chunk(agent, rows, chunks[k], seed, radius, options, act):
            done[record.episode] = record
            if path is not None:
                append_record(path, record)
    return EvaluationResult([done[i] for i in range(n_episodes)])


def evaluate_batched(
    planner: BatchPlanner, make_env: Callable[[], gym.Env], n_episodes: int, seed: int = 0, **fields: Any
) -> EvaluationResult:
    """Deprecated: :func:`evaluate` with the env factory ``make_env`` (kept one release)."""
    warnings.warn("evaluate_batched is deprecated: call evaluate(planner, make_env, ...)", DeprecationWarning, 2)
    return evaluate(planner, make_env, n_episodes, seed, **fields)


def evaluate_vector(
    planner: BatchPlanner, env: VectorEnv, n_episodes: int, seed: int = 0, **fields: Any
) -> EvaluationResult:
    """Deprecated: :func:`evaluate` on the vector env ``env`` (kept one release)."""
    warnings.warn("evaluate_vector is deprecated: call evaluate(planner, vector_env, ...)", DeprecationWarning, 2)
    return evaluate(planner, env, n_episodes, seed, **fields)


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
