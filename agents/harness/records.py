"""Per-episode records, their JSON Lines files, and the rules for resuming a run from one.

A run streams one :class:`EpisodeRecord` per finished episode to a JSON Lines
file (appended and flushed at once, so an interruption loses at most the
episode in flight). A rerun pointed at the same file resumes: it reads the
finished episodes back and runs only the others. Episodes past the requested count are kept.

Records carry their identity. The sidecar ``PATH.meta.json`` names the run that wrote
the file: its agent, env and goal radius, and what the caller adds (:class:`RecordsFile`
``identity``: the comparison's method and task; a sidecar without them, an older
version's, is checked on the rest); each record carries its reset seed and start. A
resume refuses (:class:`RecordsMismatchError`, naming the file and every key that
differs) a file written by another run, a file that holds lines but no sidecar (nothing
says whose they are), and records whose seed (another run seed) or start the env no
longer produces; an unreadable sidecar is a :class:`RecordsError` naming it.
``RecordsFile(path, adopt=True)`` takes such a file as this run's explicitly (``safe-nav
--adopt-records``). Reading without running (``safe-nav compare --from-records``) checks
the sidecar's method and task the same way (:func:`check_identity`).

Every line is validated field by field (:mod:`agents.harness.record_fields`): a torn
last line, a line that is not JSON, a field missing, unknown, of the wrong type or not
finite, and conflicting duplicates of one episode are each a :class:`RecordProblem`
naming the file, the line and the field (:func:`scan_records`). A resume drops those
lines with a :class:`RecordsWarning` and runs their episodes again; a writer never
writes a record the reader would refuse (:func:`check_record`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import reprlib
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv

from agents.harness.record_fields import FieldError, record_fields
from safe_nav_envs.envs.vector import SafeNavVectorEnv

__all__ = [
    "EpisodeRecord",
    "RecordProblem",
    "RecordsError",
    "RecordsFile",
    "RecordsMismatchError",
    "RecordsScan",
    "RecordsWarning",
    "append_record",
    "check_identity",
    "check_record",
    "check_seed",
    "describe",
    "episode_seed",
    "load_records",
    "open_records",
    "read_sidecar",
    "scan_records",
    "sidecar_path",
]


def episode_seed(seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` in a run seeded with ``seed`` (independent streams).

    The one seeding rule: every method, script and benchmark starts episode ``i``
    of a run with seed ``s`` from ``env.reset(seed=episode_seed(s, i))`` and
    resets its agent with the same number.

    Raises:
        ValueError: ``seed`` or ``episode`` is not an int >= 0 (:func:`check_seed`).
    """
    entropy = [check_seed(seed), check_seed(episode, "episode")]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def check_seed(seed: Any, name: str = "seed") -> int:
    """``seed`` if it is an int ``>= 0``: what a run seed (numpy's ``SeedSequence`` entropy) must be.

    Raises:
        ValueError: naming ``name``: a negative number, a float, a bool, a string.
    """
    if isinstance(seed, bool | np.bool_) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"{name} must be an int >= 0, got {seed!r}")
    return int(seed)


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
            (``info["cbf_fallback"]``: ``"backup"``, ``"blend"``, ``"least_violation"``, ``"safe_action"``;
            kinds that never occurred are absent).
        action_change: Sum over the filtered steps of the *correction* ``||action_filtered -
            action_nominal||`` (Euclidean, in the input's units; ``action_nominal`` as the agent
            proposed it); :attr:`correction_mean` is its mean per step.
        trajectory: The visited states ``(length + 1, nx)`` as lists, if recorded.
        start: The start state ``(nx,)``; a resumed run checks that the env still
            starts the episode there.
        solver_status: Steps per status the agent reported (``agents.ReportsStatus``, e.g. the
            IPOPT agent's ``"Solve_Succeeded"`` or ``"Infeasible_Problem_Detected -> shifted_plan"``);
            empty for agents that report none, and in records written before the field existed.
        correction_max: The largest correction of any step, in the input's units (``0.0`` unfiltered
            or if the filter changed nothing); ``None`` in records written before the field existed.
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
    solver_status: dict[str, int] = field(default_factory=dict)
    correction_max: float | None = None

    @property
    def intervention_share(self) -> float:
        """``interventions / length``: the share of the episode's steps the filter changed, in ``[0, 1]``."""
        return self.interventions / self.length if self.length else 0.0

    @property
    def correction_mean(self) -> float:
        """``action_change / length``: the mean correction per step, in the input's units (0 unfiltered or for no step).

        Every step of a filtered episode is filtered (``len(filter_times) == length``), so this is
        the mean over the filtered steps.
        """
        return self.action_change / self.length if self.length else 0.0


class RecordsError(ValueError):
    """A records file or its sidecar cannot be used as it is: unreadable, or of unknown or another identity."""


class RecordsMismatchError(RecordsError):
    """A records file holds episodes of another run (seed, agent, env, method, task or starts), or of no known run."""


class RecordsWarning(UserWarning):
    """A resumed records file held lines that are not records of their episode: they are dropped and run again."""


#: The wall-time fields of a record: two runs of the same episode differ in them and nothing else.
_TIMING_FIELDS = ("agent_times", "step_times", "filter_times")
#: The identity keys a run may name beyond its agent and env (:class:`RecordsFile` ``identity``). A
#: sidecar without one (an older version's, or a run that did not name it) is not asked for it.
_OPTIONAL_KEYS = frozenset({"method", "task"})


@dataclass(frozen=True)
class RecordProblem:
    """One line of a records file that is not a valid record of its own episode.

    Attributes:
        path: The records file.
        line: The line number, from 1.
        kind: ``"torn"`` (the last line, cut short by an interrupted write), ``"invalid"``
            (not JSON, or a field missing, of the wrong type or not finite) or ``"conflict"``
            (another line records the same episode with other results).
        detail: What is wrong, naming the field or the lines.
        episode: The episode the line claims, when it says.
    """

    path: Path
    line: int
    kind: Literal["torn", "invalid", "conflict"]
    detail: str
    episode: int | None = None

    def __str__(self) -> str:
        which = "" if self.episode is None else f" (episode {self.episode})"
        return f"{self.path}:{self.line}: {self.detail}{which}"


@dataclass(frozen=True)
class RecordsScan:
    """What a records file holds: its valid records and every line that is not one.

    Attributes:
        records: Valid records by episode; an episode whose lines conflict is left out.
        problems: The lines left out (every line of a conflicting episode among them), in file order.
    """

    records: dict[int, EpisodeRecord]
    problems: tuple[RecordProblem, ...]


@dataclass(frozen=True)
class RecordsFile:
    """Where a run streams its records, and what it vouches for (``jsonl_path=`` of the evaluation loops).

    Attributes:
        path: The JSON Lines file.
        identity: What names the run beyond its agent and env, e.g. ``{"method": "SAC-CBF",
            "task": "SafeNav/Unicycle-v0"}``: written to the sidecar and, on resume, compared with it.
        adopt: Take a file without a sidecar, or whose sidecar differs or is unreadable, as this
            run's (the sidecar is rewritten); the records' seeds and starts are still checked.
    """

    path: Path
    identity: Mapping[str, str] = field(default_factory=dict)
    adopt: bool = False

    @classmethod
    def of(cls, target: str | Path | RecordsFile) -> RecordsFile:
        """``target`` as a :class:`RecordsFile` (a path: no identity, nothing adopted)."""
        return target if isinstance(target, RecordsFile) else cls(Path(target))


def _validated(data: Any) -> EpisodeRecord:
    """The record a decoded JSON line describes (:func:`~agents.harness.record_fields.record_fields`).

    Raises:
        FieldError: naming the first bad, missing or unknown field.
    """
    return EpisodeRecord(**record_fields(data, EpisodeRecord))


def check_record(record: EpisodeRecord) -> None:
    """Raise ``ValueError`` naming the episode and the field if ``record`` would not read back as valid.

    Every record a run writes goes through it, so a file never holds a line the reader refuses.
    """
    try:
        _validated(json.loads(json.dumps(asdict(record))))
    except FieldError as err:
        raise ValueError(f"episode {record.episode}: {err} (not written)") from None


def scan_records(path: str | Path) -> RecordsScan:
    """Read every line of ``path``: the valid records by episode, and every line that is not one, by number.

    A line is left out if it is torn (the last line, without its newline: an interrupted
    write), not JSON, or a field is missing, unknown, of the wrong type or not finite
    (``NaN`` cost, a string where a number belongs), or if another line records the same
    episode with other results (timing aside): then every line of that episode is left out,
    since neither can be trusted. Duplicates that agree are one record (the first).

    Raises:
        RecordsError: ``path`` exists but cannot be read (a folder, no permission).
    """
    path = Path(path)
    if not path.exists():
        return RecordsScan({}, ())
    text = _read(path)
    lines = text.splitlines()
    problems: list[RecordProblem] = []
    seen: dict[int, list[tuple[int, EpisodeRecord]]] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        torn = number == len(lines) and not text.endswith("\n")
        try:
            data = json.loads(line)
        except json.JSONDecodeError as err:
            kind: Literal["torn", "invalid"] = "torn" if torn else "invalid"
            what = "cut short (an interrupted write)" if torn else f"not JSON ({err.msg})"
            problems.append(RecordProblem(path, number, kind, what))
            continue
        episode = data.get("episode") if isinstance(data, dict) else None
        claimed = episode if isinstance(episode, int) and not isinstance(episode, bool) else None
        try:
            record = _validated(data)
        except FieldError as err:
            problems.append(RecordProblem(path, number, "torn" if torn else "invalid", str(err), claimed))
            continue
        seen.setdefault(record.episode, []).append((number, record))
    records: dict[int, EpisodeRecord] = {}
    for episode, copies in seen.items():
        first = copies[0][1]
        differ = sorted({k for _, r in copies[1:] for k in _differences(first, r)})
        if not differ:
            records[episode] = first
            continue
        where = ", ".join(str(n) for n, _ in copies)
        for number, _ in copies:
            detail = f"conflicting duplicate: lines {where} record this episode with other {', '.join(differ)}"
            problems.append(RecordProblem(path, number, "conflict", detail, episode))
    return RecordsScan(records, tuple(sorted(problems, key=lambda p: p.line)))


def _differences(a: EpisodeRecord, b: EpisodeRecord) -> list[str]:
    """The fields other than the wall times in which ``a`` and ``b`` differ."""
    return [
        f.name
        for f in dataclasses.fields(a)
        if f.name not in _TIMING_FIELDS and getattr(a, f.name) != getattr(b, f.name)
    ]


def load_records(path: str | Path) -> dict[int, EpisodeRecord]:
    """The valid records in ``path`` by episode (:func:`scan_records`, its problems dropped); ``{}`` if missing."""
    return scan_records(path).records


def append_record(path: Path, record: EpisodeRecord) -> None:
    """Append ``record`` to ``path`` and flush it to disk before returning.

    Raises:
        ValueError: the record would not read back (:func:`check_record`); nothing is written.
    """
    check_record(record)
    with path.open("a") as fh:
        fh.write(json.dumps(asdict(record)) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def sidecar_path(path: str | Path) -> Path:
    """The sidecar of a records file: ``PATH.meta.json``, what identifies the run that wrote it."""
    path = Path(path)
    return path.with_name(path.name + ".meta.json")


def read_sidecar(path: str | Path) -> dict[str, str] | None:
    """The identity in the sidecar of the records file ``path``; ``None`` if it has none.

    Raises:
        RecordsError: the sidecar cannot be read or is not a JSON object (the message names it).
    """
    meta_path = sidecar_path(path)
    if not meta_path.exists():
        return None
    try:
        data = json.loads(_read(meta_path))
    except json.JSONDecodeError as err:
        raise RecordsError(f"{meta_path} is not valid JSON ({err}); delete it, or adopt its records") from None
    if not isinstance(data, dict) or not all(isinstance(k, str) for k in data):
        raise RecordsError(f"{meta_path} must hold a JSON object, got {reprlib.repr(data)}")
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in data.items()}


def check_identity(path: str | Path, expected: Mapping[str, str], *, adopt: bool = False) -> None:
    """Refuse the records in ``path`` unless its sidecar says they are of the run ``expected`` names.

    Only the keys of ``expected`` are compared (e.g. ``method`` and ``task`` when reading a
    comparison's records back); a sidecar without ``method`` or ``task`` (an older version's,
    or a run that did not name them) is not asked for them. An empty or missing file passes.

    Args:
        path: The records file.
        expected: What the records must be of.
        adopt: Take the records as ``expected``'s whatever the sidecar says (or if there is none).

    Raises:
        RecordsMismatchError: the file holds records and has no sidecar, or the sidecar differs.
        RecordsError: the sidecar is unreadable (unless ``adopt``).
    """
    path = Path(path)
    if adopt or not _holds_lines(path):
        return
    old = read_sidecar(path)
    if old is None:
        raise _unidentified(path)
    _compare(path, old, expected)


def _holds_lines(path: Path) -> bool:
    return path.exists() and any(line.strip() for line in _read(path).splitlines())


def _read(path: Path) -> str:
    """The text of ``path`` (undecodable bytes replaced: a line of them is then invalid, not the file).

    Raises:
        RecordsError: ``path`` cannot be read (a folder, no permission), naming it.
    """
    try:
        return path.read_text(errors="replace")
    except OSError as err:
        raise RecordsError(f"{path} cannot be read ({err.strerror or err})") from None


def _unidentified(path: Path) -> RecordsMismatchError:
    return RecordsMismatchError(
        f"{path} holds records but no sidecar {sidecar_path(path).name}: nothing says which run wrote them; "
        "delete it, or adopt it explicitly (RecordsFile(adopt=True); safe-nav --adopt-records)"
    )


def _compare(path: Path, old: Mapping[str, str], meta: Mapping[str, str]) -> None:
    """Raise ``RecordsMismatchError`` naming every key of ``meta`` the sidecar ``old`` disagrees on."""
    changed = sorted(k for k in meta if old.get(k) != meta[k] and not (k in _OPTIONAL_KEYS and k not in old))
    if changed:
        detail = "; ".join(
            f"{k}: was {old[k]!r}, now {meta[k]!r}" if k in old else f"{k}: was absent, now {meta[k]!r}"
            for k in changed
        )
        raise RecordsMismatchError(
            f"{path} holds episodes of another run ({detail}); delete it, write to another path, "
            "or adopt it explicitly (RecordsFile(adopt=True); safe-nav --adopt-records)"
        )


#: ``gym.make_vec`` arguments that change how many episodes run at once, not what any one does.
_VECTOR_KWARGS = frozenset({"num_envs", "vectorization_mode", "vector_kwargs"})


def _vector_chain(env: VectorEnv) -> str:
    """A vector env's wrapper chain by class, outermost first (its ``str`` would name ``num_envs``).

    A task's own vector class (``UnicycleVectorEnv``, its registered ``vector_entry_point``) is
    named ``SafeNavVectorEnv``, the env it is: the id follows in :func:`describe`.
    """
    names = [type(env).__name__]
    while hasattr(env, "env") and env is not env.unwrapped:
        env = env.env
        names.append(type(env).__name__)
    if isinstance(env, SafeNavVectorEnv):
        names[-1] = SafeNavVectorEnv.__name__
    return "vector " + "<".join(names)


def describe(obj: object) -> str:
    """What identifies an agent or env for resuming: its type (wrapper chain), arguments and config.

    An agent's ``spec`` and, where it has one, its ``fingerprint`` string (what its type, spec and
    config do not say, e.g. :attr:`agents.policy.PolicyAgent.fingerprint`: the policy's weights) are
    part of it.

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
        # What a type, spec and config do not say (a policy's weights: agents.policy.PolicyAgent.fingerprint).
        fingerprint = getattr(obj, "fingerprint", None)
        text += f" {fingerprint}" if isinstance(fingerprint, str) else ""
    config = getattr(obj, "config", None)
    return text + (f" config={config!r}" if config is not None else "")


def open_records(
    path: str | Path | RecordsFile,
    meta: Mapping[str, str],
    n_episodes: int,
    seed_of: Callable[[int], int],
    start_of: Callable[[int], np.ndarray],
) -> tuple[Path, dict[int, EpisodeRecord]]:
    """Prepare ``path`` for a run and return the episodes ``< n_episodes`` it already holds.

    Lines that are not valid records of their episode (:func:`scan_records`: torn, invalid,
    conflicting) are dropped from the file with a :class:`RecordsWarning` naming each, so
    their episodes run again; every other record stays (those past ``n_episodes`` too).

    Args:
        path: The JSON Lines file (created with its folder if missing), or a
            :class:`RecordsFile` with the run's identity and whether to adopt the file.
        meta: What identifies the run (agent, env, goal radius, ...); with the
            ``RecordsFile``'s identity, compared with the sidecar ``PATH.meta.json`` of
            the run that wrote the file, then written there.
        n_episodes: Episodes the run asks for; records beyond stay in the file.
        seed_of: ``episode -> reset seed`` of this run.
        start_of: ``episode -> start state (nx,)`` of this run's env, to check that every
            finished episode still starts where it did.

    Raises:
        RecordsMismatchError: the file holds episodes of another run, or holds lines but no
            sidecar (unless adopted).
        RecordsError: the sidecar is unreadable (unless adopted), or the file cannot be read.
    """
    target = RecordsFile.of(path)
    path = target.path
    meta = {**meta, **target.identity}
    path.parent.mkdir(parents=True, exist_ok=True)
    if not target.adopt and _holds_lines(path):
        old = read_sidecar(path)
        if old is None:
            raise _unidentified(path)
        _compare(path, old, meta)
    scan = scan_records(path)
    for problem in scan.problems:
        warnings.warn(f"{problem}; dropped, the episode runs again", RecordsWarning, stacklevel=3)
    records = scan.records
    done = {i: r for i, r in records.items() if i < n_episodes}
    for i, record in done.items():
        _check_start(path, i, record, seed_of(i), start_of)
    sidecar_path(path).write_text(json.dumps(dict(meta), indent=1) + "\n")
    _rewrite(path, (records[i] for i in sorted(records)))
    return path, done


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
