"""Figures 1-2 analogues and the cost/safety and timing plots, with matplotlib (Agg).

Every figure draws a method in the same way, through :func:`method_style`:

- one hue family per agent: GMPC blues, MPPI orange/red, the IPOPT anchor olives,
  SAC purples/magentas, PPO teals/browns (green is left to the goal marker the envs draw);
- within a family the CBF filter darkens the shade and a shielded-trained
  policy shifts the hue (SAC -> magenta, PPO -> brown), so the default
  methods without ``-HOCBF`` get ten clearly distinct colours;
- unfiltered methods are drawn dashed, filtered ones solid (trajectories);
- a ``-HOCBF`` method (the task's paper barriers) has its ``-CBF`` twin's
  colour and marker shape, but a hollow marker and the one line style its
  agent's other variants do not use (dash-dot; dashed for the nominal
  controllers, whose unfiltered line is dash-dot), so the two filters of one
  agent read as a pair and stay apart;
- one marker shape per agent (cost vs safety), so methods sitting on the same
  point stay distinguishable.

The colours and markers are each agent kind's :class:`~agents.harness.methods.KindStyle` (its
registration); the style depends only on the method's name, never on its position in a run,
so a method looks the same in every figure and every run. Task titles come
from the caller (a mapping env id -> title), never from this module.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from matplotlib.transforms import offset_copy

from agents.harness.comparison import method_names, parse_method
from agents.harness.records import EpisodeRecord
from agents.harness.summary import Summary
from agents.harness.tables import step_time

__all__ = [
    "PANEL_TITLES",
    "MethodStyle",
    "method_color",
    "method_panel",
    "method_style",
    "plot_cost_vs_safety",
    "plot_step_times",
    "plot_trajectories",
    "save",
]


@dataclass(frozen=True)
class MethodStyle:
    """How a method is drawn in every figure.

    Attributes:
        color: A hex colour ``"#rrggbb"``.
        marker: A matplotlib marker (one shape per agent).
        linestyle: ``"--"`` unfiltered, ``"-"`` filtered (default filter), ``"-."``
            paper barriers (``-HOCBF``) and unfiltered stress controllers (``"--"``
            for their ``-HOCBF``), ``":"`` unknown methods.
        filled: Whether the marker is filled; hollow (white face, edge in ``color``)
            for ``-HOCBF`` methods.
    """

    color: str
    marker: str
    linestyle: Literal["-", "--", ":", "-."]
    filled: bool = True


#: Panel key -> panel title of the trajectory figures, in panel order.
PANEL_TITLES: dict[str, str] = {"planners": "planners", "policies": "RL policies", "other": "other methods"}


def method_style(name: str) -> MethodStyle:
    """The style of method ``name`` (case-insensitive, as :func:`parse_method` reads it).

    A name :func:`parse_method` does not know gets a grey chosen by a checksum
    of the name (deterministic across runs, unlike ``hash``), marker ``"X"``
    and a dotted line, so it never borrows a known method's look. A ``-HOCBF``
    name looks like its ``-CBF`` twin with a hollow marker and another line
    style (see the module docstring); a ``-RCBF`` name too, dotted.
    """
    try:
        method = parse_method(name)
    except ValueError:
        method = None
    style = method.kind.style if method is not None else None
    color = style.colors.get((method.filtered, method.shielded)) if method is not None and style else None
    if method is None or style is None or color is None:
        level = 0.25 + 0.4 * (zlib.crc32(name.encode()) % 1000) / 1000
        grey = "#" + f"{round(255 * level):02x}" * 3
        return MethodStyle(grey, "X", ":")
    paper, robust = method.explicit_barriers, method.robust
    if method.kind.family == "stress":
        # The stress controllers: their own dark/light pair, dash-dot unfiltered.
        if paper or robust:
            return MethodStyle(color, style.marker, "--" if paper else ":", filled=False)
        return MethodStyle(color, style.marker, "-" if method.filtered else "-.")
    if paper or robust:
        return MethodStyle(color, style.marker, "-." if paper else ":", filled=False)
    return MethodStyle(color, style.marker, "-" if method.filtered else "--")


def method_color(name: str) -> str:
    """The colour of method ``name`` in every figure (see :func:`method_style`)."""
    return method_style(name).color


def method_panel(name: str) -> str:
    """The trajectory panel of method ``name``: ``"planners"``, ``"policies"`` or ``"other"``."""
    try:
        family = parse_method(name).kind.family
    except ValueError:
        return "other"
    return {"planner": "planners", "policy": "policies"}.get(family, "other")


def save(fig: Figure, stem: Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf``; return both paths."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=150, bbox_inches="tight")
    return paths


def _agent(name: str) -> str:
    try:
        return parse_method(name).agent
    except ValueError:
        return "?"


def _canonical(names: Iterable[str]) -> list[str]:
    """``names`` without repeats in :func:`method_names` order (an agent's variants together), unknown names last."""
    order = {n.lower(): i for i, n in enumerate(method_names())}
    return sorted(dict.fromkeys(names), key=lambda n: order.get(n.lower(), len(order)))


def _method_legend(
    target: Axes | Figure, names: Iterable[str], labels: Mapping[str, str], line: bool, **kw: Any
) -> None:
    """A legend of ``names`` with one column per agent, drawn as lines (``line``) or markers.

    Matplotlib fills legend columns top to bottom, so the entries are laid out
    column-major and short columns are padded with invisible entries.
    """
    columns: dict[str, list[str]] = {}
    for name in _canonical(names):
        columns.setdefault(_agent(name), []).append(name)
    rows = max(len(c) for c in columns.values())
    handles: list[Line2D] = []
    texts: list[str] = []
    for column in columns.values():
        for i in range(rows):
            if i >= len(column):
                handles.append(Line2D([], [], linestyle="none"))
                texts.append("")
                continue
            style = method_style(column[i])
            if line:
                handles.append(Line2D([], [], color=style.color, linestyle=style.linestyle, lw=1.8))
            else:
                face = style.color if style.filled else "white"
                handles.append(
                    Line2D(
                        [], [], color=style.color, marker=style.marker, markerfacecolor=face, linestyle="none",
                        markersize=8,
                    )
                )  # fmt: skip
            texts.append(labels.get(column[i], column[i]))
    target.legend(handles, texts, ncol=len(columns), fontsize=8, frameon=False, **kw)


def _grouped(records: Mapping[str, EpisodeRecord]) -> dict[str, dict[str, EpisodeRecord]]:
    """``records`` split by :func:`method_panel`, panels in :data:`PANEL_TITLES` order."""
    groups: dict[str, dict[str, EpisodeRecord]] = {key: {} for key in PANEL_TITLES}
    for name, record in records.items():
        groups[method_panel(name)][name] = record
    return {key: group for key, group in groups.items() if group}


def plot_trajectories(env: gym.Env, records: Mapping[str, EpisodeRecord], title: str) -> Figure:
    """Every method's trajectory from one common start over the env's scene.

    Planners and RL policies go to separate panels (side by side, the same scene
    drawn in each; one panel when only one kind is given). Each panel marks the
    start, the vehicle at the last state and, for unsafe episodes, the first
    state in the failure set with a cross in the method's colour; its method
    legend (one column per agent) sits below the axes, the scene's markers in
    one legend at the bottom of the figure.

    Args:
        env: The (unwrapped or wrapped) SafeNav env whose scene is drawn.
        records: Method name -> an episode record with its ``trajectory``, all
            from the same start.
        title: Figure title.

    Raises:
        ValueError: If ``records`` is empty or a record has no trajectory.
    """
    if not records:
        raise ValueError("plot_trajectories needs at least one record")
    for name, record in records.items():
        if record.trajectory is None:
            raise ValueError(f"record of {name} has no trajectory; evaluate with record_trajectory=True")
    groups = _grouped(records)
    fig = Figure(figsize=(0.4 + 4.6 * len(groups), 6.0), layout="constrained")
    any_unsafe = False
    for k, (key, group) in enumerate(groups.items()):
        ax = fig.add_subplot(1, len(groups), k + 1)
        any_unsafe |= _draw_panel(ax, env.unwrapped, group)
        ax.set_title(PANEL_TITLES[key], fontsize=10)
    # The scene's markers are the same in every panel: one legend for all of them.
    scene = [
        (Line2D([], [], marker="s", color="black", linestyle="none", markersize=6), "start"),
        (Line2D([], [], marker="o", color="tab:green", linestyle="none", markersize=7), "goal"),
    ]
    if any_unsafe:
        scene.append(
            (Line2D([], [], marker="x", color="black", linestyle="none", markersize=8, mew=2), "first unsafe state")
        )
    fig.legend(
        [h for h, _ in scene],
        [t for _, t in scene],
        loc="outside lower center",
        ncol=len(scene),
        fontsize=8,
        frameon=False,
    )
    fig.suptitle(title, fontsize=11)
    return fig


def _draw_panel(ax: Axes, base: gym.Env, records: Mapping[str, EpisodeRecord]) -> bool:
    """Draw the scene and ``records`` on ``ax``; True if a first unsafe state was marked."""
    base.draw_background(ax)  # type: ignore[attr-defined]
    marked = False
    labels = {}
    for name, record in records.items():
        traj = np.asarray(record.trajectory)
        style = method_style(name)
        ax.plot(traj[:, 0], traj[:, 1], linestyle=style.linestyle, color=style.color, lw=1.8, label=name, zorder=3)
        base.draw_vehicle(ax, traj[-1], style.color)  # type: ignore[attr-defined]
        labels[name] = f"{name} ({record.cost:.2f}, {'safe' if record.safe else 'UNSAFE'})"
        if not record.safe:
            first = _first_violation(base, traj)
            if first is not None:
                marked = True
                ax.plot(*traj[first, :2], "x", color=style.color, markersize=10, mew=2.5, zorder=5)
    start = np.asarray(next(iter(records.values())).trajectory)[0]
    ax.plot(start[0], start[1], "s", color="black", markersize=6, zorder=5)
    ax.xaxis.set_major_locator(MaxNLocator(5))  # the envs' default ticks crowd a narrow panel
    ax.yaxis.set_major_locator(MaxNLocator(5))
    _method_legend(
        ax, records, labels, line=True, loc="upper center", bbox_to_anchor=(0.5, -0.1),
        title="method (cost, outcome)", title_fontsize=8,
    )  # fmt: skip
    return marked


def _first_violation(base: gym.Env, traj: np.ndarray) -> int | None:
    import torch

    margins = base.task.safety(torch.as_tensor(traj)).numpy()  # type: ignore[attr-defined]
    bad = np.flatnonzero(margins <= 0)
    return int(bad[0]) if bad.size else None


def _spread(points: Sequence[tuple[float, float]], reach: float, step: float, height: float) -> list[float]:
    """Vertical display offsets (in points) that keep markers of nearby points from covering each other.

    Points are in axes fractions, ``height`` the panel's height in points. Two points closer than
    ``reach`` in x and than one marker (``step`` points) in y overlap; overlapping points form
    clusters (transitively). Within a cluster the markers are stacked in the order of their values
    with the least displacement that keeps them ``step`` apart, centred on the cluster (the mean
    offset is zero); lone points get 0. A displaced marker never moves off its x (its safety rate).
    """
    parent = list(range(len(points)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    near_y = step / max(height, 1.0)
    for i, (xi, yi) in enumerate(points):
        for j in range(i):
            xj, yj = points[j]
            if abs(xi - xj) < reach and abs(yi - yj) < near_y:
                parent[root(i)] = root(j)
    clusters: dict[int, list[int]] = {}
    for i in range(len(points)):
        clusters.setdefault(root(i), []).append(i)
    offsets = [0.0] * len(points)
    for members in clusters.values():
        if len(members) < 2:
            continue
        order = sorted(members, key=lambda i: points[i][1])  # stable: equal values keep the given order
        want = [points[i][1] * height for i in order]
        placed = [want[0]]
        for y in want[1:]:
            placed.append(max(y, placed[-1] + step))
        shift = sum(w - q for w, q in zip(want, placed, strict=True)) / len(order)
        for i, w, q in zip(order, want, placed, strict=True):
            offsets[i] = q + shift - w
    return offsets


def _limits(values: Sequence[float], pad: float, floor: float) -> tuple[float, float]:
    lo, hi = min(values), max(values)
    span = max(hi - lo, floor)
    return lo - pad * span, hi + pad * span


def plot_cost_vs_safety(
    summaries: Mapping[str, Mapping[str, Summary]], titles: Mapping[str, str] | None = None
) -> Figure:
    """Mean cost over safe episodes against the safety rate, one panel per task.

    Methods are told apart by :func:`method_style` colour and marker, named in
    one legend below the panels (one column per agent) instead of annotations.
    Markers that would cover each other (several methods often sit at 100 %
    and a similar cost) are lifted apart vertically, each tied by a leader line to
    a dot at its exact value, so no point leaves its safety rate; the figure says
    so. A method with no safe episode has no point (its cost is undefined) and
    says so in the legend.

    Args:
        summaries: Env id -> method name -> summary.
        titles: Env id -> panel title; the env id where missing.
    """
    titles = titles or {}
    fig = Figure(figsize=(0.4 + 4.4 * len(summaries), 4.8), layout="constrained")
    no_safe: set[str] = set()
    for k, (env_id, by_method) in enumerate(summaries.items()):
        ax = fig.add_subplot(1, len(summaries), k + 1)
        names = [n for n in _canonical(by_method) if not math.isnan(by_method[n].cost_safe)]
        no_safe |= set(by_method) - set(names)
        if names:
            rates = [by_method[n].safety_rate for n in names]
            costs = [by_method[n].cost_safe for n in names]
            x0, x1 = _limits(rates, 0.12, 1.0)
            y0, y1 = _limits(costs, 0.1, 0.05)
            ax.set_xlim(x0, x1)  # the pad keeps a marker at 100 % inside the panel
            ax.set_ylim(y0, y1)
            frac = [((r - x0) / (x1 - x0), (c - y0) / (y1 - y0)) for r, c in zip(rates, costs, strict=True)]
            # A marker (s=70) is about 9 pt wide, 3-4 % of a panel: closer points would overlap. Those are
            # lifted apart vertically, each tied by a leader line to a dot at its exact (rate, cost).
            height = 0.75 * fig.get_figheight() * 72.0  # the panel's height in points, about
            for name, r, c, dy in zip(names, rates, costs, _spread(frac, 0.04, 10.0, height), strict=True):
                style = method_style(name)
                # White edges keep filled markers that still touch apart; hollow ones are edge only.
                face, edge = (style.color, "white") if style.filled else ("white", style.color)
                if dy:
                    ax.annotate(
                        "", xy=(r, c), xytext=(0.0, dy), textcoords="offset points", zorder=2,
                        arrowprops={"arrowstyle": "-", "lw": 0.6, "color": "0.45", "shrinkA": 0, "shrinkB": 0},
                    )  # fmt: skip
                    ax.plot(r, c, marker=".", color="0.2", markersize=3, zorder=4)
                ax.scatter(
                    r, c, facecolors=face, marker=style.marker, s=70, edgecolors=edge,
                    linewidths=0.8 if style.filled else 1.6, zorder=3, label=name,
                    transform=offset_copy(ax.transData, fig=fig, y=dy, units="points"),
                )  # fmt: skip
        ax.xaxis.set_major_locator(MaxNLocator(6, steps=[1, 2, 2.5, 5, 10]))
        # No tick past 100 %: the pad is room for markers, not a reachable rate.
        ax.set_xticks([t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= 100.0])
        ax.set_xlabel("safety rate [%]")
        ax.set_ylabel("mean cost over safe episodes")
        ax.set_title(titles.get(env_id, env_id))
        ax.grid(alpha=0.3)
    names = _canonical(m for by_method in summaries.values() for m in by_method)
    labels = {n: n + " (no safe episode)" for n in no_safe}
    _method_legend(
        fig, names, labels, line=False, loc="outside lower center",
        title="markers that would overlap are lifted apart; a dot marks each one's exact value", title_fontsize=7,
    )  # fmt: skip
    return fig


_HATCHES = ("", "///", "...", "xxx")


def plot_step_times(
    summaries: Mapping[str, Mapping[str, Summary]],
    methods: Sequence[str] | None = None,
    titles: Mapping[str, str] | None = None,
) -> Figure:
    """Median computation time per step (agent + filter) per method and task, log scale.

    One bar per (method, task), the tasks side by side per method: every bar
    has the method's :func:`method_color`; the first task's bars are filled,
    each further task's hatched in that colour (a legend tells tasks apart).

    Args:
        summaries: Env id -> method name -> summary.
        methods: Methods in x order; default: every method of any task in
            first-seen order.
        titles: Env id -> legend label; the env id where missing.
    """
    titles = titles or {}
    env_ids = list(summaries)
    names = list(methods) if methods is not None else list(dict.fromkeys(m for e in env_ids for m in summaries[e]))
    fig = Figure(figsize=(max(6.0, 0.75 * len(names)), 4.2), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(1, len(env_ids))
    x = np.arange(len(names))
    colors = [method_color(n) for n in names]
    task_handles = []
    for k, env_id in enumerate(env_ids):
        values = [1e3 * step_time(summaries[env_id][n]) if n in summaries[env_id] else np.nan for n in names]
        hatch = _HATCHES[k % len(_HATCHES)]
        if hatch:
            ax.bar(x + k * width, values, width, facecolor="white", edgecolor=colors, hatch=hatch, linewidth=1.2)
        else:
            ax.bar(x + k * width, values, width, color=colors)
        face = "white" if hatch else "0.45"
        task_handles.append(Patch(facecolor=face, edgecolor="0.45", hatch=hatch, label=titles.get(env_id, env_id)))
    ax.set_xticks(x + width * (len(env_ids) - 1) / 2, names, rotation=30, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("median time per step [ms]")
    ax.legend(handles=task_handles, fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return fig
