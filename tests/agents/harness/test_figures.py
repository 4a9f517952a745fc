"""The figures' method styles and layout, read back from the matplotlib artists (no planner runs)."""

from __future__ import annotations

import itertools
import math

import gymnasium as gym
import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PathCollection
from matplotlib.colors import same_color, to_rgb
from matplotlib.figure import Figure

import safe_nav_envs  # noqa: F401 - registers the ids
from agents.harness.comparison import DEFAULT_METHODS, method_names
from agents.harness.figures import (
    method_color,
    method_panel,
    method_style,
    plot_cost_vs_safety,
    plot_step_times,
    plot_trajectories,
)
from agents.harness.records import EpisodeRecord
from agents.harness.summary import Summary

UNICYCLE, QUAD = "SafeNav/Unicycle-v0", "SafeNav/QuadrotorRoom-v0"
PAPER = list(DEFAULT_METHODS[:4])
PLANNERS = {"GMPC", "MPPI", "MPPI-HOCBF", "GMPC-HOCBF", "MPPI-CBF", "GMPC-CBF"}


def _lab(color: str) -> np.ndarray:
    """CIE L*a*b* (D65) of an sRGB colour, for perceptual distances (CIE76 delta E)."""
    rgb = np.array(to_rgb(color))
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]])
    xyz = m @ lin / np.array([0.9505, 1.0, 1.089])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def _record(offset: float, safe: bool = True) -> EpisodeRecord:
    """A unicycle episode from (-0.6, 0): an arc above the obstacle, or straight through it (unsafe)."""
    s = np.linspace(0.0, 1.0, 21)
    y = np.zeros_like(s) if not safe else offset + 0.5 * np.sin(np.pi * s)
    traj = np.stack([-0.6 + 1.2 * s, y, np.zeros_like(s)], axis=1)
    traj[0, 1] = 0.0  # the common start
    return EpisodeRecord(
        episode=0, seed=0, cost=1.0 + offset, safe=safe, goal_reached=safe, min_safety_margin=0.1 if safe else -0.2,
        length=20, terminated=False, agent_times=[1e-3] * 20, trajectory=traj.tolist(), start=traj[0].tolist(),
    )  # fmt: skip


def _summary(rate: float, cost: float) -> Summary:
    return Summary(
        n_episodes=100, safety_rate=rate, cost_safe=cost, cost_all=cost, goal_rate=100.0, step_time_median=1e-3,
        step_time_p95=2e-3, filter_time_median=math.nan, filter_time_p95=math.nan, interventions=0, infeasible=0,
        min_safety_margin=0.1,
    )  # fmt: skip


@pytest.fixture(scope="module")
def env() -> gym.Env:
    e = gym.make(UNICYCLE)
    yield e
    e.close()


def _lines_by_label(fig: Figure) -> dict[str, tuple[int, str]]:
    """Method trajectory lines of a trajectory figure: label -> (axes index, colour)."""
    found = {}
    for i, ax in enumerate(fig.axes):
        for line in ax.get_lines():
            if not line.get_label().startswith("_"):
                found[line.get_label()] = (i, line.get_color())
    return found


def test_every_known_method_gets_its_own_clearly_distinct_colour() -> None:
    # The -HOCBF and -RCBF rows share their -CBF twin's colour (next test); every other method has its own.
    names = [
        n
        for n in method_names()
        if n.split("-")[0] in ("GMPC", "MPPI", "IPOPT", "SAC", "PPO") and not n.endswith(("-HOCBF", "-RCBF"))
    ]
    labs = {n: _lab(method_color(n)) for n in names}
    closest = min(float(np.linalg.norm(labs[a] - labs[b])) for a, b in itertools.combinations(names, 2))
    assert closest >= 30.0  # delta E 30: different at a glance, not just side by side
    assert {n for n in DEFAULT_METHODS if "HOCBF" not in n} <= set(names)
    # Case-insensitive, like parse_method; planners/policies split; filtered solid, unfiltered dashed.
    assert method_color("gmpc-cbf") == method_color("GMPC-CBF")
    robust, nominal = method_style("GMPC-RCBF"), method_style("GMPC-CBF")
    assert robust.color == nominal.color and robust.linestyle != nominal.linestyle and not robust.filled
    assert method_style("SAC").linestyle == "--" and method_style("SAC-shielded-CBF").linestyle == "-"
    assert method_style("GMPC").marker == method_style("GMPC-CBF").marker != method_style("MPPI").marker
    assert {method_panel(n) for n in PLANNERS} == {"planners"}
    assert {method_panel(n) for n in DEFAULT_METHODS if n not in PLANNERS} == {"policies"}


def test_hocbf_rows_look_like_their_cbf_twin_with_a_hollow_marker_and_their_own_line() -> None:
    for name in method_names():
        if not name.endswith("-HOCBF"):
            continue
        twin = name[: -len("-HOCBF")] + "-CBF"
        unfiltered = name[: -len("-HOCBF")]
        style, cbf, plain = method_style(name), method_style(twin), method_style(unfiltered)
        assert (style.color, style.marker) == (cbf.color, cbf.marker), name
        assert not style.filled and cbf.filled and plain.filled, name
        # Three variants of one agent, three line styles.
        assert len({style.linestyle, cbf.linestyle, plain.linestyle}) == 3, name
        assert method_panel(name) == method_panel(twin)
    assert method_style("GMPC-HOCBF").linestyle == "-." and method_style("random-HOCBF").linestyle == "--"


def test_unknown_methods_get_a_deterministic_grey_no_known_method_uses() -> None:
    style = method_style("LQR-CBF")
    r, g, b = to_rgb(style.color)
    assert r == g == b and style == method_style("LQR-CBF") and style.linestyle == ":"
    assert style.color not in {method_color(n) for n in method_names()}
    nominal = method_style("random-CBF")
    assert nominal.marker == "P" and method_panel("random-CBF") == "other"
    plain = [n for n in method_names() if not n.endswith(("-HOCBF", "-RCBF"))]
    assert len({method_color(n) for n in plain}) == len(plain)
    assert len(set(map(method_style, method_names()))) == len(method_names())
    assert method_panel("LQR-CBF") == "other"


def test_the_default_methods_split_into_planner_and_policy_panels(env: gym.Env) -> None:
    records = {name: _record(0.05 * i, safe=name != "PPO") for i, name in enumerate(DEFAULT_METHODS)}
    fig = plot_trajectories(env, records, "Fig. 1 analogue")
    assert [ax.get_title() for ax in fig.axes] == ["planners", "RL policies"]
    lines = _lines_by_label(fig)
    assert set(lines) == set(DEFAULT_METHODS)
    for name, (panel, color) in lines.items():
        assert panel == (0 if name in PLANNERS else 1), name
        assert same_color(color, method_color(name)), name
    # Both panels draw the scene (the obstacle patch) and the common start.
    for ax in fig.axes:
        assert ax.patches
        starts = [ln for ln in ax.get_lines() if ln.get_marker() == "s"]
        assert len(starts) == 1 and tuple(starts[0].get_xydata()[0]) == (-0.6, 0.0)
    # The unsafe PPO run gets a cross in its colour where it first enters the obstacle (r 0.2 at the origin).
    crosses = [ln for ln in fig.axes[1].get_lines() if ln.get_marker() == "x"]
    assert len(crosses) == 1 and same_color(crosses[0].get_color(), method_color("PPO"))
    assert crosses[0].get_xydata()[0, 0] == pytest.approx(-0.18)
    assert not [ln for ln in fig.axes[0].get_lines() if ln.get_marker() == "x"]
    # Per-panel legends list only that panel's methods, with cost and outcome.
    texts = [t.get_text() for t in fig.axes[1].get_legend().get_texts() if t.get_text()]
    assert len(texts) == 10 and f"PPO ({1.0 + 0.05 * DEFAULT_METHODS.index('PPO'):.2f}, UNSAFE)" in texts
    assert fig.get_suptitle() == "Fig. 1 analogue"


def test_the_quick_run_figure_has_one_panel(env: gym.Env) -> None:
    fig = plot_trajectories(env, {name: _record(0.05 * i) for i, name in enumerate(PAPER)}, "quick")
    assert len(fig.axes) == 1 and fig.axes[0].get_title() == "planners"
    assert set(_lines_by_label(fig)) == set(PAPER)


def test_records_without_trajectory_are_refused(env: gym.Env) -> None:
    bare = EpisodeRecord(0, 0, 1.0, True, True, 0.1, 1, False, [1e-3])
    with pytest.raises(ValueError, match="no trajectory"):
        plot_trajectories(env, {"GMPC": bare}, "t")


def _scatters(fig: Figure) -> list[dict[str, PathCollection]]:
    return [
        {str(c.get_label()): c for c in ax.collections if isinstance(c, PathCollection)}
        for ax in fig.axes
    ]  # fmt: skip


def test_cost_vs_safety_colours_match_the_trajectories_whatever_the_order(env: gym.Env) -> None:
    # The tasks list the methods in different orders: colours must not follow positions.
    names = list(DEFAULT_METHODS)
    summaries = {
        UNICYCLE: {n: _summary(100.0 - i % 3, 0.9 + 0.05 * i) for i, n in enumerate(names)},
        QUAD: {n: _summary(100.0, 0.3 + 0.07 * i) for i, n in enumerate(reversed(names))},
    }
    fig = plot_cost_vs_safety(summaries, titles={UNICYCLE: "unicycle"})
    assert [ax.get_title() for ax in fig.axes] == ["unicycle", QUAD]
    trajectory_colours = {
        n: c for n, (_, c) in _lines_by_label(plot_trajectories(env, {n: _record(0) for n in names}, "t")).items()
    }
    for panel in _scatters(fig):
        assert set(panel) == set(names)
        for name, coll in panel.items():
            # Filled markers carry the colour in the face, hollow ones (-HOCBF) in the edge.
            drawn = coll.get_facecolor()[0] if method_style(name).filled else coll.get_edgecolor()[0]
            assert same_color(drawn, method_color(name)), name
            assert same_color(drawn, trajectory_colours[name]), name
            if not method_style(name).filled:
                assert same_color(coll.get_facecolor()[0], "white"), name
    # One legend for the figure, no text annotations (leader lines are text-free).
    assert not [t for ax in fig.axes for t in ax.texts if t.get_text()]
    (legend,) = fig.legends
    shown = {t.get_text(): h for t, h in zip(legend.get_texts(), legend.legend_handles, strict=True) if t.get_text()}
    assert set(shown) == set(names)
    for name, handle in shown.items():
        assert same_color(handle.get_color(), method_color(name)) and handle.get_marker() == method_style(name).marker
        face = method_color(name) if method_style(name).filled else "white"
        assert same_color(handle.get_markerfacecolor(), face), name


def test_coincident_points_keep_their_safety_rate_and_mark_their_exact_value() -> None:
    """Issue 24, item 10: overlapping markers are lifted apart vertically, never moved off their rate."""
    same = _summary(100.0, 0.5)
    fig = plot_cost_vs_safety({UNICYCLE: {"GMPC-CBF": same, "MPPI-CBF": same, "SAC": _summary(90.0, 1.0)}})
    FigureCanvasAgg(fig).draw()
    ax = fig.axes[0]
    panel = _scatters(fig)[0]
    true_x, true_y = ax.transData.transform((100.0, 0.5))
    px = fig.dpi / 72  # display pixels per point
    drawn = {n: tuple(c.get_offset_transform().transform(c.get_offsets())[0]) for n, c in panel.items()}
    assert drawn["GMPC-CBF"] == pytest.approx((true_x, true_y - 5 * px))  # canonical order: GMPC first
    assert drawn["MPPI-CBF"] == pytest.approx((true_x, true_y + 5 * px))
    assert drawn["SAC"] == pytest.approx(tuple(ax.transData.transform((90.0, 1.0))))  # a lone point stays put
    assert ax.get_xlim()[1] > 100.0 and max(ax.get_xticks()) <= 100.0  # inside the panel, no tick past 100 %
    # A dot at the exact value of each lifted marker, tied to it by a leader line (an annotation without text).
    dots = [line.get_xydata()[0].tolist() for line in ax.lines if line.get_marker() == "."]
    assert dots == [[100.0, 0.5], [100.0, 0.5]]
    leaders = [t for t in ax.texts if not t.get_text()]
    assert len(leaders) == 2 and all(t.xy == (100.0, 0.5) for t in leaders)


def test_a_method_with_no_safe_episode_says_so_in_the_legend() -> None:
    fig = plot_cost_vs_safety({UNICYCLE: {"GMPC": _summary(0.0, math.nan), "GMPC-CBF": _summary(100.0, 0.9)}})
    assert set(_scatters(fig)[0]) == {"GMPC-CBF"}
    assert "GMPC (no safe episode)" in [t.get_text() for t in fig.legends[0].get_texts()]


def test_step_time_bars_have_the_method_colour_and_tasks_differ_by_hatch() -> None:
    names = list(DEFAULT_METHODS)
    summaries = {
        UNICYCLE: {n: _summary(100.0, 1.0) for n in names},
        QUAD: {n: _summary(100.0, 1.0) for n in names[::-1]},
    }
    fig = plot_step_times(summaries, titles={UNICYCLE: "unicycle", QUAD: "quadrotor"})
    (ax,) = fig.axes
    bars = ax.patches
    assert len(bars) == 2 * len(names)
    assert [t.get_text() for t in ax.get_xticklabels()] == names
    for i, name in enumerate(names):
        filled, hatched = bars[i], bars[len(names) + i]
        assert same_color(filled.get_facecolor(), method_color(name)) and not filled.get_hatch()
        assert same_color(hatched.get_edgecolor(), method_color(name)) and hatched.get_hatch()
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["unicycle", "quadrotor"]
