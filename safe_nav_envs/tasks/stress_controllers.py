"""A task model's stress controllers: the inputs nobody designed to be safe, the filter's stress tests.

:class:`StressControllers` is the part of :class:`~safe_nav_envs.tasks.base.TaskModel` that names
them (:attr:`~StressControllers.STRESS_CONTROLLERS`: uniformly random in the input box and full
input at the nearest constraint for every task, and a task's own, such as the quadrotor's attitude
hold); ``agents.StressAgent`` runs any of them and the stress suite (``agents.harness.stress``)
runs every one behind the filter.
"""

from __future__ import annotations

import warnings
from abc import abstractmethod
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor

from safe_nav_envs.tasks.renames import RenamedClassVar, adopt_renamed

__all__ = ["StressController", "StressControllers"]

#: ``(x (..., nx), w (..., nu)) -> u (..., nu)``: a stress controller; ``w`` is
#: uniform noise in ``[0, 1)`` drawn by the caller's generator (ignored by deterministic ones).
StressController = Callable[[Tensor, Tensor], Tensor]


class StressControllers:
    """The stress controllers of a task model (a base of :class:`~safe_nav_envs.tasks.base.TaskModel`)."""

    #: The stress controllers, name -> method ``(x (..., nx), w (..., nu)) -> u (..., nu)``:
    #: uniformly random in the box and full input at the nearest constraint; tasks add their own.
    STRESS_CONTROLLERS: ClassVar[Mapping[str, str]] = MappingProxyType(
        {"random": "uniform_input", "adversarial": "adversarial_input"}
    )
    #: Deprecated: the old name of :attr:`STRESS_CONTROLLERS` (a subclass that sets it still works, with a warning).
    NOMINAL_INPUTS: ClassVar[Any] = RenamedClassVar("STRESS_CONTROLLERS")

    if TYPE_CHECKING:  # what the controllers need of the task model
        nx: int
        nu: int
        u_low: Tensor
        u_high: Tensor

        @abstractmethod
        def constraints(self, x: Tensor) -> Tensor: ...

        @abstractmethod
        def step(self, x: Tensor, u: Tensor) -> Tensor: ...

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """A subclass written against the old name ``NOMINAL_INPUTS`` keeps working, with a ``DeprecationWarning``."""
        super().__init_subclass__(**kwargs)
        adopt_renamed(cls, "NOMINAL_INPUTS", "STRESS_CONTROLLERS")

    def nominal_inputs(self) -> dict[str, StressController]:
        """Deprecated: :meth:`stress_controllers` (kept one release)."""
        warnings.warn("nominal_inputs() is deprecated: use stress_controllers()", DeprecationWarning, stacklevel=2)
        return self.stress_controllers()

    def stress_controllers(self) -> dict[str, StressController]:
        """The stress controllers a safety filter must survive, by name (:attr:`STRESS_CONTROLLERS`).

        ``agents.StressAgent`` runs any of them in the evaluation loop.
        """
        return {name: getattr(self, method) for name, method in self.STRESS_CONTROLLERS.items()}

    def uniform_input(self, x: Tensor, w: Tensor) -> Tensor:
        """``u_low + w (u_high - u_low)``: uniform in the box for ``w (..., nu)`` uniform in ``[0, 1)``."""
        del x
        low, high = self.u_low.to(w), self.u_high.to(w)
        return low + w * (high - low)

    def adversarial_input(self, x: Tensor, w: Tensor | None = None) -> Tensor:
        """Full input driving at the nearest constraint: ``(..., nx) -> (..., nu)`` on the box's corners (``w`` unused).

        The default picks the corner of the input box that lowers the constraint
        nearest to violation most over two Euler steps (so that inputs acting
        through a velocity count too); tasks override it with a geometric rule.
        """
        del w
        nu = self.nu
        corners = torch.cartesian_prod(*[torch.stack((self.u_low, self.u_high)).to(x)[:, i] for i in range(nu)])
        corners = corners.reshape(-1, nu)  # (C, nu)
        nearest = self.constraints(x).argmin(-1, keepdim=True)  # (..., 1)
        xc = x.unsqueeze(-2).expand(*x.shape[:-1], corners.shape[0], self.nx)
        ahead = self.step(self.step(xc, corners), corners)  # (..., C, nx)
        index = nearest.unsqueeze(-2).expand(*nearest.shape[:-1], corners.shape[0], 1)
        value = self.constraints(ahead).gather(-1, index).squeeze(-1)  # (..., C)
        return corners[value.argmin(-1)]
