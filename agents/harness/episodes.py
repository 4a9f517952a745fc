"""The one evaluation loop for every agent and every env.

Per episode it measures, on the environment's own clock: the cumulative cost
``sum_k r(x_k, u_k) dt + phi(x_K)`` (the env's ``info["step_cost"]`` plus the task model's ``phi``), whether
the trajectory stayed out of the failure set, whether it reached the goal, the
minimum safety margin, the length, the agent's wall time per ``act`` and,
when the env is wrapped in the CBF filter, the filter's solve time,
interventions and QP infeasibilities (read from ``info``).

Episode ``i`` of a run with seed ``s`` resets the env and the agent with
:func:`episode_seed` ``(s, i)``, so every method sees the same starts.
Records can be streamed to a JSON Lines file as each episode finishes; a run
pointed at an existing file resumes where it stopped.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
import torch

from agents.base import Agent

__all__ = [
    "BatchPlanner",
    "EpisodeRecord",
    "EvaluationResult",
    "RecordsMismatchError",
    "Summary",
    "episode_seed",
    "evaluate",
    "evaluate_batched",
    "load_records",
    "run_episode",
    "summarize",
]


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` in a run seeded with ``seed`` (independent streams)."""
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0])


@dataclass(frozen=True)
class EpisodeRecord:
    """What one episode measured.

    Attributes:
        episode: Index ``i`` within the run.
        seed: The reset seed, :func:`episode_seed` ``(run seed, i)``.
        cost: ``sum_k r(x_k, u_k) dt + phi(x_K)`` with the applied inputs.
        safe: True if no visited state (including the start) had ``l(x) <= 0``.
        goal_reached: True if the distance to the goal fell to ``goal_radius`` or below.
        min_margin: Minimum of ``l(x)`` over the visited states.
        length: Number of steps taken.
        terminated: True if the env terminated (e.g. on collision) rather than truncated.
        agent_times: Wall time of every ``act`` call in seconds.
        filter_times: The CBF filter's solve time per step (empty without a filter).
        interventions: Steps on which the filter changed the action.
        infeasible: Steps on which the filter's QP was infeasible (slack used).
        trajectory: The visited states ``(length + 1, nx)`` as lists, if recorded.
        start: The start state ``(nx,)``; a resumed run checks that the env still
            starts the episode there (``None`` in records of older versions).
    """

    episode: int
    seed: int
    cost: float
    safe: bool
    goal_reached: bool
    min_margin: float
    length: int
    terminated: bool
    agent_times: list[float]
    filter_times: list[float] = field(default_factory=list)
    interventions: int = 0
    infeasible: int = 0
    trajectory: list[list[float]] | None = None
    start: list[float] | None = None


@dataclass(frozen=True)
class Summary:
    """Aggregates over a run's episodes (the paper's Table I reads ``cost_safe``).

    Attributes:
        n_episodes: Number of episodes.
        safety_rate: Percentage of safe episodes.
        cost_safe: Mean cost over safe episodes (NaN if none was safe).
        cost_all: Mean cost over all episodes.
        goal_rate: Percentage of episodes that reached the goal.
        step_time_median: Median agent time per step in s.
        step_time_p95: 95th percentile agent time per step in s.
        filter_time_median: Median filter time per step in s (NaN without a filter).
        filter_time_p95: 95th percentile filter time per step in s (NaN without a filter).
        interventions: Total filter interventions.
        infeasible: Total infeasible filter QPs.
        min_margin: Smallest safety margin seen in any episode.
    """

    n_episodes: int
    safety_rate: float
    cost_safe: float
    cost_all: float
    goal_rate: float
    step_time_median: float
    step_time_p95: float
    filter_time_median: float
    filter_time_p95: float
    interventions: int
    infeasible: int
    min_margin: float


def _percentile(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else math.nan


def summarize(records: Sequence[EpisodeRecord]) -> Summary:
    """Aggregate episode records into a :class:`Summary`."""
    if not records:
        raise ValueError("summarize needs at least one episode record")
    safe_costs = [r.cost for r in records if r.safe]
    agent_times = [t for r in records for t in r.agent_times]
    filter_times = [t for r in records for t in r.filter_times]
    return Summary(
        n_episodes=len(records),
        safety_rate=100.0 * sum(r.safe for r in records) / len(records),
        cost_safe=float(np.mean(safe_costs)) if safe_costs else math.nan,
        cost_all=float(np.mean([r.cost for r in records])),
        goal_rate=100.0 * sum(r.goal_reached for r in records) / len(records),
        step_time_median=_percentile(agent_times, 50),
        step_time_p95=_percentile(agent_times, 95),
        filter_time_median=_percentile(filter_times, 50),
        filter_time_p95=_percentile(filter_times, 95),
        interventions=sum(r.interventions for r in records),
        infeasible=sum(r.infeasible for r in records),
        min_margin=min(r.min_margin for r in records),
    )


@dataclass
class EvaluationResult:
    """Per-episode records of one run, in episode order, and their summary."""

    records: list[EpisodeRecord]

    @property
    def summary(self) -> Summary:
        return summarize(self.records)


def load_records(path: Path) -> dict[int, EpisodeRecord]:
    """Finished episodes in ``path``; a torn last line (an interrupted write) is dropped."""
    done: dict[int, EpisodeRecord] = {}
    if not path.exists():
        return done
    for line in path.read_text().splitlines():
        try:
            record = EpisodeRecord(**json.loads(line))
        except (json.JSONDecodeError, TypeError):
            continue
        done.setdefault(record.episode, record)
    return done


def _rewrite_jsonl(path: Path, records: Iterable[EpisodeRecord]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text("".join(json.dumps(asdict(r)) + "\n" for r in records))
    os.replace(tmp, path)


def _append_jsonl(path: Path, record: EpisodeRecord) -> None:
    with path.open("a") as fh:
        fh.write(json.dumps(asdict(record)) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


class _Recorder:
    """Accumulates one episode's measurements; shared by the sequential and batched loops."""

    def __init__(
        self, task: Any, episode: int, seed: int, info: dict[str, Any], goal_radius: float, keep: bool
    ) -> None:
        self.task, self.episode, self.seed = task, episode, seed
        self.goal_radius, self.keep = goal_radius, keep
        self.states = [info["state"]]
        self.margins = [float(info["safety_margin"])]
        self.reached = float(info["distance_to_goal"]) <= goal_radius
        self.cost = 0.0
        self.agent_times: list[float] = []
        self.filter_times: list[float] = []
        self.interventions = self.infeasible = 0
        self.terminated = self.done = False

    def step(self, agent_time: float, info: dict[str, Any], terminated: bool, truncated: bool) -> None:
        self.agent_times.append(agent_time)
        # The env charges r(x_k, u_k) dt on the input it applied (filtered, clipped): one home for the cost.
        self.cost += float(info["step_cost"])
        if "cbf_solve_time" in info:
            self.filter_times.append(float(info["cbf_solve_time"]))
            self.interventions += bool(info["cbf_active"])
            self.infeasible += bool(info["cbf_infeasible"])
        self.states.append(info["state"])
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
            min_margin=min(self.margins),
            length=len(self.states) - 1,
            terminated=self.terminated,
            agent_times=self.agent_times,
            filter_times=self.filter_times,
            interventions=self.interventions,
            infeasible=self.infeasible,
            trajectory=[list(map(float, s)) for s in self.states] if self.keep else None,
            start=[float(v) for v in self.states[0]],
        )


def run_episode(
    agent: Agent,
    env: gym.Env,
    episode: int,
    seed: int,
    goal_radius: float = 0.1,
    record_trajectory: bool = False,
) -> EpisodeRecord:
    """Run one episode from :func:`episode_seed` ``(seed, episode)`` and measure it.

    The env must expose its task model as ``env.unwrapped.task`` (for the cost)
    and put ``state``, ``safety_margin``, ``distance_to_goal`` and ``step_cost`` in ``info``.
    """
    reset_seed = episode_seed(seed, episode)
    obs, info = env.reset(seed=reset_seed)
    agent.reset(seed=reset_seed)
    rec = _Recorder(env.unwrapped.task, episode, reset_seed, info, goal_radius, record_trajectory)  # type: ignore[attr-defined]
    while not rec.done:
        start = time.perf_counter()
        action = agent.act(obs, info)
        elapsed = time.perf_counter() - start
        obs, _, terminated, truncated, info = env.step(action)
        rec.step(elapsed, info, terminated, truncated)
    return rec.record()


def _prepare(
    env: gym.Env, agent: object, n_episodes: int, seed: int, goal_radius: float, jsonl_path: str | Path | None
) -> tuple[Path | None, dict[int, EpisodeRecord]]:
    """Validate the arguments and read back the episodes a previous run already finished.

    Resuming is refused (``ValueError``) when the finished episodes cannot belong
    to this run: another run seed, another agent, env or goal radius (recorded in
    the sidecar ``PATH.meta.json``), or a start state the env no longer produces
    (the start distribution changed). Records past ``n_episodes`` stay in the file.
    """
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int) or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    if not (math.isfinite(goal_radius) and goal_radius > 0):
        raise ValueError(f"goal_radius must be finite and > 0, got {goal_radius!r}")
    if not hasattr(env.unwrapped, "task"):
        raise ValueError("evaluate needs an env whose unwrapped env exposes its task model as .task")
    if jsonl_path is None:
        return None, {}
    path = Path(jsonl_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    records = load_records(path)
    _check_run(path, records, {"agent": _describe(agent), "env": _describe(env), "goal_radius": repr(goal_radius)})
    done = {i: r for i, r in records.items() if i < n_episodes}
    for i, r in done.items():
        _check_episode(path, env, seed, i, r)
    _rewrite_jsonl(path, (records[i] for i in sorted(records)))
    return path, done


def _describe(obj: object) -> str:
    """What identifies an agent or env for resuming: its type (wrapper chain), arguments and config."""
    if isinstance(obj, gym.Env):
        text = str(obj)
        spec = obj.spec
        if spec is not None:
            text += f" max_episode_steps={spec.max_episode_steps} kwargs={sorted(spec.kwargs.items())!r}"
    else:
        text = type(obj).__qualname__
        spec = getattr(obj, "spec", None)
        text += f" spec={spec!r}" if spec is not None else ""
    config = getattr(obj, "config", None)
    return text + (f" config={config!r}" if config is not None else "")


class RecordsMismatchError(ValueError):
    """A JSON Lines file to resume from holds episodes of another run (seed, agent, env or starts)."""


def _check_run(path: Path, records: dict[int, EpisodeRecord], meta: dict[str, str]) -> None:
    meta_path = path.with_name(path.name + ".meta.json")
    if records and meta_path.exists():
        old = json.loads(meta_path.read_text())
        changed = sorted(k for k in meta if old.get(k) != meta[k])
        if changed:
            detail = "; ".join(f"{k}: was {old.get(k)!r}, now {meta[k]!r}" for k in changed)
            raise RecordsMismatchError(
                f"{path} holds episodes of another run ({detail}); delete it or write to another path"
            )
    meta_path.write_text(json.dumps(meta, indent=1) + "\n")


def _check_episode(path: Path, env: gym.Env, seed: int, i: int, record: EpisodeRecord) -> None:
    expected = episode_seed(seed, i)
    if record.seed != expected:
        raise RecordsMismatchError(
            f"{path}: episode {i} was run with reset seed {record.seed}, this run (seed {seed}) uses "
            f"{expected}; delete the file or write to another path"
        )
    if record.start is None:
        return
    state = np.asarray(env.reset(seed=expected)[1]["state"], dtype=np.float64)
    if state.shape != (len(record.start),) or not np.array_equal(state, np.asarray(record.start)):
        raise RecordsMismatchError(
            f"{path}: episode {i} started from {record.start}, the env now starts it from {state.tolist()} "
            "(the env or its start distribution changed); delete the file or write to another path"
        )


def _progress(todo: list[int], progress: bool | Callable[[Iterable[int]], Iterable[int]]) -> Iterable[int]:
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
    goal_radius: float = 0.1,
    record_trajectory: bool = False,
    jsonl_path: str | Path | None = None,
    progress: bool | Callable[[Iterable[int]], Iterable[int]] = False,
) -> EvaluationResult:
    """Evaluate ``agent`` on ``env`` for ``n_episodes`` episodes.

    Args:
        agent: Any :class:`~agents.Agent`.
        env: A SafeNav env (or any env with ``unwrapped.task`` and SafeNav's info
            keys), filtered or not. For the paper's metrics make it with
            ``terminate_on_collision=False`` so unsafe episodes run to the end.
        n_episodes: Number of episodes, ``>= 1``.
        seed: Run seed; episode ``i`` starts from :func:`episode_seed` ``(seed, i)``.
        goal_radius: Distance to the goal that counts as reached, in m.
        record_trajectory: Keep every episode's visited states.
        jsonl_path: If given, every finished episode is appended to this JSON
            Lines file at once; episodes already in it are not run again.
        progress: True for a tqdm progress bar, or a callable wrapping the
            iterable of episode indices.

    Returns:
        The records of episodes ``0 .. n_episodes - 1`` in order.
    """
    path, done = _prepare(env, agent, n_episodes, seed, goal_radius, jsonl_path)
    todo = _progress([i for i in range(n_episodes) if i not in done], progress)
    for i in todo:
        record = run_episode(agent, env, i, seed, goal_radius, record_trajectory)
        done[i] = record
        if path is not None:
            _append_jsonl(path, record)
    return EvaluationResult([done[i] for i in range(n_episodes)])


@runtime_checkable
class BatchPlanner(Protocol):
    """A planner that solves independent problems for a batch of states at once (GMPC, MPPI)."""

    def reset(self, seed: int | None = None) -> None:
        """Forget warm starts; reseed samplers."""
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
    goal_radius: float = 0.1,
    record_trajectory: bool = False,
    jsonl_path: str | Path | None = None,
    progress: bool | Callable[[Iterable[int]], Iterable[int]] = False,
) -> EvaluationResult:
    """:func:`evaluate` with up to ``batch_size`` episodes stepped in lockstep and planned in one call.

    Each episode gets its own env from ``make_env`` (filtered or not) and the
    same start as in :func:`evaluate`; the planner solves all of them in one
    batched ``plan``. An episode that ends early keeps its last state in the
    batch (its input is ignored), so the batch, and with it every warm start,
    keeps its shape. ``agent_times`` hold the batched solve's wall time divided
    by the batch size (the amortised cost per episode step). For a planner
    whose batched solve equals its single solves (GMPC), the records equal
    those of :func:`evaluate` to solver tolerance.

    Args:
        planner: A :class:`BatchPlanner`.
        make_env: Builds one env; called ``min(batch_size, episodes to run)`` times.
        n_episodes: Number of episodes, ``>= 1``.
        seed: Run seed, as in :func:`evaluate`.
        batch_size: Episodes per batch, ``>= 1``.
        goal_radius: Distance to the goal that counts as reached, in m.
        record_trajectory: Keep every episode's visited states.
        jsonl_path: JSON Lines file, as in :func:`evaluate` (resumable).
        progress: True for a tqdm bar over batches, or a callable wrapping the batch start indices.
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    first = make_env()
    path, done = _prepare(first, planner, n_episodes, seed, goal_radius, jsonl_path)
    todo = [i for i in range(n_episodes) if i not in done]
    envs = [first] + [make_env() for _ in range(min(batch_size, len(todo)) - 1)]
    chunks = [todo[k : k + batch_size] for k in range(0, len(todo), batch_size)]
    for k in _progress(list(range(len(chunks))), progress):
        chunk = chunks[k]
        planner.reset(seed=episode_seed(seed, chunk[0]))
        recorders, infos = [], []
        for env, i in zip(envs, chunk, strict=False):
            _, info = env.reset(seed=episode_seed(seed, i))
            infos.append(info)
            task = env.unwrapped.task  # type: ignore[attr-defined]
            recorders.append(_Recorder(task, i, episode_seed(seed, i), info, goal_radius, record_trajectory))
        while not all(r.done for r in recorders):
            x = torch.as_tensor(np.stack([info["state"] for info in infos]))
            start = time.perf_counter()
            actions = planner.plan(x).numpy()
            elapsed = (time.perf_counter() - start) / len(chunk)
            for j, (env, rec) in enumerate(zip(envs, recorders, strict=False)):
                if rec.done:
                    continue
                _, _, terminated, truncated, infos[j] = env.step(actions[j])
                rec.step(elapsed, infos[j], terminated, truncated)
        for rec in recorders:
            done[rec.episode] = rec.record()
            if path is not None:
                _append_jsonl(path, done[rec.episode])
    return EvaluationResult([done[i] for i in range(n_episodes)])
