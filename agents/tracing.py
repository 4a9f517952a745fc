"""A task model's torch functions as SymPy expressions: the one tracing the planners' code paths share.

Three consumers translate a task's functions once instead of evaluating them in torch: the
native planner kernel prints them as C (:mod:`agents.native_planner`), the IPOPT agent
lambdifies them onto CasADi (:mod:`agents.nlp`) and the smoothed costs onto torch
(:mod:`agents.smoothing`). All of them trace on the same symbols, made here: the state
``x0..``, the input ``u0..`` and the goal ``g0..`` (real SymPy symbols, so two traces of one task
give identical expressions). The costs take the goal as an input: it moves at reset
(``TaskModel.set_goal``), so a trace must not bake in the goal of the moment.

Errors are :class:`~wrappers.cbf.symbolic.UnsupportedGraphError` naming the function; each
consumer turns them into its own (``NativeUnavailableError`` for the kernel, ``ValueError`` for
the IPOPT agent and the smoothing).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import sympy as sp
import torch
from torch import Tensor

from safe_nav_envs.tasks.base import TaskModel
from wrappers.cbf.symbolic import trace_flat

__all__ = ["Arguments", "TaskSymbols", "with_goal"]


def with_goal(task: TaskModel, fn: Callable[..., Tensor]) -> Callable[..., Tensor]:
    """``fn(*args, goal)``: ``fn(*args)`` with ``task.goal`` set to ``goal`` while it runs (restored after).

    The goal moves at reset (``TaskModel.set_goal``), so a traced cost takes it as an input
    instead of baking the goal of the moment into its expressions.
    """

    def run(*args: Tensor) -> Tensor:
        *rest, goal = args
        saved = task.goal
        task.goal = goal
        try:
            return fn(*rest)
        finally:
            task.goal = saved

    return run


#: Which of a task's quantities a traced function takes, in this order: ``"x"`` the state,
#: ``"xu"`` state and input, ``"xg"`` / ``"xug"`` the same and the goal last.
Arguments = Literal["x", "xu", "xg", "xug"]


@dataclass(frozen=True)
class TaskSymbols:
    """The SymPy symbols of a task's state, input and goal, and the example tensors a trace runs at.

    Attributes:
        task: The task model.
        xs: ``nx`` symbols ``x0..`` of the state.
        us: ``nu`` symbols ``u0..`` of the input.
        gs: Symbols ``g0..`` of the flattened goal.
        x_example, u_example, g_example: Float64 tensors the traced functions run at: the zero
            state, the input box's centre and the task's current goal (shape operators and
            constants are resolved at these values; the expressions hold for every value).
    """

    task: TaskModel
    xs: tuple[sp.Symbol, ...]
    us: tuple[sp.Symbol, ...]
    gs: tuple[sp.Symbol, ...]
    x_example: Tensor
    u_example: Tensor
    g_example: Tensor

    @classmethod
    def of(cls, task: TaskModel) -> TaskSymbols:
        """The symbols and examples of ``task`` (its ``nx``, ``nu``, input box and goal)."""
        ng = int(task.goal.numel())
        return cls(
            task=task,
            xs=tuple(sp.symbols(f"x0:{task.nx}", real=True)),
            us=tuple(sp.symbols(f"u0:{task.nu}", real=True)),
            gs=tuple(sp.symbols(f"g0:{ng}", real=True)),
            x_example=torch.zeros(task.nx, dtype=torch.float64),
            u_example=((task.u_low + task.u_high) / 2).to(torch.float64),
            g_example=task.goal.detach().to(torch.float64).reshape(-1).clone(),
        )

    def trace(self, fn: Callable[..., Tensor], arguments: Arguments, size: int | None, what: str) -> list[sp.Expr]:
        """``fn`` called on the ``arguments``' symbols: its elements, flattened, as SymPy expressions.

        Args:
            fn: A torch function of the tensors ``arguments`` names, in that order.
            arguments: Which symbols it takes (:data:`Arguments`).
            size: The number of values it must give; ``None``: any.
            what: Its name in an error.

        Raises:
            UnsupportedGraphError: the tracer cannot take ``fn``, or it gives another number of
                values than ``size`` (naming ``what``).
        """
        symbols = {"x": self.xs, "u": self.us, "g": self.gs}
        examples = {"x": self.x_example, "u": self.u_example, "g": self.g_example}
        return trace_flat(
            fn, [examples[a] for a in arguments], [np.array(symbols[a], dtype=object) for a in arguments], size, what
        )

    def costs(self) -> tuple[sp.Expr, sp.Expr]:
        """``(r(x, u; goal), phi(x; goal))``: the running cost on ``xs, us, gs`` and the terminal cost on ``xs, gs``.

        Exact; :func:`agents.smoothing.smoothed` rounds their kinks off.

        Raises:
            UnsupportedGraphError: a cost the tracer cannot take, or one that gives other than
                one value per state.
        """
        task = self.task
        (running,) = self.trace(with_goal(task, task.running_cost), "xug", 1, "task.running_cost")
        (terminal,) = self.trace(with_goal(task, task.terminal_cost), "xg", 1, "task.terminal_cost")
        return running, terminal
