"""Smoothed costs: the task's running and terminal cost with every kink of a square root rounded off.

The SafeNav running cost ``||p - goal||`` has no derivative where the position meets the goal,
and a hovering quadrotor's plan sits there for many steps: gradient methods stall at that cone
point (GMPC's line search finds no decrease and stops, DECISIONS.md#gmpc-cost-smoothing) and
IPOPT's Newton steps need a derivative (DECISIONS.md#ipopt-baseline). Smoothing by ``eps``
replaces every ``sqrt(a)`` (and ``1/sqrt(a)``) of the *traced* costs by ``sqrt(a + eps^2)`` and
every ``|a|`` by ``sqrt(a^2 + eps^2)``: a stage's cost moves by at most ``eps`` (by
``eps^2 / (2 d)`` at distance ``d``). The dynamics, the constraints and the cost an episode
reports are never smoothed.

One mechanism for every planner: :func:`smoothed` rewrites a SymPy expression (the IPOPT agent
lambdifies the result onto CasADi, :mod:`agents.nlp`); :class:`SmoothedCosts` traces a task's
costs once (:class:`agents.tracing.TaskSymbols`, the goal as an input), smooths them and
lambdifies them onto torch, the reference the planners' torch backend evaluates and the
generated C kernel (:mod:`agents.native_planner`, which prints the same expressions) is checked
against.
"""

from __future__ import annotations

import math

import sympy as sp
import torch
from torch import Tensor

from agents.tracing import TaskSymbols
from safe_nav_envs.tasks.base import TaskModel
from wrappers.cbf.symbolic import UnsupportedGraphError

__all__ = ["SmoothedCosts", "check_cost_smoothing", "smoothed"]


def check_cost_smoothing(eps: object) -> float:
    """``eps`` as a float if it is a finite number ``>= 0`` (a planner's ``cost_smoothing``).

    Raises:
        ValueError: anything else, naming the value.
    """
    if isinstance(eps, bool) or not (isinstance(eps, (int, float)) and math.isfinite(eps) and eps >= 0):
        raise ValueError(f"cost_smoothing must be finite and >= 0, got {eps!r}")
    return float(eps)


def smoothed(expr: sp.Expr, eps: float) -> sp.Expr:
    """``expr`` with every ``sqrt(a)`` / ``1/sqrt(a)`` as ``sqrt(a + eps^2)`` and ``|a|`` as ``sqrt(a^2 + eps^2)``.

    ``eps == 0`` returns ``expr`` unchanged.
    """
    if eps == 0:
        return expr
    e2 = sp.Float(eps * eps)
    half = (sp.S.Half, -sp.S.Half)
    expr = expr.replace(lambda a: a.is_Pow and a.exp in half, lambda a: sp.Pow(a.base + e2, a.exp))
    return expr.replace(lambda a: isinstance(a, sp.Abs), lambda a: sp.sqrt(a.args[0] ** 2 + e2))


class SmoothedCosts:
    """A task's running and terminal cost, traced, smoothed by ``eps`` and evaluated in torch.

    Args:
        task: The task model; its ``running_cost`` and ``terminal_cost`` are traced once (the
            goal as an input: :meth:`running_cost` reads ``task.goal`` at every call).
        eps: ``> 0``, in the costs' units (m for the SafeNav distance cost).

    Attributes:
        eps: The smoothing.
        xs, us, gs: The SymPy symbols of the state, the input and the goal.
        running, terminal: The smoothed SymPy expressions (one each) of ``r(x, u; goal)`` and
            ``phi(x; goal)``.

    Raises:
        ValueError: ``eps`` not finite and ``> 0``, or a cost the tracer cannot translate (or
            that does not give one value), naming it.
    """

    def __init__(self, task: TaskModel, eps: float) -> None:
        if not (isinstance(eps, (int, float)) and math.isfinite(eps) and eps > 0):
            raise ValueError(f"cost smoothing eps must be finite and > 0, got {eps!r}")
        self.task, self.eps = task, float(eps)
        symbols = TaskSymbols.of(task)
        self.xs, self.us, self.gs = list(symbols.xs), list(symbols.us), list(symbols.gs)
        try:
            running, terminal = symbols.costs()
        except UnsupportedGraphError as exc:
            raise ValueError(f"cost smoothing: {exc}") from exc
        self.running, self.terminal = smoothed(running, self.eps), smoothed(terminal, self.eps)
        self._running = sp.lambdify([*self.xs, *self.us, *self.gs], self.running, modules="torch")
        self._terminal = sp.lambdify([*self.xs, *self.gs], self.terminal, modules="torch")

    def running_cost(self, x: Tensor, u: Tensor) -> Tensor:
        """Smoothed ``r(x, u)``: ``x (..., nx)``, ``u (..., nu)`` (broadcast) -> ``(...)``."""
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        x, u = x.expand(*batch, x.shape[-1]), u.expand(*batch, u.shape[-1])
        goal = self.task.goal.to(x).reshape(-1)
        return _as_batch(self._running(*x.unbind(-1), *u.unbind(-1), *goal.unbind(-1)), batch, x)

    def terminal_cost(self, x: Tensor) -> Tensor:
        """Smoothed ``phi(x)``: ``x (..., nx)`` -> ``(...)``."""
        goal = self.task.goal.to(x).reshape(-1)
        return _as_batch(self._terminal(*x.unbind(-1), *goal.unbind(-1)), x.shape[:-1], x)


def _as_batch(value: Tensor | float, batch: torch.Size | tuple[int, ...], like: Tensor) -> Tensor:
    """A lambdified value (a tensor, or a Python number for a constant expression) as a ``batch`` tensor."""
    out = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    return out.expand(batch) if out.shape != batch else out
