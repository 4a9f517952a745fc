"""Fault suite of the harness: records without or against their identity, poisoned lines, bad CLI options.

Each case is what a hostile but realistic user does to a records folder or the command
line (issue 27): copy one method's records under another's name, delete or corrupt the
sidecar, poison one line with ``NaN`` or a string, tear the last line, duplicate an
episode with other results, pass a negative seed or an ``--out`` that cannot be written.
Every one is a named error (an exception naming the file, line and field; the CLI's exit
status 2 with a message naming the option) or, on resume, exactly the broken episode run
again. Assertions are on exit codes, exception types, the names in messages and the
records' content, never on rendered tables. The CLI runs in-process (``main(argv)``) with
the uniformly random controller, so each case takes a fraction of a second; the real
``SIGKILL`` of a writer is in the ``slow`` tier.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from agents.harness.cli import main
from agents.harness.comparison import build, parse_method
from agents.harness.episodes import evaluate
from agents.harness.records import (
    EpisodeRecord,
    RecordsError,
    RecordsFile,
    RecordsMismatchError,
    RecordsWarning,
    append_record,
    check_identity,
    check_seed,
    episode_seed,
    load_records,
    scan_records,
    sidecar_path,
)

UNI = "SafeNav/Unicycle-v0"
EPISODES = 3


def _run(path: Path | RecordsFile, n: int = EPISODES, run_seed: int = 0, method: str = "random") -> list[int]:
    """Evaluate ``method`` on the unicycle into ``path``; the episodes that actually ran (by their agent seeds)."""
    agent, env = build(parse_method(method), UNI)
    ran: list[int] = []
    reset = agent.reset

    def tracking(seed: Any = None) -> None:
        ran.append(seed)
        reset(seed)

    agent.reset = tracking  # type: ignore[method-assign]
    evaluate(agent, env, n, run_seed, jsonl_path=path)
    env.close()
    by_seed = {episode_seed(run_seed, i): i for i in range(n)}
    return [by_seed[s] for s in ran if s in by_seed]


def _strip(record: EpisodeRecord) -> dict[str, Any]:
    """A record without its wall times (two runs of one episode differ in nothing else)."""
    row = dataclasses.asdict(record)
    for key in ("agent_times", "step_times", "filter_times"):
        row.pop(key)
    return row


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One clean run of ``random`` on the unicycle, ``EPISODES`` episodes, with its sidecar."""
    path = tmp_path_factory.mktemp("clean") / "random.jsonl"
    _run(path)
    return path


@pytest.fixture
def records(clean: Path, tmp_path: Path) -> Path:
    """A private copy of the clean run (records and sidecar)."""
    path = tmp_path / "random.jsonl"
    shutil.copy(clean, path)
    shutil.copy(sidecar_path(clean), sidecar_path(path))
    return path


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def _poison(path: Path, line: int, edit: Any) -> None:
    """Replace line ``line`` (from 1) of ``path`` by ``edit(decoded line)`` (a dict to dump, or raw text)."""
    lines = _lines(path)
    new = edit(json.loads(lines[line - 1]))
    lines[line - 1] = new if isinstance(new, str) else json.dumps(new)
    path.write_text("\n".join(lines) + "\n")


def _set(field: str, value: Any) -> Any:
    return lambda row: {**row, field: value}


def _drop(field: str) -> Any:
    return lambda row: {k: v for k, v in row.items() if k != field}


#: ``(how line 2 (episode 1) is poisoned, the field the error must name)``.
POISONS = [
    pytest.param(_set("cost", math.nan), "cost", id="cost-nan"),
    pytest.param(_set("cost", math.inf), "cost", id="cost-inf"),
    pytest.param(_set("cost", "0.9"), "cost", id="cost-string"),
    pytest.param(_set("cost", None), "cost", id="cost-null"),
    pytest.param(_drop("cost"), "cost", id="cost-missing"),
    pytest.param(_set("safe", "yes"), "safe", id="safe-string"),
    pytest.param(_set("safe", 1), "safe", id="safe-int"),
    pytest.param(_set("min_safety_margin", math.nan), "min_safety_margin", id="margin-nan"),
    pytest.param(_set("length", 1.5), "length", id="length-float"),
    pytest.param(_set("length", -1), "length", id="length-negative"),
    pytest.param(_set("seed", -3), "seed", id="seed-negative"),
    pytest.param(_set("agent_times", [0.001, math.nan]), "agent_times[1]", id="time-nan"),
    pytest.param(_set("agent_times", "fast"), "agent_times", id="times-string"),
    pytest.param(_set("fallbacks", {"backup": -1}), "fallbacks['backup']", id="fallbacks-negative"),
    pytest.param(_set("start", [0.1, "x", 0.0]), "start[1]", id="start-string"),
    pytest.param(_set("trajectory", [[0.0, 0.0, 0.0], [0.0]]), "trajectory", id="trajectory-ragged"),
    pytest.param(_set("action_change", -0.5), "action_change", id="action-change-negative"),
    pytest.param(_set("correction_max", -0.5), "correction_max", id="correction-max-negative"),
    pytest.param(_set("correction_max", "big"), "correction_max", id="correction-max-string"),
    pytest.param(_set("surprise", 1), "surprise", id="unknown-field"),
]

#: Lines that do not even decode: ``(the text of line 2, what the problem must say)``.
GARBAGE = [
    pytest.param("this is not json", "not JSON", id="text"),
    pytest.param("[1, 2, 3]", "JSON object", id="array"),
    pytest.param('{"episode": 1, "seed": 5, "co', "not JSON", id="cut-in-the-middle"),
    pytest.param("\x00\x01\x02", "not JSON", id="binary"),
]


# --- the records module: every bad line named by file, line and field ---------------------------------------------
@pytest.mark.parametrize(("edit", "field"), POISONS)
def test_a_poisoned_field_is_named_by_file_line_and_field(records: Path, edit: Any, field: str) -> None:
    _poison(records, 2, edit)
    scan = scan_records(records)
    (problem,) = scan.problems
    assert (problem.path, problem.line, problem.kind) == (records, 2, "invalid")
    assert f"field {field!r}" in problem.detail and f"{records}:2:" in str(problem)
    assert sorted(scan.records) == [0, 2]


@pytest.mark.parametrize(("text", "what"), GARBAGE)
def test_a_garbage_line_is_named_by_file_and_line(records: Path, text: str, what: str) -> None:
    _poison(records, 2, lambda _: text)
    (problem,) = scan_records(records).problems
    assert (problem.line, problem.kind) == (2, "invalid") and what in problem.detail


def test_a_torn_last_line_is_named_torn(records: Path) -> None:
    with records.open("a") as fh:
        fh.write('{"episode": 3, "seed": 1, "co')
    (problem,) = scan_records(records).problems
    assert (problem.line, problem.kind) == (EPISODES + 1, "torn")


def test_conflicting_duplicates_name_every_line_and_agreeing_ones_are_one(records: Path) -> None:
    lines = _lines(records)
    row = json.loads(lines[1])
    again = {**row, "agent_times": [t * 2 for t in row["agent_times"]]}  # the same episode timed again: agrees
    other = {**row, "cost": row["cost"] + 1.0, "safe": not row["safe"]}
    records.write_text("\n".join([*lines, json.dumps(again)]) + "\n")
    assert not scan_records(records).problems and sorted(load_records(records)) == [0, 1, 2]
    records.write_text("\n".join([*lines, json.dumps(other)]) + "\n")
    scan = scan_records(records)
    assert [(p.line, p.kind, p.episode) for p in scan.problems] == [(2, "conflict", 1), (EPISODES + 1, "conflict", 1)]
    assert "lines 2, 4" in scan.problems[0].detail and "cost" in scan.problems[0].detail
    assert sorted(scan.records) == [0, 2]  # neither copy is trusted


def test_a_record_that_would_not_read_back_is_never_written(tmp_path: Path) -> None:
    path = tmp_path / "r.jsonl"
    bad = EpisodeRecord(episode=4, seed=1, cost=math.nan, safe=True, goal_reached=False, min_safety_margin=0.1,
                        length=1, terminated=False, agent_times=[0.0])  # fmt: skip
    with pytest.raises(ValueError, match=r"episode 4: field 'cost' must be finite, got nan"):
        append_record(path, bad)
    assert not path.exists()


# --- resume: exactly the broken episode runs again ----------------------------------------------------------------
@pytest.mark.parametrize(("edit", "field"), POISONS[:6])
def test_resume_drops_and_reruns_exactly_the_poisoned_episode(
    records: Path, clean: Path, edit: Any, field: str
) -> None:
    _poison(records, 2, edit)
    with pytest.warns(RecordsWarning, match=rf"{records.name}:2: field '{field}'"):
        assert _run(records) == [1]
    assert not scan_records(records).problems  # healed
    healed, reference = load_records(records), load_records(clean)
    assert [_strip(healed[i]) for i in range(EPISODES)] == [_strip(reference[i]) for i in range(EPISODES)]


@pytest.mark.parametrize(("text", "what"), GARBAGE)
def test_resume_reruns_the_episode_of_a_garbage_line(records: Path, text: str, what: str) -> None:
    _poison(records, 2, lambda _: text)
    with pytest.warns(RecordsWarning, match=what):
        assert _run(records) == [1]
    assert sorted(load_records(records)) == list(range(EPISODES)) and not scan_records(records).problems


def test_resume_reruns_a_torn_last_episode_and_both_copies_of_a_conflict(records: Path) -> None:
    lines = _lines(records)
    row = json.loads(lines[0])
    records.write_text("\n".join([*lines[:-1], json.dumps({**row, "cost": row["cost"] + 1})]) + "\n" + lines[-1][:40])
    with pytest.warns(RecordsWarning) as caught:
        assert sorted(_run(records)) == [0, 2]  # episode 0 conflicted, episode 2 was torn
    assert len(caught) == 3  # both copies of episode 0 and the torn line, each reported
    assert sorted(load_records(records)) == [0, 1, 2] and not scan_records(records).problems


# --- records carry their identity ---------------------------------------------------------------------------------
def test_records_without_their_sidecar_are_refused_then_adopted_explicitly(records: Path) -> None:
    sidecar_path(records).unlink()
    before = records.read_text()
    with pytest.raises(RecordsMismatchError, match=rf"{records.name} holds records but no sidecar.*adopt"):
        _run(records)
    assert records.read_text() == before  # refused before anything is rewritten
    assert _run(RecordsFile(records, adopt=True)) == []  # adopted: nothing reruns, the sidecar is back
    assert sidecar_path(records).exists()
    assert _run(records) == []


def test_a_sidecar_of_another_method_is_refused_naming_what_differs(records: Path, tmp_path: Path) -> None:
    # The case: unfiltered records copied under a filtered method's name, sidecar and all.
    copy = tmp_path / "random-cbf.jsonl"
    shutil.copy(records, copy)
    shutil.copy(sidecar_path(records), sidecar_path(copy))
    with pytest.raises(RecordsMismatchError, match=r"random-cbf\.jsonl holds episodes of another run.*env"):
        _run(copy, method="random-CBF")
    identity = RecordsFile(records, {"method": "random", "task": UNI})
    _run(identity)
    with pytest.raises(RecordsMismatchError, match=r"method: was 'random', now 'adversarial'"):
        _run(RecordsFile(records, {"method": "adversarial", "task": UNI}))
    with pytest.raises(RecordsMismatchError, match=r"task: was 'SafeNav/Unicycle-v0'"):
        check_identity(records, {"method": "random", "task": "SafeNav/QuadrotorRoom-v0"})


@pytest.mark.parametrize(
    ("text", "what"),
    [
        ("{not json", "is not valid JSON"),
        ("[1, 2]", "must hold a JSON object"),
        ('"random"', "must hold a JSON object"),
    ],
    ids=["garbage", "array", "string"],
)
def test_a_corrupt_sidecar_is_named_and_can_be_adopted(records: Path, text: str, what: str) -> None:
    sidecar_path(records).write_text(text)
    with pytest.raises(RecordsError, match=rf"{sidecar_path(records).name} {what}"):
        _run(records)
    assert _run(RecordsFile(records, adopt=True)) == []
    assert "agent" in json.loads(sidecar_path(records).read_text())  # rewritten


def test_a_sidecar_from_before_the_identity_keys_still_resumes(records: Path) -> None:
    """Nothing that worked before changed: a sidecar without ``method`` and ``task`` is checked on what it has."""
    meta = json.loads(sidecar_path(records).read_text())
    legacy = {k: meta[k] for k in ("agent", "env", "goal_radius")}
    sidecar_path(records).write_text(json.dumps(legacy))
    assert _run(RecordsFile(records, {"method": "random", "task": UNI})) == []
    sidecar_path(records).write_text(json.dumps({**legacy, "goal_radius": "0.5"}))
    with pytest.raises(RecordsMismatchError, match="goal_radius"):
        _run(records)


def test_another_seed_is_refused_by_the_records_reset_seeds(records: Path) -> None:
    with pytest.raises(RecordsMismatchError, match=r"episode 0 was run with reset seed"):
        _run(records, run_seed=1)


@pytest.mark.parametrize("seed", [-1, -5, 1.5, True, "3"], ids=str)
def test_a_run_seed_must_be_a_whole_number(seed: Any) -> None:
    with pytest.raises(ValueError, match=r"seed must be an int >= 0"):
        episode_seed(seed, 0)
    with pytest.raises(ValueError, match=r"seed must be an int >= 0"):
        check_seed(seed)


# --- the CLI: exit status 2 with a message naming the file, line, field or option ---------------------------------
@pytest.fixture(scope="module")
def comparison(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``safe-nav compare --quick`` of ``random`` and ``adversarial`` on the unicycle."""
    out = tmp_path_factory.mktemp("compare")
    assert (
        main(["compare", "--quick", "--envs", "unicycle", "--methods", "random", "adversarial", "--out", str(out)]) == 0
    )
    return out


@pytest.fixture
def results(comparison: Path, tmp_path: Path) -> Path:
    out = tmp_path / "results"
    shutil.copytree(comparison, out)
    return out


def _folder(results: Path) -> Path:
    return results / "records" / "unicycle"


def _from_records(results: Path, *extra: str) -> int:
    return main(["compare", "--from-records", "--envs", "unicycle", "--out", str(results), *extra])


def test_from_records_reads_clean_records(results: Path) -> None:
    assert _from_records(results) == 0


def test_from_records_refuses_records_copied_under_another_name(
    results: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = _folder(results)
    shutil.copy(folder / "random.jsonl", folder / "random-cbf.jsonl")  # SAC -> SAC-CBF in the issue, sidecar-less
    assert _from_records(results) == 2
    assert "random-cbf.jsonl holds records but no sidecar" in capsys.readouterr().err
    shutil.copy(sidecar_path(folder / "random.jsonl"), sidecar_path(folder / "random-cbf.jsonl"))
    assert _from_records(results) == 2
    assert "method: was 'random', now 'random-CBF'" in capsys.readouterr().err
    assert _from_records(results, "--adopt-records") == 0  # explicitly adopted


@pytest.mark.parametrize(("edit", "field"), [POISONS[0], POISONS[2], POISONS[4]])
def test_from_records_reports_a_poisoned_line_and_exits_2_unless_accepted(
    results: Path, capsys: pytest.CaptureFixture[str], edit: Any, field: str
) -> None:
    path = _folder(results) / "adversarial.jsonl"
    _poison(path, 2, edit)
    assert _from_records(results) == 2
    err = capsys.readouterr().err
    assert f"{path}:2: field '{field}'" in err and "--accept-skipped" in err and "Traceback" not in err
    assert _from_records(results, "--accept-skipped") == 0
    assert f"{path}:2:" in capsys.readouterr().err  # still reported, as a warning


def test_from_records_reports_torn_and_conflicting_lines(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _folder(results) / "random.jsonl"
    first = json.loads(_lines(path)[0])
    with path.open("a") as fh:
        fh.write(json.dumps({**first, "cost": first["cost"] + 1}) + "\n" + '{"episode": 7, "se')
    assert _from_records(results) == 2
    err = capsys.readouterr().err
    assert f"conflict line {path}:1:" in err and f"conflict line {path}:3:" in err and f"torn line {path}:4:" in err


def test_from_records_names_a_corrupt_sidecar(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    meta = sidecar_path(_folder(results) / "random.jsonl")
    meta.write_text('{"agent": ')
    assert _from_records(results) == 2
    assert f"{meta} is not valid JSON" in capsys.readouterr().err


@pytest.mark.parametrize("which", ["records", "sidecar"])
def test_a_folder_where_a_records_file_belongs_is_named(
    results: Path, capsys: pytest.CaptureFixture[str], which: str
) -> None:
    path = _folder(results) / "random.jsonl"
    target = path if which == "records" else sidecar_path(path)
    target.unlink()
    target.mkdir()
    assert _from_records(results) == 2
    assert f"{target} cannot be read" in capsys.readouterr().err


def test_a_corrupt_execution_sidecar_is_named(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    execution = _folder(results) / "random.jsonl.execution.json"
    execution.write_text("{")
    assert _from_records(results) == 2
    assert f"{execution} is not valid JSON" in capsys.readouterr().err


def test_figures_refuse_poisoned_records_unless_accepted(results: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _folder(results) / "random.jsonl"
    _poison(path, 1, _set("cost", "NaN"))
    assert main(["figures", "--results", str(results)]) == 2
    assert f"{path}:1: field 'cost'" in capsys.readouterr().err


def test_evaluate_resume_heals_a_poisoned_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.jsonl"
    args = ["evaluate", "--env", "unicycle", "--agent", "random", "--episodes", "2", "--out", str(out)]
    assert main(args) == 0
    _poison(out, 1, _set("cost", math.nan))
    with pytest.warns(RecordsWarning, match=r"r\.jsonl:1: field 'cost'"):
        assert main(args) == 0
    assert sorted(load_records(out)) == [0, 1] and not scan_records(out).problems
    meta = json.loads(sidecar_path(out).read_text())
    assert (meta["method"], meta["task"]) == ("random", UNI)


def test_evaluate_into_another_methods_records_and_a_corrupt_sidecar(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.jsonl"
    base = ["evaluate", "--env", "unicycle", "--episodes", "1", "--out", str(out)]
    assert main([*base, "--agent", "random"]) == 0
    assert main([*base, "--agent", "adversarial"]) == 2
    assert "holds episodes of another run" in capsys.readouterr().err
    sidecar_path(out).write_text("garbage")
    assert main([*base, "--agent", "random"]) == 2
    assert f"{sidecar_path(out)} is not valid JSON" in capsys.readouterr().err
    assert main([*base, "--agent", "random", "--adopt-records"]) == 0


_SWEEP = ["sweep", "--env", "unicycle", "--method", "random", "--param", "p", "--values", "1"]


def _argparse_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    return capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["evaluate", "--env", "unicycle", "--agent", "random", "--seed", "-5"], "--seed"),
        (["evaluate", "--env", "unicycle", "--agent", "random", "--seed", "1.5"], "--seed"),
        (["compare", "--seed", "-1"], "--seed"),
        (["compare", "--seeds", "0,-1"], "--seeds"),
        (["compare", "--seeds", "0,0"], "--seeds"),
        ([*_SWEEP, "--seed", "-3"], "--seed"),
        (["figures", "--seed", "-2"], "--seed"),
        (["scaling", "--seed", "-2"], "--seed"),
        (["compare", "--episodes", "0"], "--episodes"),
        (["evaluate", "--env", "unicycle", "--agent", "random", "--workers", "-1"], "workers"),
    ],
    ids=["evaluate-seed", "evaluate-seed-float", "compare-seed", "compare-seeds", "compare-seeds-dup", "sweep-seed",
         "figures-seed", "scaling-seed", "episodes-0", "workers-negative"],
)  # fmt: skip
def test_bad_numbers_are_refused_naming_the_option(
    argv: list[str], option: str, capsys: pytest.CaptureFixture[str]
) -> None:
    err = _argparse_error(argv, capsys)
    assert option in err and "Traceback" not in err


@pytest.fixture
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "a_file"
    path.write_text("not a folder")
    return path


@pytest.mark.parametrize(
    ("command", "inside"),
    [
        (["compare", "--quick", "--out"], False),
        (["compare", "--quick", "--out"], True),
        ([*_SWEEP, "--out"], False),
        (["scaling", "--quick", "--out"], True),
        (["figures", "--results"], False),
        (["evaluate", "--env", "unicycle", "--agent", "random", "--out"], True),
    ],
    ids=["compare", "compare-below", "sweep", "scaling-below", "figures", "evaluate-below"],
)
def test_an_out_at_a_file_is_refused_naming_the_option(
    a_file: Path, command: list[str], inside: bool, capsys: pytest.CaptureFixture[str]
) -> None:
    target = a_file / "x.jsonl" if inside else a_file
    err = _argparse_error([*command, str(target)], capsys)
    option = "--results" if "--results" in command else "--out"
    assert f"argument {option}:" in err and "is a file, not a folder" in err


def test_evaluate_out_at_a_folder_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    err = _argparse_error(["evaluate", "--env", "unicycle", "--agent", "random", "--out", str(tmp_path)], capsys)
    assert "argument --out:" in err and "is a folder" in err


@pytest.fixture
def read_only(tmp_path: Path) -> Iterator[Path]:
    """A folder no file can be created in, even by root (``chattr +i``); skipped where neither works."""
    folder = tmp_path / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    immutable = False
    if os.access(folder, os.W_OK) and shutil.which("chattr"):
        immutable = subprocess.run(["chattr", "+i", str(folder)], capture_output=True, check=False).returncode == 0
    try:
        probe = folder / "probe"
        try:
            probe.touch()
        except OSError:
            pass
        else:
            probe.unlink()
            pytest.skip("cannot make a read-only folder here")
        yield folder
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)], check=False)
        folder.chmod(0o755)


@pytest.mark.parametrize(
    "command",
    [
        ["compare", "--quick", "--out"],
        ["evaluate", "--env", "unicycle", "--agent", "random", "--out"],
        [*_SWEEP, "--out"],
        ["scaling", "--quick", "--out"],
    ],
    ids=["compare", "evaluate", "sweep", "scaling"],
)
def test_an_out_in_a_read_only_folder_is_refused_naming_the_option(
    read_only: Path, command: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    err = _argparse_error([*command, str(read_only / "sub" / "r.jsonl")], capsys)
    assert "argument --out:" in err and f"cannot write in {read_only}" in err


# --- slow: a real kill of a writer, then a rerun that heals ---------------------------------------------------------
_TEARING_WRITER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import agents.harness.records as records
    from agents.harness.comparison import build, parse_method
    from agents.harness.episodes import evaluate

    path, torn_at = Path(sys.argv[1]), int(sys.argv[2])
    write = records.append_record

    def tearing(target, record):
        # Episode torn_at is written in two halves, each on disk; the writer is killed between them.
        if record.episode != torn_at:
            return write(target, record)
        line = records.json.dumps(records.asdict(record)) + "\\n"
        with target.open("a") as fh:
            fh.write(line[: len(line) // 2])
            fh.flush()
            records.os.fsync(fh.fileno())
        path.with_name("torn").touch()
        time.sleep(600)

    records.append_record = tearing
    import agents.harness.episodes as episodes
    episodes.append_record = tearing
    agent, env = build(parse_method("random"), "SafeNav/Unicycle-v0")
    evaluate(agent, env, int(sys.argv[3]), 0, jsonl_path=path)
    """
)


@pytest.mark.slow
def test_a_writer_killed_mid_line_leaves_a_torn_line_that_a_rerun_heals(tmp_path: Path, clean: Path) -> None:
    path, script = tmp_path / "random.jsonl", tmp_path / "writer.py"
    script.write_text(_TEARING_WRITER)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[3]), *sys.path])}
    writer = subprocess.Popen([sys.executable, str(script), str(path), "2", str(EPISODES)], env=env)
    try:
        deadline = time.monotonic() + 300
        while not (tmp_path / "torn").exists():
            assert writer.poll() is None, "the writer ended before tearing its line"
            assert time.monotonic() < deadline, "the writer never reached its torn line"
            time.sleep(0.05)
        writer.send_signal(signal.SIGKILL)
        assert writer.wait(timeout=60) == -signal.SIGKILL
    finally:
        if writer.poll() is None:
            writer.kill()
    assert not path.read_text().endswith("\n")
    (problem,) = scan_records(path).problems
    assert (problem.line, problem.kind) == (3, "torn")
    with pytest.warns(RecordsWarning, match=r"random\.jsonl:3: cut short"):
        assert _run(path) == [2]  # exactly the torn episode runs again
    healed, reference = load_records(path), load_records(clean)
    assert [_strip(healed[i]) for i in range(EPISODES)] == [_strip(reference[i]) for i in range(EPISODES)]
    assert len(_lines(path)) == EPISODES and not scan_records(path).problems
    assert _run(path) == []  # and nothing is left to run
