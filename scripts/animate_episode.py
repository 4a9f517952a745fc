#!/usr/bin/env python
"""Animate one episode: a method unfiltered beside its ``-CBF`` twin, the filter's interventions marked.

Writes a GIF (``agents.harness.animation.animate_episode``; the README's front-page animation is
``python scripts/animate_episode.py --method random --task unicycle --episode 3
--out results/figures/episode.gif``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass

from agents.harness.animation import animate_episode
from agents.harness.config_cli import parse_config
from agents.harness.methods import parse_method
from agents.planning import check_count

__all__ = ["AnimateConfig", "main"]


@dataclass(frozen=True)
class AnimateConfig:
    """One animation.

    Attributes:
        method: An unfiltered method name (``random``, ``SAC``, ``GMPC``, ...); its ``-CBF`` twin is drawn beside it.
        task: A registered task's short name or id.
        seed: The run seed (the starts of every method's run).
        episode: Which episode of that run.
        fps: Frames per second, one frame per step.
        out: The GIF's path.
    """

    method: str = "random"
    task: str = "unicycle"
    seed: int = 0
    episode: int = 3
    fps: int = 8
    out: str = "results/figures/episode.gif"

    def __post_init__(self) -> None:
        if parse_method(self.method).filtered:
            raise ValueError(f"method {self.method!r}: give the unfiltered method; its -CBF twin is drawn beside it")
        check_count("episode", self.episode, 0)
        check_count("fps", self.fps, 1)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    cfg = parse_config(AnimateConfig, argv, doc=__doc__)
    path = animate_episode(cfg.method, cfg.task, cfg.out, seed=cfg.seed, episode=cfg.episode, fps=cfg.fps)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
