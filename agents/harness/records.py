"""Per-episode records, their JSON Lines files, and the rules for resuming a run from one.

A run streams one :class:`EpisodeRecord` per finished episode to a JSON Lines
file (appended and flushed at once, so an interruption loses at most the
episode in flight). A rerun pointed at the same file resumes: it reads the
finished episodes back and runs only the others. It refuses
(:class:`RecordsMismatchError`) a file written by another run: another run
seed, agent, env or goal radius (kept in the sidecar ``PATH.meta.json``), or
starts the env no longer produces. Episodes past the requested count are kept.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv

__all__ = [
    "EpisodeRecord",
    "RecordsMismatchError",
    "append_record",
    "describe",
    "episode_seed",
    "load_records",
    "open_records",
]


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` in a run seeded with ``seed`` (independent streams).

    The one seeding rule: every method, script and benchmark starts episode ``i``
    of a run with seed ``s`` from ``env.reset(seed=episode_seed(s, i))`` and
    resets its agent with the same number.
    """
    return int(np.random.SeedSequence([int(seed), int(episode)]).generate_state(1)[0])


@dataclass(frozen=True)
class EpisodeRecord:
    """What one episode measured.

    Attributes:
        episode: Index ``i`` within the run.
        seed: The reset seed, :func:`episode_seed` ``(run seed, i)``.
        cost: ``sum_k r(x_k, u_k) dt + phi(x_K)``, the env's own charge of the inputs it
            applied (``info["step_cost"]``) plus the task's terminal cost.
        safe: True if no visited state (including the start) was unsafe (``l(x) <= 0``).
        goal_reached: True if the distance to the goal fell to ``goal_radius`` or below.
        min_safety_margin: Minimum of ``l(x)`` over the visited states.
        length: Number of steps taken.
        terminated: True if the env terminated (e.g. on collision) rather than truncated.
        agent_times: Wall time of every ``act`` call in s (batched runs: the batched
            solve's time divided by the batch size).
        step_times: Wall time of every ``env.step`` in s (with the filter, if the env is filtered).
        filter_times: The CBF filter's solve time per step in s (empty without a filter).
        interventions: Steps on which the filter changed the action.
        infeasible: Steps on which the filter's QP was infeasible (slack used).
        fallbacks: Steps on which the applied input came from a fallback, by kind
            (``info["cbf_fallback"]``: ``"backup"``, ``"least_violation"``, ``"safe_action"``;
            kinds that never occurred are absent).
        action_change: Sum over the filtered steps of ``||action_filtered - action_nominal||``
            (Euclidean, in the input's units); divided by ``len(filter_times)`` it is the mean per step.
        trajectory: The visited states ``(length + 1, nx)`` as lists, if recorded.
        start: The start state ``(nx,)``; a resumed run checks that the env still
            starts the episode there.
    """

    episode: int
    seed: int
    cost: float
    safe: bool
    goal_reached: bool
    min_safety_margin: float
    length: int
    terminated: bool
    agent_times: list[float]
    step_times: list[float] = field(default_factory=list)
    filter_times: list[float] = field(default_factory=list)
    interventions: int = 0
    infeasible: int = 0
    fallbacks: dict[str, int] = field(default_factory=dict)
    action_change: float = 0.0
    trajectory: list[list[float]] | None = None
    start: list[float] | None = None


class RecordsMismatchError(ValueError):
    """A JSON Lines file to resume from holds episodes of another run (seed, agent, env or starts)."""


def load_records(path: Path) -> dict[int, EpisodeRecord]:
    """Finished episodes in ``path`` by index; a torn or foreign line (an interrupted write) is dropped."""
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


def append_record(path: Path, record: EpisodeRecord) -> None:
    """Append ``record`` to ``path`` and flush it to disk before returning."""
    with path.open("a") as fh:
        fh.write(json.dumps(asdict(record)) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


#: ``gym.make_vec`` arguments that change how many episodes run at once, not what any one does.
_VECTOR_KWARGS = frozenset({"num_envs", "vectorization_mode", "vector_kwargs"})


def _vector_chain(env: VectorEnv) -> str:
    """A vector env's wrapper chain by class, outermost first (its ``str`` would name ``num_envs``)."""
    names = [type(env).__name__]
    while hasattr(env, "env") and env is not env.unwrapped:
        env = env.env
        names.append(type(env).__name__)
    return "vector " + "<".join(names)


def describe(obj: object) -> str:
    """What identifies an agent or env for resuming: its type (wrapper chain), arguments and config.

    A vector env is described without its ``num_envs``: its episodes do not depend on it.
    """
    if isinstance(obj, (gym.Env, VectorEnv)):
        vector = isinstance(obj, VectorEnv)
        text = _vector_chain(obj) if isinstance(obj, VectorEnv) else str(obj)
        spec = obj.spec if not vector else obj.unwrapped.spec
        if spec is not None:
            kwargs = sorted((k, v) for k, v in spec.kwargs.items() if not (vector and k in _VECTOR_KWARGS))
            text += f" id={spec.id}" if vector else ""
            text += f" max_episode_steps={spec.max_episode_steps} kwargs={kwargs!r}"
        # The filter a default argument picks (barrier_form) and its settings: a new default is another run.
        form = getattr(getattr(obj.unwrapped, "task", None), "barrier_form", None)
        text += f" barrier_form={form}" if form is not None else ""
        flt_config = getattr(getattr(obj, "filter", None), "config", None)
        text += f" filter_config={flt_config!r}" if flt_config is not None else ""
    else:
        text = type(obj).__qualname__
        spec = getattr(obj, "spec", None)
        text += f" spec={spec!r}" if spec is not None else ""
    config = getattr(obj, "config", None)
    return text + (f" config={config!r}" if config is not None else "")


def open_records(
    path: str | Path,
    meta: Mapping[str, str],
    n_episodes: int,
    seed_of: Callable[[int], int],
    start_of: Callable[[int], np.ndarray],
) -> tuple[Path, dict[int, EpisodeRecord]]:
    """Prepare ``path`` for a run and return the episodes ``< n_episodes`` it already holds.

    Args:
        path: The JSON Lines file (created with its folder if missing).
        meta: What identifies the run (agent, env, goal radius, ...); compared with the
            sidecar ``PATH.meta.json`` of the run that wrote the file, then written there.
        n_episodes: Episodes the run asks for; records beyond stay in the file.
        seed_of: ``episode -> reset seed`` of this run.
        start_of: ``episode -> start state (nx,)`` of this run's env, to check that every
            finished episode still starts where it did.

    Raises:
        RecordsMismatchError: the file holds episodes of another run.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    records = load_records(path)
    _check_meta(path, records, meta)
    done = {i: r for i, r in records.items() if i < n_episodes}
    for i, record in done.items():
        _check_start(path, i, record, seed_of(i), start_of)
    _rewrite(path, (records[i] for i in sorted(records)))
    return path, done


def _check_meta(path: Path, records: Mapping[int, EpisodeRecord], meta: Mapping[str, str]) -> None:
    meta_path = path.with_name(path.name + ".meta.json")
    if records and meta_path.exists():
        old = json.loads(meta_path.read_text())
        changed = sorted(k for k in meta if old.get(k) != meta[k])
        if changed:
            detail = "; ".join(f"{k}: was {old.get(k)!r}, now {meta[k]!r}" for k in changed)
            raise RecordsMismatchError(
                f"{path} holds episodes of another run ({detail}); delete it or write to another path"
            )
    meta_path.write_text(json.dumps(dict(meta), indent=1) + "\n")


def _check_start(
    path: Path, i: int, record: EpisodeRecord, expected_seed: int, start_of: Callable[[int], np.ndarray]
) -> None:
    if record.seed != expected_seed:
        raise RecordsMismatchError(
            f"{path}: episode {i} was run with reset seed {record.seed}, this run uses {expected_seed}; "
            "delete the file or write to another path"
        )
    if record.start is None:
        return
    state = np.asarray(start_of(i), dtype=np.float64)
    if state.shape != (len(record.start),) or not np.array_equal(state, np.asarray(record.start)):
        raise RecordsMismatchError(
            f"{path}: episode {i} started from {record.start}, the env now starts it from {state.tolist()} "
            "(the env or its start distribution changed); delete the file or write to another path"
        )


def _rewrite(path: Path, records: Iterable[EpisodeRecord]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text("".join(json.dumps(asdict(r)) + "\n" for r in records))
    os.replace(tmp, path)
