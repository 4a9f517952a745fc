"""Roll out random actions in every registered SafeNav env and save a rendered frame of each.

Usage: ``python scripts/demo.py [--out DIR] [--seed S]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
from matplotlib.image import imsave

import safe_nav_envs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="episode seed")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for profile in safe_nav_envs.profiles():
        env = gym.make(profile.id, render_mode="rgb_array")
        env.reset(seed=args.seed)
        env.action_space.seed(args.seed)
        steps, terminated, truncated, info = 0, False, False, {}
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            steps += 1
        path = args.out / f"{profile.short}.png"
        imsave(path, env.render())
        outcome = "collided" if terminated else "survived"
        print(f"{profile.id}: {outcome} after {steps} steps, safety_margin {info['safety_margin']:.3f} m, saved {path}")
        env.close()


if __name__ == "__main__":
    main()
