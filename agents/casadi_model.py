"""A task model's functions in CasADi, translated from its torch functions: the IPOPT agent's model.

No dynamics or cost is written here: each of the task's torch functions (``step``,
``running_cost``, ``terminal_cost``, ``constraints``) is traced once into SymPy
(:class:`agents.tracing.TaskSymbols`, the filter's translation) and the SymPy expressions are
turned into CasADi ``SX`` expressions by ``sympy.lambdify`` with CasADi's functions as its
namespace; what ``lambdify`` would print as Python control flow (``Piecewise``, ``sign``, logic)
becomes CasADi's ``if_else``, ``sign`` and ``logic_*``. Every translation is checked against the
torch function at random points. The costs take the goal as an argument and may be smoothed
(:func:`agents.smoothing.smoothed`); the check compares the exact ones. Used by
:class:`agents.nlp.NLPMPC` (DECISIONS.md#ipopt-baseline).

CasADi is an optional dependency (``pip install -e ".[nlp]"``): this module imports it only when a
model is built (:func:`import_casadi`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sympy as sp
import torch

from agents.smoothing import smoothed
from agents.tracing import TaskSymbols
from safe_nav_envs.tasks.base import TaskModel
from wrappers.cbf.symbolic import UnsupportedGraphError

__all__ = ["CasadiMissingError", "CasadiModel", "casadi_functions", "import_casadi", "translate"]

#: Random points at which each CasADi translation is compared with its torch function.
_CHECK_POINTS = 8
_CHECK_TOL = 1e-9
_INSTALL_HINT = 'pip install -e ".[nlp]" (or pip install "casadi>=3.6")'


class CasadiMissingError(ImportError):
    """CasADi, the optional dependency of the IPOPT agent, is not installed (the ``nlp`` extra)."""


def import_casadi() -> Any:
    """The ``casadi`` module.

    Raises:
        CasadiMissingError: CasADi is not installed; the message names the ``nlp`` extra.
    """
    try:
        import casadi
    except ImportError as exc:
        raise CasadiMissingError(f"the IPOPT agent (agents.nlp) needs CasADi: {_INSTALL_HINT}") from exc
    return casadi


class _IfElse(sp.Function):
    """``if_else(c, a, b)``: a ``Piecewise`` as a function CasADi has (``casadi.if_else``)."""


class _Sign(sp.Function):
    """``sign(a)`` kept as a function (lambdify prints ``sign`` as a Python conditional)."""


class _And(sp.Function):
    """Logical and, for ``casadi.logic_and``."""


class _Or(sp.Function):
    """Logical or, for ``casadi.logic_or``."""


class _Not(sp.Function):
    """Logical not, for ``casadi.logic_not``."""


def _piecewise(*args: Any) -> sp.Expr:
    """A ``Piecewise``'s ``(expr, cond)`` pairs as nested :class:`_IfElse`."""
    (value, cond), rest = args[0], args[1:]
    if cond is sp.true or not rest:
        return value
    return _IfElse(cond, value, _piecewise(*rest))


def _casadi_ready(expr: Any) -> sp.Expr:
    """``expr`` with what ``lambdify`` would print as Python control flow replaced by CasADi-able functions."""
    expr = sp.sympify(expr)
    if expr.has(sp.Piecewise):
        expr = expr.replace(sp.Piecewise, _piecewise)
    for old, new in ((sp.sign, _Sign), (sp.And, _And), (sp.Or, _Or), (sp.Not, _Not)):
        if expr.has(old):
            expr = expr.replace(old, lambda *a, new=new: new(*a))
    return expr


def _namespace(casadi: Any) -> dict[str, Any]:
    """The names ``lambdify``'s Python printer emits, as CasADi functions."""
    return {
        "sin": casadi.sin,
        "cos": casadi.cos,
        "tan": casadi.tan,
        "tanh": casadi.tanh,
        "atan": casadi.atan,
        "atan2": casadi.atan2,
        "exp": casadi.exp,
        "log": casadi.log,
        "sqrt": casadi.sqrt,
        "Abs": casadi.fabs,
        "abs": casadi.fabs,
        "Min": lambda *a: functools.reduce(casadi.fmin, a),
        "Max": lambda *a: functools.reduce(casadi.fmax, a),
        "min": lambda *a: functools.reduce(casadi.fmin, a),
        "max": lambda *a: functools.reduce(casadi.fmax, a),
        "_IfElse": casadi.if_else,
        "_Sign": casadi.sign,
        "_And": lambda *a: functools.reduce(casadi.logic_and, a),
        "_Or": lambda *a: functools.reduce(casadi.logic_or, a),
        "_Not": casadi.logic_not,
    }


def _to_casadi(casadi: Any, exprs: Sequence[sp.Expr], symbols: Sequence[Sequence[sp.Symbol]], args: Sequence[Any],
               what: str) -> Any:  # fmt: skip
    """The CasADi column of ``exprs`` with ``symbols[i]`` replaced by the elements of the CasADi vector ``args[i]``.

    Raises:
        ValueError: the expressions use a function CasADi does not have (``what`` names them).
    """
    ready = [_casadi_ready(e) for e in exprs]
    fn = sp.lambdify([list(s) for s in symbols], ready, modules=[_namespace(casadi), "math"], cse=True)
    elements = [[a[i] for i in range(a.shape[0])] for a in args]
    try:
        values = fn(*elements)
    except Exception as exc:  # a SymPy function without a CasADi twin fails in many ways
        raise ValueError(f"the IPOPT agent cannot translate {what} to CasADi: {type(exc).__name__}: {exc}") from exc
    return casadi.vertcat(*[casadi.SX(v) if isinstance(v, int | float) else v for v in values])


@dataclass(frozen=True)
class CasadiModel:
    """A task's functions as CasADi ``Function``s (see :func:`casadi_functions`)."""

    step: Any
    running: Any
    terminal: Any
    constraints: Any
    nc: int


def casadi_functions(task: TaskModel, cost_smoothing: float = 0.0) -> dict[str, Any]:
    """The task's step, costs and constraints as CasADi ``Function``s, translated from its torch functions.

    Each is traced once (:class:`agents.tracing.TaskSymbols`) and lambdified onto CasADi
    ``SX`` symbols, then compared with the torch function at random points.

    Args:
        task: The task model.
        cost_smoothing: ``eps`` of the smoothed costs (module docstring); ``0``: exact.

    Returns:
        ``{"step": (x (nx,), u (nu,)) -> (nx,), "running": (x, u, goal) -> (1,), "terminal": (x, goal)
        -> (1,), "constraints": x -> (nc,)}``; ``goal`` is the task's goal, flattened (it moves at
        reset, so the costs take it as an argument).

    Raises:
        CasadiMissingError: CasADi is missing.
        ValueError: a function cannot be translated, or its translation differs from torch.
    """
    m = translate(import_casadi(), task, float(cost_smoothing))
    return {"step": m.step, "running": m.running, "terminal": m.terminal, "constraints": m.constraints}


def translate(casadi: Any, task: TaskModel, eps: float) -> CasadiModel:
    """The CasADi functions of ``task`` (costs smoothed by ``eps``), each checked against torch.

    Raises:
        ValueError: a function cannot be translated, or its translation differs from torch.
    """
    nx, nu = task.nx, task.nu
    syms = TaskSymbols.of(task)
    xs, us, gs = list(syms.xs), list(syms.us), list(syms.gs)
    X, U, G = casadi.SX.sym("x", nx), casadi.SX.sym("u", nu), casadi.SX.sym("goal", len(gs))
    try:
        step = syms.trace(task.step, "xu", nx, "task.step")
        # The goal moves at reset (TaskModel.set_goal): the costs take it as an argument, the solver as a parameter.
        r, t = syms.costs()
        cons = syms.trace(task.constraints, "x", None, "task.constraints")
    except UnsupportedGraphError as exc:
        raise ValueError(f"the IPOPT agent cannot translate the task to CasADi: {exc}") from exc
    running, terminal = [r], [t]

    def fn(name: str, exprs: Sequence[sp.Expr], with_u: bool, with_goal: bool = False) -> Any:
        syms, args = ([xs, us], [X, U]) if with_u else ([xs], [X])
        if with_goal:
            syms, args = [*syms, gs], [*args, G]
        return casadi.Function(name, args, [_to_casadi(casadi, exprs, syms, args, f"task.{name}")])

    model = CasadiModel(
        step=fn("step", step, True),
        running=fn("running_cost", [smoothed(e, eps) for e in running], True, True),
        terminal=fn("terminal_cost", [smoothed(e, eps) for e in terminal], False, True),
        constraints=fn("constraints", cons, False),
        nc=len(cons),
    )
    if eps > 0:  # the check compares the exact costs: the smoothed ones differ from torch's by design
        exact_running = fn("running_cost", running, True, True)
        exact_terminal = fn("terminal_cost", terminal, False, True)
        _check(task, CasadiModel(model.step, exact_running, exact_terminal, model.constraints, model.nc))
    else:
        _check(task, model)
    return model


def _check(task: TaskModel, model: CasadiModel) -> None:
    """Compare the (unsmoothed) CasADi functions with the torch ones at random states and inputs in the box.

    Raises:
        ValueError: a translation differs by more than ``1e-9`` (relative), naming the function.
    """
    rng = np.random.default_rng(0)
    low, high = task.u_low.numpy(), task.u_high.numpy()
    for _ in range(_CHECK_POINTS):
        x = rng.normal(size=task.nx)
        u = low + rng.uniform(size=task.nu) * (high - low)
        xt, ut = torch.as_tensor(x), torch.as_tensor(u)
        goal = task.goal.detach().to(torch.float64).reshape(-1).numpy()
        with torch.no_grad():
            pairs = (
                ("step", model.step(x, u), task.step(xt, ut)),
                ("running_cost", model.running(x, u, goal), task.running_cost(xt, ut)),
                ("terminal_cost", model.terminal(x, goal), task.terminal_cost(xt)),
                ("constraints", model.constraints(x), task.constraints(xt)),
            )
        for name, got, ref in pairs:
            want = np.asarray(ref, dtype=np.float64).reshape(-1)
            have = np.asarray(got, dtype=np.float64).reshape(-1)
            if not np.all(np.isfinite(want)):
                continue
            if have.shape != want.shape or not np.allclose(have, want, rtol=_CHECK_TOL, atol=_CHECK_TOL):
                raise ValueError(f"the CasADi translation of task.{name} differs from torch at x={x}, u={u}")
