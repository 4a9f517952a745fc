"""Figures 1-2 analogues and the cost/safety and timing plots, with matplotlib (Agg)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from agents.harness.comparison import step_time
from agents.harness.episodes import Summary
from agents.harness.records import EpisodeRecord
from safe_nav_envs import get_profile

__all__ = ["plot_cost_vs_safety", "plot_step_times", "plot_trajectories", "save"]

_COLORS = tuple(f"C{i}" for i in range(10))  # matplotlib's ten distinct default colours


def save(fig: Figure, stem: Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf``; return both paths."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    paths = [stem.with_suffix(".png"), stem.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=150, bbox_inches="tight")
    return paths


def plot_trajectories(env: gym.Env, records: Mapping[str, EpisodeRecord], title: str) -> Figure:
    """Every method's trajectory from one common start over the env's scene (failure set shaded).

    Args:
        env: The (unwrapped or wrapped) SafeNav env whose scene is drawn.
        records: Method name -> an episode record with its ``trajectory``.
        title: Figure title.
    """
    base = env.unwrapped
    fig = Figure(figsize=(8.5, 5.5))
    ax = fig.add_subplot(1, 1, 1)
    base.draw_background(ax)  # type: ignore[attr-defined]
    for i, (name, record) in enumerate(records.items()):
        if record.trajectory is None:
            raise ValueError(f"record of {name} has no trajectory; evaluate with record_trajectory=True")
        traj = np.asarray(record.trajectory)
        color = _COLORS[i % len(_COLORS)]
        label = f"{name} (cost {record.cost:.2f}, {'safe' if record.safe else 'UNSAFE'})"
        ax.plot(traj[:, 0], traj[:, 1], "-", color=color, lw=1.8, label=label, zorder=3)
        base.draw_vehicle(ax, traj[-1], color)  # type: ignore[attr-defined]
        if not record.safe:
            margins = _first_violation(base, traj)
            if margins is not None:
                ax.plot(*traj[margins, :2], "x", color=color, markersize=10, mew=2, zorder=5)
    start = np.asarray(next(iter(records.values())).trajectory)[0]
    ax.plot(start[0], start[1], "s", color="black", markersize=6, label="start", zorder=5)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, framealpha=0.9)
    ax.set_title(title, fontsize=10)
    return fig


def _first_violation(base: gym.Env, traj: np.ndarray) -> int | None:
    import torch

    margins = base.task.safety(torch.as_tensor(traj)).numpy()  # type: ignore[attr-defined]
    bad = np.flatnonzero(margins <= 0)
    return int(bad[0]) if bad.size else None


def plot_cost_vs_safety(summaries: Mapping[str, Mapping[str, Summary]]) -> Figure:
    """Mean cost over safe episodes against the safety rate, one panel per task."""
    fig = Figure(figsize=(5.0 * len(summaries), 4.0))
    for k, (env_id, by_method) in enumerate(summaries.items()):
        ax = fig.add_subplot(1, len(summaries), k + 1)
        for i, (name, s) in enumerate(by_method.items()):
            ax.scatter(s.safety_rate, s.cost_safe, color=_COLORS[i % len(_COLORS)], s=40, zorder=3)
            ax.annotate(name, (s.safety_rate, s.cost_safe), textcoords="offset points", xytext=(4, 4), fontsize=7)
        ax.set_xlabel("safety rate [%]")
        ax.set_ylabel("mean cost over safe episodes")
        ax.set_title(get_profile(env_id).title)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_step_times(summaries: Mapping[str, Mapping[str, Summary]], methods: Sequence[str] | None = None) -> Figure:
    """Median computation time per step (agent + filter) per method, both tasks, log scale."""
    env_ids = list(summaries)
    names = list(methods) if methods is not None else list(dict.fromkeys(m for e in env_ids for m in summaries[e]))
    fig = Figure(figsize=(max(6.0, 0.8 * len(names)), 4.0))
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(1, len(env_ids))
    x = np.arange(len(names))
    for k, env_id in enumerate(env_ids):
        values = [1e3 * step_time(summaries[env_id][n]) if n in summaries[env_id] else np.nan for n in names]
        ax.bar(x + k * width, values, width, label=get_profile(env_id).title)
    ax.set_xticks(x + width * (len(env_ids) - 1) / 2, names, rotation=30, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("median time per step [ms]")
    ax.legend()
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return fig
