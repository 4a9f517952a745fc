"""The task models' stress-test controllers (uniformly random, adversarial, attitude hold) as agents.

A safety filter promises to correct *any* nominal action; these are the
nominal actions nobody designed to be safe. Each is a named
:data:`~safe_nav_envs.tasks.base.StressController` of the task model
(``task.stress_controllers()``: ``"random"`` and ``"adversarial"`` for every task,
plus the task's own), run here behind the :class:`~agents.Agent` protocol and,
for many episodes at once, as a batch planner of
:func:`agents.harness.episodes.evaluate` (vector env or env factory). The noise ``w`` a controller
may use comes from one generator per episode, seeded by ``reset``, so that
episode ``i`` draws the same actions alone or in any batch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.planning import action_box, to_state_batch
from safe_nav_envs.tasks.base import TaskModel

__all__ = ["StressAgent", "StressAgentConfig"]


@dataclass(frozen=True)
class StressAgentConfig:
    """Settings of :class:`StressAgent`.

    Attributes:
        controller: Name of one of ``task.stress_controllers()`` (``"random"``,
            ``"adversarial"``, or a task's own such as the quadrotor's ``"hold_random"``).
        seed: Seed of the noise generator until ``reset`` is given one.
    """

    controller: str = "random"
    seed: int = 0


class StressAgent:
    """One of the task model's stress controllers as an agent and a batch planner.

    Args:
        task: The task model.
        config: Which controller; default ``"random"``.

    Raises:
        ValueError: the task has no controller of that name (the message lists its names).
    """

    def __init__(self, task: TaskModel, config: StressAgentConfig | None = None) -> None:
        self.task = task
        self.config = StressAgentConfig() if config is None else config
        controllers = task.stress_controllers()
        if self.config.controller not in controllers:
            raise ValueError(
                f"{type(task).__name__} has no stress controller {self.config.controller!r}; "
                f"it has: {', '.join(sorted(controllers))}"
            )
        self._controller = controllers[self.config.controller]
        self._low, self._high = action_box(task)
        self._rngs = [np.random.default_rng(self.config.seed)]

    @classmethod
    def from_env(cls, env: Any, config: StressAgentConfig | None = None) -> StressAgent:
        """Build from a SafeNav env (its public ``env.unwrapped.task``)."""
        return cls(env.unwrapped.task, config)

    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        """Reseed the noise: one seed, or one per problem of the next batches (``None``: continue)."""
        if isinstance(seed, int):
            self._rngs = [np.random.default_rng(seed)]
        elif seed is not None:
            self._rngs = [np.random.default_rng(int(s)) for s in seed]

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """The controller's input at ``info["state"]`` (or ``obs``), float64 ``(nu,)`` in the box."""
        state = info["state"] if info is not None and "state" in info else obs
        return self.plan(torch.as_tensor(np.asarray(state, dtype=np.float64)))[0].numpy()

    def plan(self, x: Tensor | np.ndarray) -> Tensor:
        """Inputs ``(B, nu)`` for states ``x (B, nx)`` (or ``(nx,)``), inside the box.

        Raises:
            ValueError: a wrong or non-finite state, or per-problem seeds for another batch size.
        """
        xb, _ = to_state_batch(self.task, x, torch.float64)
        B = xb.shape[0]
        if len(self._rngs) == 1:
            w = self._rngs[0].random((B, self.task.nu))
        elif len(self._rngs) == B:
            w = np.stack([rng.random(self.task.nu) for rng in self._rngs])
        else:
            raise ValueError(f"reset gave {len(self._rngs)} per-problem seeds, but the batch has {B} problems")
        with torch.no_grad():
            u = self._controller(xb, torch.as_tensor(w))
        return torch.minimum(torch.maximum(u, self._low), self._high)
