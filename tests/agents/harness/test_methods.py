"""The method registry: names parsed against the registered kinds, and a new row registered from here.

The new row is one :func:`register_agent_kind` call in this file (no edit of the package), and
``safe-nav compare --quick`` runs it, unfiltered and behind the default filter, into the table's
CSV and the records (issue 24, item 2).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.harness import cli
from agents.harness.figures import method_panel, method_style
from agents.harness.methods import (
    AgentKind,
    KindStyle,
    Method,
    agent_kind,
    agent_kinds,
    config_class,
    method_names,
    parse_method,
    register_agent_kind,
    unregister_agent_kind,
)
from safe_nav_envs import TaskProfile


class _Coast:
    """A controller of the test's own: the zero input, every step."""

    def __init__(self, nu: int) -> None:
        self.nu = nu

    def reset(self, seed: int | None = None) -> None:
        del seed

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        del obs, info
        return np.zeros(self.nu)


def _make_coast(env: Any, config: Any, method: Method, profile: TaskProfile) -> _Coast:
    assert config is None and method.agent == "coast"
    return _Coast(env.unwrapped.task.nu)


COAST = AgentKind(
    "coast",
    "COAST",
    "planner",
    _make_coast,
    batched=False,
    style=KindStyle("*", {(False, False): "#123456", (True, False): "#654321"}),
)


@pytest.fixture
def coast() -> Iterator[AgentKind]:
    kind = register_agent_kind(COAST)
    yield kind
    unregister_agent_kind("coast")


def test_the_shipped_names_parse_as_before() -> None:
    known = {
        "gmpc-cbf": ("GMPC-CBF", "gmpc", True, False, False, False),
        "SAC-shielded-HOCBF": ("SAC-shielded-HOCBF", "sac", True, True, True, False),
        "mppi-rcbf": ("MPPI-RCBF", "mppi", True, False, False, True),
        "random": ("random", "random", False, False, False, False),
        "ipopt": ("IPOPT", "ipopt", False, False, False, False),
    }
    for name, fields in known.items():
        m = parse_method(name)
        assert (m.name, m.agent, m.filtered, m.shielded, m.explicit_barriers, m.robust) == fields
    assert method_names()[:4] == ["GMPC", "GMPC-HOCBF", "GMPC-CBF", "GMPC-RCBF"]
    assert {"SAC-shielded-CBF", "PPO-RCBF", "adversarial-CBF", "hold_random"} <= set(method_names())
    assert config_class(parse_method("sac")) is None and config_class(parse_method("gmpc")).__name__ == "GMPCConfig"
    assert not agent_kind("ppo").batched and agent_kind("mppi").batched and agent_kind("random").family == "stress"


def test_the_unfiltered_counterpart_is_the_same_agent_without_its_filter() -> None:
    known = {
        "GMPC-CBF": "GMPC",
        "MPPI-HOCBF": "MPPI",
        "PPO-RCBF": "PPO",
        "SAC-shielded-CBF": "SAC-shielded",
        "random-HOCBF": "random",
        "SAC-shielded": "SAC-shielded",
    }
    for name, base in known.items():
        unfiltered = parse_method(name).without_filter
        assert unfiltered == parse_method(base) and not unfiltered.filtered


def test_the_old_name_of_explicit_barriers_still_reads_with_a_warning() -> None:
    with pytest.warns(DeprecationWarning, match="explicit_barriers"):
        assert parse_method("GMPC-HOCBF").paper_barriers


@pytest.mark.parametrize(
    ("name", "match"),
    [("GMPC-shielded", "only RL policies"), ("nothing-CBF", "unknown method 'nothing-CBF'"), ("a-b-c", "unknown")],
)
def test_bad_names_are_refused_naming_them(name: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_method(name)


def test_a_kind_is_validated_and_a_clash_refused() -> None:
    with pytest.raises(ValueError, match="key"):
        AgentKind("Bad Key", "X", "planner", _make_coast)
    with pytest.raises(ValueError, match="family"):
        AgentKind("x", "X", "robot", _make_coast)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="display"):
        AgentKind("x", "X-Y", "planner", _make_coast)
    with pytest.raises(ValueError, match="already registered"):
        register_agent_kind(AgentKind("gmpc", "GMPC2", "planner", _make_coast))
    with pytest.raises(ValueError, match="no agent kind 'nothing'"):
        unregister_agent_kind("nothing")


def test_a_registered_kind_parses_draws_and_lists(coast: AgentKind) -> None:
    assert parse_method("coast-cbf") == Method("COAST-CBF", "coast", True)
    assert {"COAST", "COAST-HOCBF", "COAST-CBF", "COAST-RCBF"} <= set(method_names())
    assert coast in agent_kinds()
    assert method_style("COAST").color == "#123456" and method_style("COAST-CBF").marker == "*"
    assert method_panel("COAST-CBF") == "planners"


def test_a_row_registered_here_runs_through_compare_quick(coast: AgentKind, tmp_path: Path) -> None:
    out = tmp_path / "results"
    argv = ["compare", "--quick", "--envs", "unicycle", "--methods", "COAST", "COAST-CBF", "--out", str(out)]
    assert cli.main(argv) == 0
    with open(out / "table.csv") as fh:
        rows = {r["method"]: r for r in csv.DictReader(fh)}
    assert set(rows) == {"COAST", "COAST-CBF"}
    assert all(r["task"] == "unicycle" and r["n_episodes"] == "2" for r in rows.values())
    assert float(rows["COAST-CBF"]["safety_rate"]) == 100.0  # the default filter holds whatever the nominal
    records = [json.loads(line) for line in (out / "records" / "unicycle" / "coast-cbf.jsonl").read_text().splitlines()]
    assert [r["episode"] for r in records] == [0, 1]
    sidecar = json.loads((out / "records" / "unicycle" / "coast-cbf.jsonl.meta.json").read_text())
    assert sidecar["method"] == "COAST-CBF"
