"""Matplotlib (Agg) rendering shared by the envs; no pygame."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["Renderer"]


class Renderer:
    """Draws a scene callback into an RGB frame, or into a window for ``"human"``."""

    def __init__(self, mode: str, fps: int, size_px: int = 400) -> None:
        self.mode = mode
        self.fps = fps
        if mode == "human":
            import matplotlib.pyplot as plt  # only the human mode needs a GUI backend

            self._plt = plt
            plt.ion()
            self.fig = plt.figure(figsize=(size_px / 100, size_px / 100), dpi=100)
        else:
            self.fig = Figure(figsize=(size_px / 100, size_px / 100), dpi=100)
            FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(1, 1, 1)

    def draw(self, scene: Callable[[Any, np.ndarray], None], trajectory: np.ndarray) -> np.ndarray | None:
        self.ax.clear()
        scene(self.ax, trajectory)
        self.fig.tight_layout()
        if self.mode == "human":
            self.fig.canvas.draw_idle()
            self._plt.pause(1.0 / self.fps)
            return None
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]

    def close(self) -> None:
        if self.mode == "human":
            self._plt.close(self.fig)
