"""BackupSpec and ParameterBox: the grid of parameter points, the derived gains, and every bad field named."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
import pytest
import torch

from wrappers import BackupSpec, ParameterBox, ParameterCase, StepModel

DT = 0.1


def _f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)


def _g(x: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(x[..., 1])
    return torch.stack((zero, zero + 1.0), -1).unsqueeze(-1)


def _step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    v = x[..., 1] + DT * u[..., 0]
    return torch.stack((x[..., 0] + DT * v, v), -1)


def _brake(x: torch.Tensor) -> torch.Tensor:
    return -torch.tanh(x[..., 1:2] / 0.2)


def _wall(x: torch.Tensor) -> torch.Tensor:
    return 1.0 - x[..., 0]


def _at_rest(x: torch.Tensor) -> torch.Tensor:
    return 1e-3 - x[..., 1]


def _spec(**kw: object) -> BackupSpec:
    args: dict[str, object] = {"controller": _brake, "safety": _wall, "terminal": _at_rest, "dt": DT, "steps": 20}
    args.update(kw)
    return BackupSpec(**args)  # type: ignore[arg-type]


def _case(point: Mapping[str, float]) -> ParameterCase:
    return ParameterCase(StepModel.integrate(_f, _g, DT, "euler"))


# --- ParameterBox -----------------------------------------------------------------------------------------------------
def test_parameter_box_points_are_the_grid_with_the_vertices_first_and_last() -> None:
    """Known answer: ``grid`` values per parameter (``linspace(low, high, grid)``), every combination, in ``low``'s
    order of names; a degenerate axis (``low == high``) gives one value; ``grid = 2`` gives the ``2^k`` vertices."""
    box = ParameterBox({"mass": 0.8, "drag": 0.0}, {"drag": 0.5, "mass": 1.2})
    assert box.names == ("mass", "drag") and box.grid == 2
    assert box.points() == [
        {"mass": 0.8, "drag": 0.0},
        {"mass": 0.8, "drag": 0.5},
        {"mass": 1.2, "drag": 0.0},
        {"mass": 1.2, "drag": 0.5},
    ]
    three = ParameterBox({"a": 0.0, "b": 2.0}, {"a": 1.0, "b": 2.0}, grid=3)
    assert three.points() == [{"a": 0.0, "b": 2.0}, {"a": 0.5, "b": 2.0}, {"a": 1.0, "b": 2.0}]
    assert len(ParameterBox({"a": 0.0, "b": 0.0, "c": 0.0}, {"a": 1.0, "b": 1.0, "c": 1.0}, grid=4).points()) == 64
    ints = ParameterBox({"k": np.int64(1)}, {"k": np.float32(2.0)})  # numpy numbers are numbers
    assert ints.low == {"k": 1.0} and ints.high == {"k": 2.0}


@pytest.mark.parametrize(
    ("low", "high", "grid", "match"),
    [
        ({}, {}, 2, "ParameterBox needs at least one parameter"),
        ({"m": 1.2}, {"m": 0.8}, 2, r"ParameterBox is inverted for 'm': low 1.2 > high 0.8"),
        ({"m": 0.8, "J": 0.5}, {"m": 1.2, "J": 0.4}, 2, r"inverted for 'J'"),
        ({"m": 0.8}, {"mass": 1.2}, 2, r"must name the same parameters, got \['m'\] and \['mass'\]"),
        ({"m": 0.8, "J": 0.1}, {"m": 1.2}, 2, "must name the same parameters"),
        ({"m": 0.8}, {"m": 1.2}, 1, "ParameterBox.grid must be an int >= 2, got 1"),
        ({"m": 0.8}, {"m": 1.2}, 0, "ParameterBox.grid must be an int >= 2"),
        ({"m": 0.8}, {"m": 1.2}, 2.5, "ParameterBox.grid must be an int >= 2"),
        ({"m": 0.8}, {"m": 1.2}, True, "ParameterBox.grid must be an int >= 2"),
        ({"m": math.nan}, {"m": 1.2}, 2, r"ParameterBox.low\['m'\] must be finite"),
        ({"m": 0.8}, {"m": math.inf}, 2, r"ParameterBox.high\['m'\] must be finite"),
        ({"m": "0.8"}, {"m": 1.2}, 2, r"ParameterBox.low\['m'\] must be a number"),
        ([("m", 0.8)], {"m": 1.2}, 2, "must be mappings"),
    ],
)
def test_bad_parameter_boxes_are_refused_naming_the_problem(
    low: object, high: object, grid: object, match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        ParameterBox(low, high, grid)  # type: ignore[arg-type]


# --- BackupSpec -------------------------------------------------------------------------------------------------------
def test_spec_derived_values() -> None:
    """``horizon = steps dt``; ``sample_steps`` every ``sample_every``-th step; the discrete gain defaults to
    ``min(1, alpha dt)``; ``"auto"`` resolves by whether ``f, g`` are known; ``step_error`` is stored as floats."""
    spec = _spec(steps=20, sample_every=5, alpha=4.0)
    assert spec.horizon == pytest.approx(2.0) and spec.sample_steps == (5, 10, 15, 20)
    assert spec.discrete_gamma == pytest.approx(0.4)
    assert _spec(alpha=50.0).discrete_gamma == 1.0 and _spec(gamma=0.25).discrete_gamma == 0.25
    assert spec.condition_form(True) == "continuous" and spec.condition_form(False) == "discrete"
    assert _spec(conditions="discrete").condition_form(True) == "discrete"
    assert _spec(step_error=np.array([1e-3, 0.0])).step_error == (1e-3, 0.0)
    assert spec.cases(StepModel.integrate(_f, _g, DT))[0][0] == {}


@pytest.mark.parametrize("gamma", [0.0, -0.1, 1.0 + 1e-9, 1.5, math.nan, math.inf, "0.5"])
def test_gamma_outside_zero_one_is_refused(gamma: object) -> None:
    with pytest.raises(ValueError, match="gamma"):
        _spec(gamma=gamma)


def test_gamma_one_is_allowed() -> None:
    assert _spec(gamma=1.0).gamma == 1.0


def test_continuous_conditions_need_f_and_g() -> None:
    with pytest.raises(ValueError, match=r"conditions='continuous' needs a model with f and g"):
        _spec(model=StepModel.from_step(_step, DT), conditions="continuous")
    _spec(model=StepModel.from_step(_step, DT, f=_f, g=_g), conditions="continuous")  # with f, g it is fine
    with pytest.raises(ValueError, match="conditions='continuous' needs the continuous-time f and g"):
        _spec(conditions="continuous").condition_form(False)
    with pytest.raises(ValueError, match="conditions must be 'auto', 'continuous' or 'discrete', got 'exact'"):
        _spec(conditions="exact")


@pytest.mark.parametrize("model_dt", [0.05, 0.1 + 1e-9, 0.2])
def test_dt_differing_from_the_models_is_refused(model_dt: float) -> None:
    with pytest.raises(ValueError, match=rf"dt \(0.1\) must equal model.dt \({model_dt}\)"):
        _spec(model=StepModel.from_step(_step, model_dt))


def test_model_must_be_a_step_model() -> None:
    with pytest.raises(ValueError, match="model must be a StepModel, got function"):
        _spec(model=_step)


@pytest.mark.parametrize("error", [[-1e-3, 0.0], [math.nan, 0.0], [math.inf, 0.0], []])
def test_negative_non_finite_or_empty_step_error_is_refused(error: list[float]) -> None:
    with pytest.raises(ValueError, match="step_error must hold finite entries >= 0"):
        _spec(step_error=error)


def test_parameters_and_at_parameters_come_together() -> None:
    box = ParameterBox({"m": 0.8}, {"m": 1.2})
    with pytest.raises(ValueError, match=r"pass parameters .* and at_parameters .* together"):
        _spec(parameters=box)
    with pytest.raises(ValueError, match=r"pass parameters .* and at_parameters .* together"):
        _spec(at_parameters=_case)
    with pytest.raises(ValueError, match="parameters must be a ParameterBox, got dict"):
        _spec(parameters={"m": (0.8, 1.2)}, at_parameters=_case)
    with pytest.raises(ValueError, match="at_parameters must be a callable"):
        _spec(parameters=box, at_parameters="case")


def test_cases_name_the_point_whose_case_is_bad() -> None:
    """``cases`` evaluates ``at_parameters`` at every grid point; a bad return names the point."""
    box = ParameterBox({"m": 0.8}, {"m": 1.2})
    good = _spec(parameters=box, at_parameters=_case).cases(StepModel.integrate(_f, _g, DT))
    assert [p for p, _ in good] == [{"m": 0.8}, {"m": 1.2}]
    bad_type = _spec(parameters=box, at_parameters=lambda p: StepModel.integrate(_f, _g, DT))
    with pytest.raises(ValueError, match=r"at_parameters\(\{'m': 0.8\}\) must return a ParameterCase"):
        bad_type.cases(StepModel.integrate(_f, _g, DT))
    bad_dt = _spec(parameters=box, at_parameters=lambda p: ParameterCase(StepModel.integrate(_f, _g, DT * p["m"])))
    with pytest.raises(ValueError, match=r"at_parameters\(\{'m': 0.8\}\): the model's dt .* differs from dt 0.1"):
        bad_dt.cases(StepModel.integrate(_f, _g, DT))
    bad_terminal = _spec(
        parameters=box,
        at_parameters=lambda p: ParameterCase(StepModel.integrate(_f, _g, DT), terminal=1.0),  # type: ignore[arg-type]
    )
    with pytest.raises(ValueError, match="terminal must be callable or None"):
        bad_terminal.cases(StepModel.integrate(_f, _g, DT))


def test_margin_is_a_deprecated_alias_of_tightening() -> None:
    """``BackupSpec(margin=...)`` and ``spec.margin`` still work for one release, warning; both names at once fail."""
    kw: dict[str, object] = {"dt": 0.1, "steps": 5}
    funcs = (lambda x: x[..., :1] * 0, lambda x: x[..., 0], lambda x: x[..., 0])
    new = BackupSpec(*funcs, tightening=0.02, **kw)  # type: ignore[arg-type]
    with pytest.warns(DeprecationWarning, match="pass tightening="):
        old = BackupSpec(*funcs, margin=0.02, **kw)  # type: ignore[arg-type]
    assert old.tightening == new.tightening == 0.02
    with pytest.warns(DeprecationWarning, match="read tightening"):
        assert old.margin == 0.02
    assert "margin" not in {f.name for f in dataclasses.fields(BackupSpec)}
    assert dataclasses.replace(old, alpha=3.0).tightening == 0.02  # replace keeps the value, warns nothing
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="not also its deprecated name margin"):
        BackupSpec(*funcs, tightening=0.03, margin=0.02, **kw)  # type: ignore[arg-type]
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="tightening"):
        BackupSpec(*funcs, margin=-1.0, **kw)  # type: ignore[arg-type]
