"""Roll out random actions in every registered SafeNav env and save a rendered frame of each.

Usage: ``python scripts/demo.py [--out DIR] [--seed S]``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from matplotlib.image import imsave

import safe_nav_envs
from agents.harness.config_cli import parse_config
from agents.planning import check_count

__all__ = ["DemoConfig", "main"]


@dataclass(frozen=True)
class DemoConfig:
    """One demo run.

    Attributes:
        out: Output folder of the frames (created).
        seed: Episode seed, ``>= 0``.
    """

    out: str = "results/demo"
    seed: int = 0

    def __post_init__(self) -> None:
        check_count("seed", self.seed, 0)


def main(argv: Sequence[str] | None = None) -> None:
    """One episode of random actions per registered env; a rendered frame of each in ``--out``."""
    args = parse_config(DemoConfig, argv, doc=__doc__)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for profile in safe_nav_envs.profiles():
        env = gym.make(profile.id, render_mode="rgb_array")
        env.reset(seed=args.seed)
        env.action_space.seed(args.seed)
        steps, terminated, truncated = 0, False, False
        info: dict[str, Any] = {}
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            steps += 1
        path = out / f"{profile.short}.png"
        frame = env.render()
        assert isinstance(frame, np.ndarray), f"{profile.id} rendered {type(frame).__name__}, not an rgb array"
        imsave(path, frame)
        outcome = "collided" if terminated else "survived"
        print(f"{profile.id}: {outcome} after {steps} steps, safety_margin {info['safety_margin']:.3f} m, saved {path}")
        env.close()


if __name__ == "__main__":
    main()
