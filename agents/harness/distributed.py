"""Scale-out on Ray: a run's episodes in chunks on a pool of workers, records streamed back as they finish.

:func:`run` is the one entry point of every sub-command that evaluates (``safe-nav compare``,
``sweep``, ``evaluate``): given a *factory* (a picklable ``() -> (agent, env)``, e.g.
``functools.partial(build, method, "unicycle", ...)``) and an :class:`Execution`, it runs the
episodes in this process (``workers=0``, :func:`agents.harness.episodes.evaluate`) or on Ray.

On Ray, the driver (this process) builds the factory's agent and env once to open the
records file exactly as a serial run does (:func:`agents.harness.episodes.evaluate`'s resume
rules: the run's description, every finished episode's seed and start), splits the
episodes still to run into chunks and hands them to ``workers`` actors (an ``ActorPool``):
each actor builds its agent and env once per factory (a planner compiles once per worker),
runs its chunk with :func:`agents.harness.episodes.run_episode` and sends the records back.
The driver appends each chunk's records to the JSON Lines file the moment the chunk
returns, so an interrupted run loses at most the chunks in flight and resumes like a
serial one. Every episode is seeded by its index alone (``episode_seed(seed, i)``, the
agent and env reset per episode), so the records equal a serial run's but for the timing
fields, whatever the worker count or chunk size (tested).

Chunk size: ``ceil(episodes to run / (4 workers))`` by default, so every worker gets about
four chunks (an even finish when episodes differ in length) while a chunk stays long
against the scheduling cost per task (DECISIONS.md#ray-speed-up).

Failures: an exception in an episode ends that chunk; its finished episodes and every other
chunk's are kept, then :class:`EpisodeFailedError` names the episode and carries the worker's
traceback. A worker process that dies (killed, out of memory) is restarted by Ray and its
chunk run again (``max_restarts``/``max_task_retries``), which is safe because episodes are
deterministic.

Timing: per-step times in the records are measured in the workers, each with
``threads_per_worker`` torch threads, while the others run beside it; every parallel run
writes what it ran on to the sidecar ``PATH.execution.json`` (workers, threads per worker,
chunk size, Ray address), which the resume check does not compare.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import pickle
import traceback
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from agents.base import Agent
from agents.harness.config_cli import add_config_arguments, config_from_args
from agents.harness.episodes import Progress, evaluate, open_run, resolve_goal_radius, run_episode
from agents.harness.records import EpisodeRecord, RecordsFile, append_record
from agents.harness.summary import EvaluationResult

__all__ = [
    "EpisodeFailedError",
    "Execution",
    "RayMissingError",
    "add_execution_arguments",
    "execution_from_args",
    "run",
    "shutdown",
]

#: ``() -> (agent, env)``: picklable (a module-level function or a ``functools.partial`` of one).
Factory = Callable[[], tuple[Agent, gym.Env]]

_INSTALL = 'pip install -e ".[distributed]"'


class RayMissingError(RuntimeError):
    """``workers > 0`` without Ray installed."""


class EpisodeFailedError(RuntimeError):
    """An episode raised in a worker; the episodes that finished are in the records file."""


@dataclass(frozen=True)
class Execution:
    """Where a run's episodes execute.

    Attributes:
        workers: Ray workers (actors), one episode chunk each at a time; ``0`` runs in this
            process, serially, without Ray. Without ``address`` a local Ray instance with
            ``workers`` CPUs is started on demand (nothing to set up).
        address: A running Ray cluster to join (``ray.init(address=...)``, e.g. ``"auto"`` or
            ``"ray://head:10001"``); ``None``: the embedded local instance.
        chunk_size: Episodes per task sent to a worker; ``None``: ``ceil(to run / (4 workers))``.
        threads_per_worker: Torch intra-op threads in each worker (``torch.set_num_threads``).
    """

    workers: int = 0
    address: str | None = None
    chunk_size: int | None = None
    threads_per_worker: int = 1

    def __post_init__(self) -> None:
        for name, low in (("workers", 0), ("threads_per_worker", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"Execution.{name} must be an int >= {low}, got {value!r}")
        if self.chunk_size is not None and (isinstance(self.chunk_size, bool) or self.chunk_size < 1):
            raise ValueError(f"Execution.chunk_size must be None or an int >= 1, got {self.chunk_size!r}")
        if self.address is not None and self.workers == 0:
            raise ValueError("Execution.address needs workers >= 1 (how many actors to start on the cluster)")

    def chunks(self, todo: list[int]) -> list[list[int]]:
        """``todo`` (episode indices) split into the chunks the workers receive, in order."""
        size = self.chunk_size or max(1, math.ceil(len(todo) / (4 * max(self.workers, 1))))
        return [todo[k : k + size] for k in range(0, len(todo), size)]


def add_execution_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the :class:`Execution` options (``--workers``, ``--address``, ...) to an evaluating sub-command.

    :func:`execution_from_args` reads them back from the parsed namespace.
    """
    group = parser.add_argument_group(f"execution (Ray; needs the optional extra: {_INSTALL})")
    add_config_arguments(group, Execution)
    parser.set_defaults(_execution_parser=parser)


def execution_from_args(args: argparse.Namespace) -> Execution:
    """The :class:`Execution` of a namespace parsed with :func:`add_execution_arguments`' options.

    Raises:
        SystemExit: Status 2 naming the option, when the values are invalid (e.g. ``--address`` without workers).
    """
    return config_from_args(Execution, args, parser=args._execution_parser)  # type: ignore[no-any-return]


def _ray() -> Any:
    try:
        import ray
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RayMissingError(f"--workers needs Ray, an optional extra: {_INSTALL}") from exc
    return ray


#: Whether this module started the process's Ray connection (so :func:`shutdown` ends it).
_STARTED = False


def _ensure_ray(execution: Execution) -> Any:
    global _STARTED
    ray = _ray()
    if not ray.is_initialized():
        if execution.address is None:
            # "local": a new instance of this process's own, never one another process started
            # (Ray would otherwise join a RAY_ADDRESS or a cluster found on the machine).
            ray.init(address="local", num_cpus=execution.workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=execution.address, log_to_driver=False)
        _STARTED = True
    return ray


class _EpisodeWorker:
    """A Ray actor: builds each factory's agent and env once and runs chunks of its episodes."""

    def __init__(self, threads: int) -> None:
        import torch

        torch.set_num_threads(threads)
        self._built: tuple[str, Agent, gym.Env] | None = None  # the last factory's key and build

    def run_chunk(
        self,
        key: str,
        factory: Factory,
        episodes: list[int],
        seed: int,
        goal_radius: float,
        record_trajectory: bool,
    ) -> tuple[list[EpisodeRecord], tuple[int, str] | None]:
        """The chunk's records, and ``(episode, traceback)`` of the first one that raised (the rest not run)."""
        if self._built is None or self._built[0] != key:
            if self._built is not None:
                self._built[2].close()
            self._built = (key, *factory())
        _, agent, env = self._built
        done: list[EpisodeRecord] = []
        for i in episodes:
            try:
                done.append(run_episode(agent, env, i, seed, goal_radius, record_trajectory))
            except Exception as exc:  # reported to the driver, which raises EpisodeFailedError
                return done, (i, "".join(traceback.format_exception(exc)))
        return done, None


def _factory_key(factory: Factory) -> str:
    """Identifies a factory across pickling (its pickled bytes), so a worker rebuilds only for a new one.

    ``pickle`` first (stable bytes for module-level functions and partials of them), then Ray's
    cloudpickle (lambdas, classes of ``__main__``: pickled by value), then the object's ``id``
    (a rebuild per run, never a wrong reuse).
    """
    for dumps in (pickle.dumps, _ray().cloudpickle.dumps):
        try:
            return hashlib.sha256(dumps(factory)).hexdigest()
        except Exception:  # this pickler cannot: the next one
            continue
    return f"id-{id(factory)}"


#: The process's actor pool: ``((workers, threads, address), pool, actors)``, kept between runs (a sweep's
#: values and a comparison's methods reuse the workers and their built planners).
_POOL: tuple[tuple[int, int, str | None], Any, list[Any]] | None = None


def _pool(execution: Execution) -> Any:
    """The ``ActorPool`` of ``execution.workers`` actors, started on first use and replaced if the settings change."""
    global _POOL
    key = (execution.workers, execution.threads_per_worker, execution.address)
    if _POOL is not None and _POOL[0] == key:
        return _POOL[1]
    ray = _ray()
    _stop_pool(ray)
    if ray.is_initialized() and execution.address is None and ray.cluster_resources().get("CPU", 0) < execution.workers:
        ray.shutdown()  # an embedded instance too small for this many workers: start a larger one
    ray = _ensure_ray(execution)
    remote = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=3)(_EpisodeWorker)
    actors = [remote.remote(execution.threads_per_worker) for _ in range(execution.workers)]
    _POOL = (key, ray.util.ActorPool(actors), actors)
    return _POOL[1]


def _stop_pool(ray: Any) -> None:
    """Kill the process's actors, if any (their built planners go with them)."""
    global _POOL
    if _POOL is not None:
        for actor in _POOL[2]:
            ray.kill(actor)
        _POOL = None


def shutdown() -> None:
    """Stop this process's workers, and the Ray instance or connection :func:`run` started (if it did).

    A no-op when no parallel run happened. The next parallel :func:`run` starts afresh.
    """
    global _STARTED
    if _POOL is None and not _STARTED:
        return
    ray = _ray()
    _stop_pool(ray)
    if _STARTED and ray.is_initialized():
        ray.shutdown()
    _STARTED = False


def run(
    factory: Factory,
    n_episodes: int,
    seed: int = 0,
    *,
    execution: Execution = Execution(),
    goal_radius: float | None = None,
    record_trajectory: bool = False,
    jsonl_path: str | Path | RecordsFile | None = None,
    progress: Progress = False,
    built: tuple[Agent, gym.Env] | None = None,
) -> EvaluationResult:
    """Evaluate ``factory()``'s agent on its env for ``n_episodes`` episodes, serially or on Ray workers.

    Args:
        factory: Builds ``(agent, env)``; picklable when ``execution.workers > 0``.
        n_episodes: Episodes, ``>= 1``.
        seed: Run seed: episode ``i`` starts from ``episode_seed(seed, i)``.
        execution: Serial (``workers=0``, the default) or on Ray (see :class:`Execution`).
        goal_radius: As in :func:`agents.harness.episodes.evaluate`.
        record_trajectory: Keep every episode's visited states.
        jsonl_path: Records file, resumable, the same for a serial and a parallel run (a
            :class:`~agents.harness.records.RecordsFile`: with the run's identity, or adopted).
        progress: True for a tqdm bar, or a callable wrapping the iterable of chunk
            indices (parallel) or episode indices (serial).
        built: ``factory()``'s result if the caller already built it (e.g. to check the
            arguments first): this process uses it instead of building again, and closes its env.

    Returns:
        The records of episodes ``0 .. n_episodes - 1`` in order.

    Raises:
        RayMissingError: ``workers > 0`` and Ray is not installed (the message says how to install it).
        EpisodeFailedError: an episode raised in a worker (it and the worker's traceback named;
            every other finished episode written to ``jsonl_path``).
        RecordsMismatchError: ``jsonl_path`` holds episodes of another run, or records without a
            sidecar (unless adopted).
        RecordsError: ``jsonl_path``'s sidecar is unreadable (unless adopted).
    """
    agent, env = factory() if built is None else built
    try:
        if execution.workers == 0:
            return evaluate(
                agent,
                env,
                n_episodes,
                seed,
                goal_radius=goal_radius,
                record_trajectory=record_trajectory,
                jsonl_path=jsonl_path,
                progress=progress,
            )
        radius = resolve_goal_radius(env, goal_radius)
        path, done = open_run(env, agent, n_episodes, seed, radius, jsonl_path, None)
    finally:
        env.close()
    todo = [i for i in range(n_episodes) if i not in done]
    if todo:
        _run_parallel(factory, todo, seed, radius, record_trajectory, execution, path, done, progress)
    return EvaluationResult([done[i] for i in range(n_episodes)])


def _run_parallel(
    factory: Factory,
    todo: list[int],
    seed: int,
    radius: float,
    record_trajectory: bool,
    execution: Execution,
    path: Path | None,
    done: dict[int, EpisodeRecord],
    progress: Progress,
) -> None:
    pool = _pool(execution)
    chunks = execution.chunks(todo)
    if path is not None:
        meta = {**asdict(execution), "chunk_size": len(chunks[0]), "ray_version": _ray().__version__}
        path.with_name(path.name + ".execution.json").write_text(json.dumps(meta, indent=1) + "\n")
    key = _factory_key(factory)
    results = pool.map_unordered(
        lambda actor, chunk: actor.run_chunk.remote(key, factory, chunk, seed, radius, record_trajectory), chunks
    )
    failure: tuple[int, str] | None = None
    for records, failed in _wrap(results, len(chunks), progress):
        for record in records:
            done[record.episode] = record
            if path is not None:
                append_record(path, record)
        if failed is not None and (failure is None or failed[0] < failure[0]):
            failure = failed
    if failure is not None:
        where = f" (the finished episodes are in {path})" if path is not None else ""
        raise EpisodeFailedError(f"episode {failure[0]} raised in a Ray worker{where}:\n{failure[1]}")


def _wrap(results: Iterable[Any], n: int, progress: Progress) -> Iterable[Any]:
    """``results`` with a progress bar (``progress``) that advances once per finished chunk."""
    if progress is False:
        yield from results
        return
    it = iter(results)
    ticks: Iterable[int]
    if progress is True:
        from tqdm.auto import tqdm

        ticks = tqdm(range(n), desc="chunks", leave=False)
    else:
        ticks = progress(range(n))
    for _ in ticks:
        yield next(it)
