"""The one evaluation loop for every agent and every env (design.md section 5).

Per episode it measures, on the environment's own clock: the cumulative cost
``sum_k r(x_k, u_k) dt + phi(x_K)`` from the env's public task model, whether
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

import gymnasium as gym
import numpy as np
import torch

from agents.base import Agent

__all__ = [
    "EpisodeRecord",
    "EvaluationResult",
    "Summary",
    "episode_seed",
    "evaluate",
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
    and put ``state``, ``safety_margin`` and ``distance_to_goal`` in ``info``.
    """
    task = env.unwrapped.task  # type: ignore[attr-defined]
    reset_seed = episode_seed(seed, episode)
    obs, info = env.reset(seed=reset_seed)
    agent.reset(seed=reset_seed)
    states = [info["state"]]
    margins = [float(info["safety_margin"])]
    reached = float(info["distance_to_goal"]) <= goal_radius
    cost = 0.0
    agent_times: list[float] = []
    filter_times: list[float] = []
    interventions = infeasible = 0
    terminated = truncated = False
    while not (terminated or truncated):
        start = time.perf_counter()
        action = agent.act(obs, info)
        agent_times.append(time.perf_counter() - start)
        state = info["state"]
        obs, _, terminated, truncated, info = env.step(action)
        applied = info.get("action_filtered", action)
        u = task.clip_action(torch.as_tensor(np.asarray(applied, dtype=np.float64)))
        cost += float(task.running_cost(torch.as_tensor(state), u)) * task.dt
        if "cbf_solve_time" in info:
            filter_times.append(float(info["cbf_solve_time"]))
            interventions += bool(info["cbf_active"])
            infeasible += bool(info["cbf_infeasible"])
        states.append(info["state"])
        margins.append(float(info["safety_margin"]))
        reached = reached or float(info["distance_to_goal"]) <= goal_radius
    cost += float(task.terminal_cost(torch.as_tensor(states[-1])))
    return EpisodeRecord(
        episode=episode,
        seed=reset_seed,
        cost=cost,
        safe=min(margins) > 0.0,
        goal_reached=reached,
        min_margin=min(margins),
        length=len(states) - 1,
        terminated=bool(terminated),
        agent_times=agent_times,
        filter_times=filter_times,
        interventions=interventions,
        infeasible=infeasible,
        trajectory=[list(map(float, s)) for s in states] if record_trajectory else None,
    )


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
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int) or n_episodes < 1:
        raise ValueError(f"n_episodes must be an int >= 1, got {n_episodes!r}")
    if not (math.isfinite(goal_radius) and goal_radius > 0):
        raise ValueError(f"goal_radius must be finite and > 0, got {goal_radius!r}")
    if not hasattr(env.unwrapped, "task"):
        raise ValueError("evaluate needs an env whose unwrapped env exposes its task model as .task")
    path = None if jsonl_path is None else Path(jsonl_path)
    done: dict[int, EpisodeRecord] = {}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        done = {i: r for i, r in load_records(path).items() if i < n_episodes}
        _rewrite_jsonl(path, (done[i] for i in sorted(done)))
    todo: Iterable[int] = [i for i in range(n_episodes) if i not in done]
    if progress is True:
        from tqdm.auto import tqdm

        todo = tqdm(todo, desc="episodes", leave=False)
    elif callable(progress):
        todo = progress(todo)
    for i in todo:
        record = run_episode(agent, env, i, seed, goal_radius, record_trajectory)
        done[i] = record
        if path is not None:
            _append_jsonl(path, record)
    return EvaluationResult([done[i] for i in range(n_episodes)])
