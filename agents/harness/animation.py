"""One episode animated: a method unfiltered beside the same method behind the default filter.

:func:`animate_episode` runs a method and its ``-CBF`` twin from the same start (the same
episode seed, :func:`~agents.harness.records.episode_seed`) and writes a GIF
(``matplotlib.animation`` with its Pillow writer: no dependency beyond matplotlib's own): one
panel, the task's scene, both paths growing step by step in the figures' styles
(:func:`~agents.harness.figures.method_style`), each step on which the filter changed the
action marked on the filtered path, and the first unsafe state of either marked with an ``x``.

The episodes are those of the evaluation: each is run by the one episode loop
(:func:`~agents.harness.episodes.run_episode`, a planner's plans offered to the filter as in the
comparison), the states taken from its record's trajectory and the filter's per-step
``info["cbf_active"]`` and ``info["unsafe"]`` flags kept by its ``observer``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.figure import Figure

from agents.harness.comparison import build
from agents.harness.episodes import run_episode
from agents.harness.figures import method_style
from agents.harness.methods import parse_method
from safe_nav_envs import get_profile

__all__ = ["EpisodeFrames", "animate_episode", "rollout_frames"]


@dataclass(frozen=True)
class EpisodeFrames:
    """One episode's states and the filter's interventions.

    Attributes:
        method: The method's display name.
        states: The visited states ``(T + 1, nx)``, the start first.
        intervened: Per step ``(T,)``: whether the filter changed the action (all ``False`` unfiltered).
        unsafe: Per state ``(T + 1,)``: ``l(x) <= 0``.
    """

    method: str
    states: np.ndarray
    intervened: np.ndarray
    unsafe: np.ndarray


def rollout_frames(method: str, task: str, seed: int = 0, episode: int = 0) -> EpisodeFrames:
    """Run episode ``episode`` of run seed ``seed`` of ``method`` on ``task`` and keep what the animation draws.

    Raises:
        ValueError: an unknown method or task (as :func:`~agents.harness.comparison.build`).
    """
    agent, env = build(parse_method(method), task)
    flags: list[bool] = []
    unsafe: list[bool] = []

    def observe(_episode: int, info: Mapping[str, Any], action: Any) -> None:
        if action is not None:  # a step's info (the reset's comes without an input)
            flags.append(bool(info.get("cbf_active", False)))
        unsafe.append(bool(info["unsafe"]))

    try:
        record = run_episode(agent, env, episode, seed, record_trajectory=True, observer=observe)
    finally:
        env.close()
    assert record.trajectory is not None
    states = np.asarray(record.trajectory, dtype=np.float64)
    return EpisodeFrames(parse_method(method).name, states, np.array(flags, dtype=bool), np.array(unsafe, dtype=bool))


def animate_episode(method: str, task: str, out: str | Path, seed: int = 0, episode: int = 0, fps: int = 8) -> Path:
    """Write ``out`` (a ``.gif``): ``method`` unfiltered and its ``-CBF`` twin, one episode from the same start.

    Args:
        method: An unfiltered method name, e.g. ``"SAC"`` or ``"random"`` (its ``-CBF`` twin is drawn beside it).
        task: A registered task's id or short name.
        out: The GIF's path (its folder is created).
        seed: The run seed; ``episode``: which episode of that run (its start and seeds).
        fps: Frames per second, one frame per step.

    Returns:
        ``out`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: a filtered ``method``, an unknown method or task, or ``fps < 1``.
    """
    base = parse_method(method)
    if base.filtered:
        raise ValueError(f"method {method!r}: give the unfiltered method; its -CBF twin is drawn beside it")
    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps!r}")
    runs = [rollout_frames(base.name, task, seed, episode), rollout_frames(base.name + "-CBF", task, seed, episode)]
    scene: Any = gym.make(get_profile(task).id).unwrapped
    fig = Figure(figsize=(4.6, 4.8), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    steps = max(len(r.states) for r in runs)

    def draw(k: int) -> None:
        ax.clear()
        scene.draw_background(ax)
        for run in runs:
            style = method_style(run.method)
            upto = run.states[: min(k, len(run.states) - 1) + 1]
            ax.plot(upto[:, 0], upto[:, 1], linestyle=style.linestyle, color=style.color, lw=1.8, label=run.method)
            scene.draw_vehicle(ax, upto[-1], style.color)
            hits = np.flatnonzero(run.intervened[: len(upto) - 1]) + 1
            if hits.size:
                ax.plot(upto[hits, 0], upto[hits, 1], "o", color=style.color, markersize=3.5, alpha=0.8)
            bad = np.flatnonzero(run.unsafe[: len(upto)])
            if bad.size:
                ax.plot(*upto[bad[0], :2], "x", color=style.color, markersize=10, mew=2.5, zorder=5)
        ax.set_title(f"{base.name} unfiltered and filtered (dots: the filter acted), step {k}", fontsize=8)
        ax.legend(loc="upper right", fontsize=7)

    animation = FuncAnimation(fig, draw, frames=steps, interval=1000 / fps)
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    animation.save(str(path), writer=PillowWriter(fps=fps))
    return path
