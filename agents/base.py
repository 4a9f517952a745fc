"""The one interface every agent implements: planners, RL policies, anything else."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Agent", "ReportsStatus"]


@runtime_checkable
class Agent(Protocol):
    """A controller the evaluation loop can run.

    ``reset`` is called at the start of every episode with that episode's seed
    (or None); ``act`` maps the env's raw observation (and the info dict of the
    last ``reset``/``step``, which carries ``info["state"]``) to an action
    inside the env's action box, as a float array of shape ``(nu,)``.
    """

    def reset(self, seed: int | None = None) -> None:
        """Prepare for a new episode (clear warm starts, reseed samplers)."""
        ...

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """Return the action ``(nu,)`` for observation ``obs``."""
        ...


@runtime_checkable
class ReportsStatus(Protocol):
    """An agent that says how each of its solves went (the IPOPT agent: its solver status).

    ``last_status`` holds one short string per problem of the latest ``act`` (one) or
    ``plan`` (one per row of the batch); the episode core counts them per episode into
    ``EpisodeRecord.solver_status``. Agents without it record nothing there.
    """

    @property
    def last_status(self) -> tuple[str, ...]:
        """The status of each problem of the latest ``act`` / ``plan``."""
        ...
