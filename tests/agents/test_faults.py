"""Fault suite of the policy loader: damaged, foreign and misplaced policy files, each a named ``PolicyFileError``.

The cases of issue 27: a truncated or garbage policy file, a SAC file loaded as PPO, a
policy for another task (refused at load, not at the first ``act``), a missing policy
directory, a corrupt manifest or run directory. Every error is a ``ValueError`` subclass
whose message names the file (or directory) and what is wrong; assertions are on the type
and those names.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest

import safe_nav_envs  # noqa: F401 - registers the envs
from agents.policy import (
    MANIFEST,
    PolicyAgent,
    PolicyFileError,
    PolicySpec,
    _policies_dir,
    list_policies,
    load_policy,
    load_policy_file,
    load_run,
)

UNI, QUAD = "SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"
SHIPPED = {(e["algo"], e["env_id"], bool(e["shielded"])): e for e in list_policies()}


def _file(algo: str, env_id: str) -> Path:
    return _policies_dir(None) / SHIPPED[(algo, env_id, False)]["file"]


def _spec(algo: str, env_id: str) -> PolicySpec:
    return PolicySpec.from_dict(SHIPPED[(algo, env_id, False)]["transform"])


@pytest.fixture(scope="module")
def damaged(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of damaged copies of the shipped unicycle SAC policy."""
    folder = tmp_path_factory.mktemp("damaged")
    data = _file("sac", UNI).read_bytes()
    (folder / "truncated.pt").write_bytes(data[: len(data) // 2])
    (folder / "cut_at_the_end.pt").write_bytes(data[:-100])
    (folder / "garbage.pt").write_bytes(b"not a policy " * 50)
    (folder / "empty.pt").write_bytes(b"")
    (folder / "a_folder.pt").mkdir()
    return folder


@pytest.mark.parametrize("name", ["truncated.pt", "cut_at_the_end.pt", "garbage.pt", "empty.pt", "a_folder.pt"])
def test_a_damaged_policy_file_is_named(damaged: Path, name: str) -> None:
    env = gym.make(UNI)
    with pytest.raises(PolicyFileError, match=rf"policy file {damaged / name} "):
        load_policy_file(damaged / name, "sac", _spec("sac", UNI), env=env)


def test_a_missing_policy_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(PolicyFileError, match=rf"policy file {tmp_path / 'nope.pt'} does not exist"):
        load_policy_file(tmp_path / "nope.pt", "sac", _spec("sac", UNI))


@pytest.mark.parametrize(("stored", "asked"), [("sac", "ppo"), ("ppo", "sac"), ("sac", "td3")])
def test_a_policy_of_another_algorithm_names_both(stored: str, asked: str) -> None:
    path = _file(stored, UNI)
    with pytest.raises(PolicyFileError, match=rf"{path.name} is a {stored.upper()} policy, not {asked.upper()}"):
        load_policy_file(path, asked, _spec(stored, UNI), env=gym.make(UNI))


@pytest.mark.parametrize(
    ("stored", "env_id", "spec_of", "names"),
    [
        (QUAD, UNI, UNI, r"acts with shape \(2,\), the task's input has shape \(1,\) \(env SafeNav/Unicycle-v0\)"),
        (QUAD, UNI, QUAD, r"observes shape \(11,\).*\(8,\) \(env SafeNav/Unicycle-v0\): a policy for another task"),
        (UNI, QUAD, QUAD, r"acts with shape \(1,\), the task's input has shape \(2,\)"),
        (QUAD, UNI, None, r"acts with shape \(2,\).*\(1,\)"),
    ],
    ids=["quad-on-uni", "quad-on-uni-own-spec", "uni-on-quad", "quad-no-env"],
)
def test_a_policy_for_another_task_is_refused_at_load(
    stored: str, env_id: str, spec_of: str | None, names: str
) -> None:
    path = _file("sac", stored)
    spec = _spec("sac", spec_of or env_id)
    env = None if spec_of is None else gym.make(env_id)
    with pytest.raises(PolicyFileError, match=rf"policy file {path} {names}"):
        load_policy_file(path, "sac", spec, env=env)


def test_the_shipped_policies_still_load_and_act(tmp_path: Path) -> None:
    for (algo, env_id, _), entry in SHIPPED.items():
        env = gym.make(env_id)
        agent = load_policy(algo, env_id, shielded=bool(entry["shielded"]), env=env)
        obs, info = env.reset(seed=0)
        assert isinstance(agent, PolicyAgent) and env.action_space.contains(agent.act(obs, info))


def _directory_with(tmp_path: Path, manifest: Any) -> Path:
    (tmp_path / MANIFEST).write_text(manifest if isinstance(manifest, str) else json.dumps(manifest))
    return tmp_path


#: ``(make the policy directory in tmp_path, the loader's error, what it must name)``.
DIRECTORIES: list[Any] = [
    pytest.param(lambda t: t / "missing", PolicyFileError, "policy directory {t}/missing does not exist", id="missing"),
    pytest.param(lambda t: _directory_with(t, "{"), PolicyFileError, "{t}/manifest.json is not valid JSON", id="json"),
    pytest.param(lambda t: _directory_with(t, []), PolicyFileError, "must be a JSON object with policies", id="array"),
    pytest.param(lambda t: _directory_with(t, {"format": 2}), PolicyFileError, "missing policies", id="no-list"),
    pytest.param(
        lambda t: _directory_with(t, {"policies": {"a": 1}}), PolicyFileError, "'policies' must be a list", id="dict"
    ),
    pytest.param(
        lambda t: _directory_with(t, {"policies": [{"algo": "sac"}]}),
        PolicyFileError,
        r"policies\[0\] lacks file",
        id="entry",
    ),
    pytest.param(lambda t: t, KeyError, r"available: \[\] \({t} has no manifest.json\)", id="no-manifest"),
]


@pytest.mark.parametrize(("make", "error", "names"), DIRECTORIES)
def test_a_bad_policy_directory_is_named(tmp_path: Path, make: Callable[[Path], Path], error: type, names: str) -> None:
    directory = make(tmp_path)
    with pytest.raises(error, match=names.format(t=tmp_path)):
        load_policy("sac", UNI, directory=directory)


def test_a_manifest_entry_whose_file_is_gone_is_named(tmp_path: Path) -> None:
    entry = SHIPPED[("sac", UNI, False)]
    _directory_with(tmp_path, {"format": 2, "policies": [entry]})
    with pytest.raises(PolicyFileError, match=rf"policy file {tmp_path / entry['file']} does not exist"):
        load_policy("sac", UNI, directory=tmp_path)
    shutil.copy(_file("sac", QUAD), tmp_path / entry["file"])  # the wrong task's file under the right name
    with pytest.raises(PolicyFileError, match=r"a policy for another task"):
        load_policy("sac", UNI, directory=tmp_path, env=gym.make(UNI))


def _run_dir(tmp_path: Path, env_id: str = UNI, config: Any = None) -> Path:
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(_file("sac", env_id), run / "policy.pt")
    entry = SHIPPED[("sac", env_id, False)]
    body = {"algo": "sac", "env_id": env_id, "transform": entry["transform"]} if config is None else config
    (run / "config.json").write_text(body if isinstance(body, str) else json.dumps(body))
    return run


def test_a_run_directory_loads_and_its_faults_are_named(tmp_path: Path) -> None:
    assert isinstance(load_run(_run_dir(tmp_path), env=gym.make(UNI)), PolicyAgent)
    with pytest.raises(PolicyFileError, match=rf"run {tmp_path / 'run'} trained a policy for {UNI}, env is {QUAD}"):
        load_run(tmp_path / "run", env=gym.make(QUAD))
    with pytest.raises(PolicyFileError, match=rf"run directory {tmp_path / 'nowhere'} does not exist"):
        load_run(tmp_path / "nowhere")


@pytest.mark.parametrize(
    ("config", "names"),
    [
        ("{", "config.json is not valid JSON"),
        ({"algo": "sac"}, "config.json must be a JSON object with algo, transform; missing transform"),
        ({"algo": "sac", "transform": {"action_low": [1.0]}}, "config.json: bad transform"),
    ],
    ids=["json", "no-transform", "bad-transform"],
)
def test_a_corrupt_run_config_is_named(tmp_path: Path, config: Any, names: str) -> None:
    with pytest.raises(PolicyFileError, match=names):
        load_run(_run_dir(tmp_path, config=config))


def test_the_cli_names_a_damaged_shipped_policy(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``safe-nav evaluate --agent sac`` with a damaged policy file: exit status 2 naming the file, no traceback."""
    from agents.harness.cli import main

    shutil.copytree(_policies_dir(None), tmp_path / "policies")
    target = tmp_path / "policies" / SHIPPED[("sac", UNI, False)]["file"]
    target.write_bytes(target.read_bytes()[:1000])
    monkeypatch.setattr("agents.policy._policies_dir", lambda directory: Path(directory or tmp_path / "policies"))
    assert main(["evaluate", "--env", "unicycle", "--agent", "sac", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert f"policy file {target} cannot be loaded as a SAC policy" in err and "Traceback" not in err
