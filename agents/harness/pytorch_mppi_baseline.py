"""The public ``pytorch_mppi`` package's MPPI on a SafeNav task model: the outside speed reference of MPPI.

:class:`PytorchMPPI` configures ``pytorch_mppi.MPPI`` (``pip install -e ".[bench]"``) on the
*same* problem as :class:`agents.mppi.MPPI` and takes its settings from an
:class:`~agents.mppi.MPPIConfig`, so that ``scripts/benchmark_planners.py`` can set one
against the other in one run. No dynamics or cost is written here:

- the dynamics are the task's torch Euler step (:meth:`~safe_nav_envs.TaskModel.step`);
- the cost is Problem 4's penalised cost of :func:`agents.planning.penalised_cost` with the
  weight, margin and ``penalty_on`` of the :class:`~agents.planning.PenalisedCost` given.
  ``pytorch_mppi`` hands its running cost the state *after* each step, where the SafeNav running
  cost is charged on the state before it, so the whole trajectory cost is computed in its
  ``terminal_state_cost`` hook (which receives every predicted state and input) with the start
  state put in front; the running-cost hook adds zero;
- the samples ``K``, horizon ``H``, temperature (``lambda_``), the input box (``u_min`` /
  ``u_max``) and the noise (``noise_sigma = diag(sigma^2)``, ``sigma`` the config's
  ``noise_sigma`` or ``noise_scale`` times the box's half range) are the config's; the
  plan starts at the box centre (``U_init``) and the shift fills the freed last step with
  the box centre (``u_init``).

What stays ``pytorch_mppi``'s own (its algorithm, not a setting this module can match):
it always adds the information-theoretic control-cost term ``lambda * sum_t u_t' Sigma^-1
e_t`` (``MPPIConfig.control_cost`` is off by default), it has no unperturbed nominal sample
(``include_nominal``; its ``sample_null_action`` samples the zero input instead, left off), and
the shift repeats the box centre where :func:`agents.planning.shift_plan` repeats the last input.
Its noise comes from torch's global generator, which :meth:`PytorchMPPI.reset` seeds.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.mppi import MPPIConfig
from agents.planning import PenalisedCost, action_box, num_threads, penalised_cost
from safe_nav_envs.tasks.base import TaskModel

__all__ = ["MISSING_MESSAGE", "PytorchMPPI", "pytorch_mppi_available"]

#: Why a run without the package has no ``pytorch_mppi`` row.
MISSING_MESSAGE = "pytorch_mppi is not installed (pip install -e '.[bench]'): its row is skipped"


def pytorch_mppi_available() -> bool:
    """Whether the ``pytorch_mppi`` package can be imported."""
    try:
        import pytorch_mppi  # noqa: F401
    except ImportError:
        return False
    return True


class PytorchMPPI:
    """``pytorch_mppi.MPPI`` on ``task``'s model and ``cost``, as a SafeNav :class:`~agents.Agent`.

    Args:
        task: The task model (its ``step`` is the dynamics).
        config: The MPPI settings to copy (``horizon``, ``samples``, ``temperature``,
            ``noise_scale`` / ``noise_sigma``, ``num_threads``, ``dtype``; see the module
            docstring for the ones ``pytorch_mppi`` has no equivalent of).
        cost: The penalised cost whose weight, margin and ``penalty_on`` the trajectory cost uses
            (e.g. :attr:`agents.mppi.MPPI.cost` of the MPPI it is compared with); default
            ``PenalisedCost.for_task`` of ``config``'s penalty fields.

    Raises:
        ImportError: ``pytorch_mppi`` is not installed (the message names the ``bench`` extra).
        ValueError: ``config.noise_sigma`` has not ``task.nu`` entries.
    """

    def __init__(self, task: TaskModel, config: MPPIConfig | None = None, cost: PenalisedCost | None = None) -> None:
        try:
            import pytorch_mppi
        except ImportError as err:
            raise ImportError(MISSING_MESSAGE) from err
        self.task = task
        self.config = MPPIConfig() if config is None else config
        cfg = self.config
        if cost is None:
            cost = PenalisedCost.for_task(task, cfg.penalty_weight, cfg.penalty_margin, cfg.penalty_on)
        self.cost = cost
        low, high = action_box(task, cfg.dtype)
        self._low, self._high = low, high
        self._mid = (high + low) / 2
        if cfg.noise_sigma is not None:
            if len(cfg.noise_sigma) != task.nu:
                raise ValueError(f"noise_sigma must have {task.nu} entries, got {len(cfg.noise_sigma)}")
            sigma = torch.tensor(cfg.noise_sigma, dtype=cfg.dtype)
        else:
            sigma = cfg.noise_scale * (high - low) / 2
        self._x0: Tensor | None = None
        self.mppi = pytorch_mppi.MPPI(
            dynamics=task.step,
            running_cost=self._no_running_cost,
            nx=task.nx,
            noise_sigma=torch.diag(sigma * sigma),
            num_samples=cfg.samples,
            horizon=cfg.horizon,
            terminal_state_cost=self._trajectory_cost,
            lambda_=cfg.temperature,
            u_min=low,
            u_max=high,
            u_init=self._mid.clone(),
            U_init=self._mid.expand(cfg.horizon, task.nu).clone(),
        )

    @classmethod
    def from_env(cls, env: Any, config: MPPIConfig | None = None, cost: PenalisedCost | None = None) -> PytorchMPPI:
        """Build from a SafeNav env (its public ``env.unwrapped.task``)."""
        return cls(env.unwrapped.task, config, cost)

    def _no_running_cost(self, state: Tensor, u: Tensor) -> Tensor:
        """The per-step hook: zero (the whole cost is in :meth:`_trajectory_cost`)."""
        return state.new_zeros(state.shape[0])

    def _trajectory_cost(self, states: Tensor, actions: Tensor) -> Tensor:
        """Problem 4's cost of every sample: ``states (M, K, H, nx)`` (after each step), ``actions (M, K, H, nu)``."""
        assert self._x0 is not None, "act sets the start state before pytorch_mppi rolls out"
        x0 = self._x0.expand(*states.shape[:2], 1, self.task.nx)
        X = torch.cat((x0, states), dim=-2)
        return penalised_cost(self.task, X, actions, self.cost.weight, self.cost.penalty_margin, self.cost.penalty_on)

    def reset(self, seed: int | None = None) -> None:
        """Start the next episode from the box-centre plan; seed torch's global generator if ``seed`` is given."""
        if seed is not None:
            torch.manual_seed(seed)
        self.mppi.U = self._mid.expand(self.config.horizon, self.task.nu).clone()
        self._x0 = None

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """``pytorch_mppi``'s command from ``info["state"]`` (or ``obs``): float64 ``(nu,)`` in the box."""
        state = info["state"] if info is not None and "state" in info else obs
        x = torch.as_tensor(np.asarray(state, dtype=np.float64), dtype=self.config.dtype)
        self._x0 = x
        with num_threads(self.config.num_threads), torch.no_grad():
            u = self.mppi.command(x)
        return torch.minimum(torch.maximum(u, self._low), self._high).numpy().astype(np.float64)
