"""Smoke test of scripts/quadrotor_profiles.py (few states, imported: its ``run``)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "quadrotor_profiles.py"


def test_small_run_reports_every_profile_and_the_union() -> None:
    spec = importlib.util.spec_from_file_location("quadrotor_profiles", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["quadrotor_profiles"] = module
    spec.loader.exec_module(module)
    out = module.run(module.ProfilesConfig(set_states=200, set_steps=60, states=300))
    for name in ("brake", "firm_vertical", "gentle"):
        assert out[name]["rise"] <= 1e-10 and out[name]["drift"] < 0.08
    union, primary = out["all (the union)"], out["brake alone"]
    assert all(union[k] >= primary[k] for k in primary)
