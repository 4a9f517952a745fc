"""scripts/benchmark_gmpc_native.py: a --quick run's JSON (in process) and its refused options."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest


@pytest.fixture(scope="module")
def bench(load_script: Callable[[str], ModuleType]) -> ModuleType:
    """The script as a module (its ``main`` runs in this process)."""
    return load_script("benchmark_gmpc_native.py")


def test_a_quick_run_writes_both_backends_and_their_pairing(bench: ModuleType, tmp_path: Path) -> None:
    out = tmp_path / "native.json"
    returned = bench.main(["--episodes", "1", "--quick", "--tasks", "unicycle", "--json", str(out)])
    data = json.loads(out.read_text())
    assert data["episodes"] == 1 and set(returned) == set(data)
    uni = data["unicycle"]
    assert uni["equality"]["value_rel"] < 1e-10 and uni["equality"]["grad_rel"] < 1e-10
    for key, backend in (("gmpc_torch", "torch"), ("gmpc_native", "native")):
        assert uni[key]["backend"] == backend  # each row on the backend it names, whatever the default
        assert uni[key]["steps"] > 0 and uni[key]["median_ms"] > 0 and uni[key]["safety_rate"] == 100.0
    paired = uni["gmpc_paired"]
    assert paired["episodes_differing"] in (0, 1) and abs(paired["cost_diff_rel_pct"]) < 1.0
    assert "mppi_torch" not in uni and "first_use" not in uni  # --quick leaves them out


@pytest.mark.parametrize("argv", [["--episodes", "0"], ["--tasks", "nosuch"], ["--tasks", ""]])
def test_bad_options_exit_with_status_2(bench: ModuleType, argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
