"""Ray scale-out against a real local Ray cluster with 2 workers: parallel equals serial, failures, resume."""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.base import Agent
from agents.harness import distributed
from agents.harness.cli import main
from agents.harness.comparison import build, parse_method
from agents.harness.distributed import EpisodeFailedError, Execution, run
from agents.harness.experiments import experiment_for
from agents.harness.records import EpisodeRecord, episode_seed, load_records
from agents.harness.scaling import ScalingConfig, run_scaling
from safe_nav_envs import profiles

ray = pytest.importorskip("ray")

TIMING = {"agent_times", "step_times", "filter_times"}
UNICYCLE = "SafeNav/Unicycle-v0"


def _untimed(records: list[EpisodeRecord]) -> list[dict[str, Any]]:
    return [{k: v for k, v in dataclasses.asdict(r).items() if k not in TIMING} for r in records]


def _factory() -> Any:
    return functools.partial(build, parse_method("random-CBF"), UNICYCLE)


class _Failing:
    """The random-CBF agent, but ``act`` fails on one episode: raises, or kills its process once (a dead worker)."""

    def __init__(self, inner: Agent, bad_seed: int, how: str, marker: str | None) -> None:
        self.inner, self.bad_seed, self.how, self.marker = inner, bad_seed, how, marker
        self.seed: int | None = None

    def reset(self, seed: int | None = None) -> None:
        self.seed = seed
        self.inner.reset(seed=seed)

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        if self.seed == self.bad_seed:
            if self.how == "raise":
                raise ValueError("the planner diverged")
            if self.marker is not None and not os.path.exists(self.marker):
                Path(self.marker).touch()
                os._exit(1)  # the worker process dies mid-chunk, once
        return self.inner.act(obs, info)


def _failing_factory(bad_episode: int, how: str, marker: str | None = None) -> tuple[Any, Any]:
    agent, env = build(parse_method("random-CBF"), UNICYCLE)
    return _Failing(agent, episode_seed(0, bad_episode), how, marker), env


_HELD_DRIVER = """
import sys, time
from pathlib import Path

from agents.harness.comparison import build, parse_method
from agents.harness.distributed import Execution, run
from agents.harness.records import episode_seed

HOLD = Path(sys.argv[2])
HELD = {episode_seed(0, i) for i in range(4, 8)}


class Held:
    \"\"\"random-CBF, but episodes 4-7 wait while the HOLD file exists (the driver is killed meanwhile).\"\"\"

    def __init__(self, inner):
        self.inner = inner

    def reset(self, seed=None):
        while seed in HELD and HOLD.exists():
            time.sleep(0.05)
        self.inner.reset(seed=seed)

    def act(self, obs, info):
        return self.inner.act(obs, info)


def factory():
    agent, env = build(parse_method("random-CBF"), "SafeNav/Unicycle-v0")
    return Held(agent), env


run(factory, 8, 0, execution=Execution(workers=2, chunk_size=1), jsonl_path=sys.argv[1])
"""


@pytest.fixture(scope="module")
def cluster() -> Iterator[None]:
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    distributed._POOL = None
    ray.shutdown()


@pytest.mark.slow
def test_parallel_records_equal_serial_whatever_the_chunks(cluster: None, tmp_path: Path) -> None:
    serial = run(_factory(), 8, 0, jsonl_path=tmp_path / "serial.jsonl")
    for chunk in (1, 3):
        path = tmp_path / f"chunk{chunk}.jsonl"
        parallel = run(_factory(), 8, 0, execution=Execution(workers=2, chunk_size=chunk), jsonl_path=path)
        assert _untimed(parallel.records) == _untimed(serial.records)
        assert sorted(load_records(path)) == list(range(8))
        assert '"workers": 2' in (tmp_path / f"chunk{chunk}.jsonl.execution.json").read_text()


@pytest.mark.slow
def test_a_parallel_run_resumes_a_serial_one(cluster: None, tmp_path: Path) -> None:
    path = tmp_path / "records.jsonl"
    first = run(_factory(), 3, 0, jsonl_path=path)
    more = run(_factory(), 6, 0, execution=Execution(workers=2), jsonl_path=path)
    assert _untimed(more.records[:3]) == _untimed(first.records)
    assert _untimed(more.records) == _untimed(run(_factory(), 6, 0).records)


@pytest.mark.slow
def test_an_exception_names_the_episode_and_keeps_the_others(cluster: None, tmp_path: Path) -> None:
    path = tmp_path / "records.jsonl"
    factory = functools.partial(_failing_factory, 3, "raise")
    with pytest.raises(EpisodeFailedError, match=r"episode 3 raised in a Ray worker(.|\n)*the planner diverged"):
        run(factory, 8, 0, execution=Execution(workers=2, chunk_size=2), jsonl_path=path)
    assert sorted(load_records(path)) == [0, 1, 2, 4, 5, 6, 7]


@pytest.mark.slow
def test_a_killed_worker_is_restarted_and_its_chunk_run_again(cluster: None, tmp_path: Path) -> None:
    marker = tmp_path / "killed-once"
    factory = functools.partial(_failing_factory, 2, "exit", str(marker))
    done = run(factory, 6, 0, execution=Execution(workers=2, chunk_size=2), jsonl_path=tmp_path / "r.jsonl")
    assert marker.exists()  # the worker did die
    assert _untimed(done.records) == _untimed(run(_factory(), 6, 0).records)


def test_without_ray_workers_says_how_to_install(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No cluster: ``import ray`` fails before any is needed (the default tier starts none)."""
    monkeypatch.setattr(distributed, "_POOL", None)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    args = ["evaluate", "--env", "unicycle", "--agent", "random", "--cbf", "--episodes", "1", "--workers", "2"]
    assert main([*args, "--out", str(tmp_path / "r.jsonl")]) == 2


def test_execution_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="workers"):
        Execution(workers=-1)
    with pytest.raises(ValueError, match="chunk_size"):
        Execution(workers=2, chunk_size=0)
    with pytest.raises(ValueError, match="address needs workers"):
        Execution(address="auto")
    assert Execution(workers=2).chunks(list(range(10))) == [[0, 1], [2, 3], [4, 5], [6, 7], [8, 9]]


@pytest.mark.slow
def test_the_scaling_study_runs_on_workers(cluster: None, tmp_path: Path) -> None:
    """``safe-nav scaling --workers``: the same rows (all but the timing) as the serial study."""
    profile = next(p for p in profiles() if experiment_for(p).scaling is not None)
    config = ScalingConfig(methods=("GMPC", "MPPI-CBF"), ladder=False, quick=True, out=str(tmp_path / "serial"))
    serial, _ = run_scaling(profile, config, log=lambda _: None)
    parallel_config = dataclasses.replace(config, out=str(tmp_path / "parallel"))
    parallel, _ = run_scaling(profile, parallel_config, log=lambda _: None, execution=Execution(workers=2))
    assert len(parallel) == len(serial) == 4  # 2 values x 2 methods
    for a, b in zip(serial, parallel, strict=True):
        assert (a.value, a.nx, a.method, a.samples) == (b.value, b.nx, b.method, b.samples)
        assert (a.summary.cost_safe, a.summary.safety_rate) == (b.summary.cost_safe, b.summary.safety_rate)
    with pytest.raises(ValueError, match="num_envs"):
        run_scaling(profile, dataclasses.replace(config, num_envs=2), execution=Execution(workers=2))


@pytest.mark.slow
def test_the_records_say_where_their_times_were_measured(cluster: None, tmp_path: Path) -> None:
    """``safe-nav compare --workers 2``: the rows run in workers say so in their records' sidecars, serial ones not.

    The table's time column reads them (``test_cli.py::test_the_time_column_says_where_it_was_measured``).
    """
    base = ["compare", "--envs", "unicycle", "--episodes", "2", "--eager", "--out", str(tmp_path)]
    records = tmp_path / "records" / "unicycle"
    assert main([*base, "--methods", "random-CBF"]) == 0
    assert not list(records.glob("*.execution.json"))
    assert main([*base, "--methods", "random-CBF", "adversarial-CBF", "--workers", "2"]) == 0
    # random-CBF's two episodes were already serial: only adversarial-CBF's ran in the workers.
    assert [p.name for p in records.glob("*.execution.json")] == ["adversarial-cbf.jsonl.execution.json"]
    where = json.loads((records / "adversarial-cbf.jsonl.execution.json").read_text())
    assert (where["workers"], where["threads_per_worker"]) == (2, 1)
    rows = {r["method"]: r for r in csv.DictReader((tmp_path / "table.csv").open())}
    assert set(rows) == {"random-CBF", "adversarial-CBF"} and all(r["n_episodes"] == "2" for r in rows.values())


@pytest.mark.slow
def test_killing_the_driver_loses_nothing(tmp_path: Path) -> None:
    """A parallel run's driver killed mid-run (with its local cluster), then run again, completes.

    Last in the module, after this process started its own Ray instance (the ``cluster`` fixture):
    the driver subprocesses start theirs beside it (``ray.init(address="local")``), whatever the order.
    Episodes 4-7 wait while a hold file exists, so the kill lands when exactly episodes 0-3 are
    finished, whatever the machine's speed. The finished records survive, the rerun runs only the
    rest, and the records equal a serial run's.
    """
    path, hold, script = tmp_path / "records.jsonl", tmp_path / "hold", tmp_path / "driver.py"
    script.write_text(_HELD_DRIVER)
    hold.touch()
    cmd = [sys.executable, str(script), str(path), str(hold)]
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        if path.exists() and len(path.read_text().splitlines()) >= 4:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = load_records(path)
    assert sorted(kept) == [0, 1, 2, 3]
    hold.unlink()
    again = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    final = load_records(path)
    assert sorted(final) == list(range(8))
    assert all(dataclasses.asdict(final[i]) == dataclasses.asdict(kept[i]) for i in kept)  # not run again
    serial = run(_factory(), 8, 0).records
    assert _untimed([final[i] for i in range(8)]) == _untimed(serial)
