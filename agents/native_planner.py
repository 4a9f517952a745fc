"""Problem 4's cost, its adjoint gradient and GMPC's batched L-BFGS as generated C, called through ``ctypes``.

The eager planners spend their time in torch dispatch (one GMPC step: 20 L-BFGS iterations,
each a batched rollout and its autograd, tens of milliseconds), ``torch.compile`` builds for
minutes. Here the task's own torch functions are traced once per stage to SymPy
(:func:`wrappers.cbf.symbolic.trace_sympy`, the translation the filter's kernels and
:mod:`agents.nlp` use): the step ``F(x, u)``, the running cost ``r(x, u)``, the terminal cost
``phi(x)`` and the penalised function ``l(x)`` (``task.safety``, or the backup certificate: below);
SymPy differentiates them (``dF/dx``, ``dF/du``, ``dr/dx``, ``dr/du``, ``dl/dx``, ``dphi/dx``), prints them as C with
common subexpressions shared, and the fixed C loop of :mod:`agents.native_planner_source` does the rest:
the rollout and penalised cost of a batch of plans (:meth:`PlannerKernel.values`, MPPI's
samples), the adjoint gradient w.r.t. the reparametrised plan (:meth:`PlannerKernel.value_gradient`)
and the whole batched L-BFGS of :mod:`agents.lbfgs` (:meth:`PlannerKernel.solve`): one GMPC
control step is one ``ctypes`` call. Nothing model-specific is written by hand; the torch code
(:mod:`agents.planning`, :mod:`agents.lbfgs`) stays the reference the kernel is tested against
(``tests/agents/test_native_planner.py``).

The library is compiled with the system C compiler into the private, verified per-user cache of
:func:`wrappers.cbf.compiler.compile_source`; a second build of the same task in a process (or a
later process) reuses it, so a build costs the trace and the SymPy work (about a second) after
the first compile. Every generated map is compared with its torch function (values and
autograd derivatives) at a few random points when the kernel is built.

With ``penalty_on="backup"`` (the filter-aware penalty of GMPC-CBF) the penalised function is the
task's backup certificate ``task.backup_margin``: per backup of ``task.make_backup_specs()`` its
closed-loop step ``F(x, pi_b(x))`` and Jacobian, its constraints and its backup set are generated,
and a fixed C loop rolls each backup out, keeps the lowest value and its gradient (forward
``d x_k / d x_0``), and takes the largest over the backups, as autograd does through the eager
certificate's min/max (:data:`agents.native_planner_source.CERTIFICATE_TEMPLATE`). A parameter box
is not generated (:class:`~wrappers.cbf.compiler.NativeUnavailableError`).
Measurements: DECISIONS.md#gmpc-native.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import sympy as sp
import torch
from torch import Tensor

from agents.native_planner_source import CERTIFICATE_TEMPLATE, PLANNER_TEMPLATE
from agents.planning import PenalisedCost, action_box
from agents.smoothing import SmoothedCosts
from agents.tracing import TaskSymbols
from safe_nav_envs.tasks.base import TaskModel
from wrappers.cbf.compiler import NativeUnavailableError, compile_source
from wrappers.cbf.symbolic import UnsupportedGraphError, c_printable

__all__ = [
    "BACKENDS",
    "REPARAMS",
    "NativeUnavailableError",
    "PlannerKernel",
    "build_planner_kernel",
    "native_requested",
    "planner_kernel_or_none",
]

#: The planners' backends (``GMPCConfig.backend``, ``MPPIConfig.backend``): ``"auto"`` (the default)
#: is ``"native"`` where the config allows it and the kernel builds, else ``"torch"``.
BACKENDS: tuple[str, ...] = ("auto", "torch", "native")

#: The plan variables the kernel takes: ``U = mid + half tanh(s Z)``, ``mid + half sin(s Z)`` (``s`` a slope per
#: input, 1 without one), or ``U`` itself.
REPARAMS: dict[str, int] = {"tanh": 0, "sin": 1, "identity": 2}

#: Random points at which the generated maps are compared with torch when a kernel is built.
_CHECK_POINTS = 4
#: Relative (and absolute) tolerance of that check.
_CHECK_TOL = 1e-9

_I, _D, _P = ctypes.c_int, ctypes.c_double, ctypes.c_void_p


def _c_body(outputs: Sequence[tuple[str, Sequence[sp.Expr]]], inputs: Sequence[tuple[str, Sequence[sp.Symbol]]]) -> str:
    """C statements ``name[i] = expr_i`` for every output (common subexpressions shared) of the named input arrays."""
    flat = [c_printable(sp.sympify(e)) for _, exprs in outputs for e in exprs]
    replacements, reduced = sp.cse(flat, symbols=sp.numbered_symbols("t_"))
    subs = {s: sp.Symbol(f"{name}[{i}]") for name, syms in inputs for i, s in enumerate(syms)}
    lines = [f"    const double {sym} = {sp.ccode(expr.xreplace(subs))};" for sym, expr in replacements]
    it = iter(reduced)
    for name, exprs in outputs:
        for i in range(len(exprs)):
            lines.append(f"    {name}[{i}] = {sp.ccode(sp.sympify(next(it)).xreplace(subs))};")
    unused = [f"    (void){name};" for name, _ in inputs if not any(f"{name}[" in line for line in lines)]
    return "\n".join(unused + lines)


#: The goal the costs read (the prelude of every planner kernel): set by ``set_goal`` before each call.
_GOAL_SOURCE = """
static double GOAL[{ng}];
void set_goal(int n, const double* g) {{ for (int i = 0; i < n; ++i) GOAL[i] = g[i]; }}
"""

#: One lock per loaded library: its GOAL is process-wide and ctypes releases the GIL during a call.
_GOAL_LOCKS: dict[int, threading.Lock] = {}


def _jacobian(exprs: Sequence[sp.Expr], syms: Sequence[sp.Symbol]) -> list[sp.Expr]:
    """Row-major ``d exprs_i / d syms_j``."""
    return [sp.diff(e, s) for e in exprs for s in syms]


def _arr(x: np.ndarray | Tensor) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().numpy()
    return np.ascontiguousarray(x, dtype=np.float64)


class PlannerKernel:
    """The compiled planner of one task and penalised cost (see the module docstring).

    Methods take float64 arrays (numpy, or CPU tensors) and return C-contiguous numpy arrays.

    Attributes:
        nx: State dimension.
        nu: Input dimension.
        weight: ``lambda`` of the penalty.
        penalty_margin: ``delta`` of the penalty.
        mid: The input box's centre ``(nu,)``.
        half: Its half-widths ``(nu,)``.
        digest: The sha256 of the generated C source (equal digests: the same kernel).
        task: The task model whose current ``goal`` every call uses (the goal moves at reset; the
            kernel reads it at each call, everything else is fixed when the kernel is built).
    """

    def __init__(
        self, lib: ctypes.CDLL, nx: int, nu: int, weight: float, penalty_margin: float,
        mid: np.ndarray, half: np.ndarray, digest: str, task: TaskModel,
    ) -> None:  # fmt: skip
        self.nx, self.nu, self.weight, self.penalty_margin, self.digest = nx, nu, weight, penalty_margin, digest
        self.mid, self.half = _arr(mid), _arr(half)
        # Addresses fixed for the kernel's life (numpy's .ctypes.data costs about 1 us a call).
        self._mid_p, self._half_p = self.mid.ctypes.data, self.half.ctypes.data
        self._steps: dict[tuple[float, ...], tuple[np.ndarray, int]] = {}
        self.task = task
        self._set_goal_c = lib.set_goal
        self._set_goal_c.argtypes = [_I, _P]
        self._set_goal_c.restype = None
        self._lock = _GOAL_LOCKS.setdefault(ctypes.cast(lib.set_goal, ctypes.c_void_p).value or 0, threading.Lock())
        self._values, self._vg, self._solve, self._stage = lib.values, lib.value_gradient, lib.solve, lib.stage
        self._values.argtypes = [_I, _P, _I, _P, _I, _I, _D, _D, _P, _P, _P]
        self._values.restype = _I
        self._vg.argtypes = [_I, _P, _P, _I, _I, _D, _D, _P, _P, _P, _P, _P]
        self._vg.restype = _I
        self._solve.argtypes = [_I, _P, _P, _I, _I, _D, _D, _P, _P, _P, _I, _I, _I, _P, _I, _D, _D, _D, *[_P] * 5]
        self._solve.restype = _I
        self._stage.argtypes = [_P] * 16
        self._stage.restype = None
        self._backup_plan = lib.backup_plan
        self._backup_plan.argtypes = [_I, _P, _I, _P, _P, _P]
        self._backup_plan.restype = None
        #: Whether :meth:`backup_plan` rolls the task's backup controller out (set by the build).
        self.has_backup_plan = False

    @contextlib.contextmanager
    def _current_goal(self) -> Iterator[None]:
        """Hold the library's lock with its ``GOAL`` set to the task's current goal."""
        goal = self.task.goal
        if not (goal.dtype == torch.float64 and goal.device.type == "cpu" and goal.is_contiguous()):
            goal = torch.from_numpy(_arr(goal.reshape(-1)))
        with self._lock:
            self._set_goal_c(goal.numel(), goal.data_ptr())  # goal stays referenced until the call returns
            yield

    def _slope_address(self, slope: np.ndarray | None) -> int | None:
        """The address of a slope array ``(nu,)`` (C-contiguous float64), or ``None`` (NULL: 1)."""
        if slope is None:
            return None
        if not (
            isinstance(slope, np.ndarray)
            and slope.shape == (self.nu,)
            and slope.dtype == np.float64
            and slope.flags.c_contiguous
        ):
            shape = getattr(slope, "shape", None)
            raise ValueError(f"slope must be a C-contiguous float64 array of shape ({self.nu},), got {shape}")
        return int(slope.ctypes.data)

    def _reparam(self, reparam: str) -> int:
        try:
            return REPARAMS[reparam]
        except KeyError:
            raise ValueError(f"reparam must be one of {tuple(REPARAMS)}, got {reparam!r}") from None

    def values(self, x0: np.ndarray | Tensor, U: np.ndarray | Tensor) -> np.ndarray:
        """Problem 4's cost of plans: ``x0 (B, nx)``, ``U (B, K, H, nu)`` (inputs, not clipped) -> ``(B, K)``.

        Raises:
            ValueError: ``x0`` or ``U`` of another shape.
            MemoryError: the kernel's scratch could not be allocated.
        """
        x, u = _arr(x0), _arr(U)
        B, K, H = u.shape[0], u.shape[1], u.shape[2]
        if x.shape != (B, self.nx) or u.shape[3:] != (self.nu,):
            raise ValueError(f"values needs x0 (B, {self.nx}) and U (B, K, H, {self.nu}), got {x.shape}, {u.shape}")
        out = np.empty((B, K))
        with self._current_goal():
            rc = self._values(B, x.ctypes.data, K, u.ctypes.data, H, 2, self.weight, self.penalty_margin,
                              self._mid_p, self._half_p, out.ctypes.data)  # fmt: skip
        if rc != 0:
            raise MemoryError("the planner kernel could not allocate its scratch")
        return out

    def value_gradient(
        self,
        x0: np.ndarray | Tensor,
        z: np.ndarray | Tensor,
        horizon: int,
        reparam: str = "tanh",
        slope: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cost and adjoint gradient: ``x0 (B, nx)``, ``z (B, H*nu)`` -> ``(f (B,), df/dz (B, H*nu))``.

        ``z`` are the ``reparam`` variables (``"identity"``: the inputs themselves); ``slope`` the
        reparametrisation's slope per input ``(nu,)`` (``U = mid + half * squash(slope * z)``;
        ``None``: 1, not used by ``"identity"``).

        Raises:
            ValueError: ``z`` or ``slope`` of another shape.
            MemoryError: the kernel's scratch could not be allocated.
        """
        slope_p = self._slope_address(slope)
        x, zz = _arr(x0), _arr(z)
        B = x.shape[0]
        f, g = np.empty(B), np.empty((B, horizon * self.nu))
        if zz.shape != g.shape:
            raise ValueError(f"z must have shape {g.shape}, got {zz.shape}")
        with self._current_goal():
            rc = self._vg(
                B, x.ctypes.data, zz.ctypes.data, horizon, self._reparam(reparam), self.weight, self.penalty_margin,
                self._mid_p, self._half_p, slope_p, f.ctypes.data, g.ctypes.data,
            )  # fmt: skip
        if rc != 0:
            raise MemoryError("the planner kernel could not allocate its scratch")
        return f, g

    def solve(
        self,
        x0: np.ndarray | Tensor,
        z0: np.ndarray | Tensor,
        horizon: int,
        reparam: str,
        budget: int,
        history: int,
        steps: Sequence[float],
        c1: float,
        tol_grad: float,
        tol_change: float,
        first: bool = False,
        slope: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The batched L-BFGS of :mod:`agents.lbfgs` from ``z0 (B, H*nu)`` at states ``x0 (B, nx)``.

        Args:
            x0: States ``(B, nx)``.
            z0: Starts ``(B, H*nu)`` in the ``reparam`` variables.
            horizon: ``H``.
            reparam: ``"tanh"``, ``"sin"`` or ``"identity"``.
            budget: Iterations at most.
            history: L-BFGS memory ``m``.
            steps: The line search's trial step sizes.
            c1: Armijo constant.
            tol_grad: Gradient max-norm stopping test.
            tol_change: Relative value-change stopping test.
            first: The line search takes the first accepted trial in the order of ``steps``
                (backtracking; the later trials are not evaluated) instead of the lowest one.
            slope: The reparametrisation's slope per input ``(nu,)``, C-contiguous float64 (its
                address is passed, so keep one array per caller), or ``None`` (1).

        Returns:
            ``(z (B, H*nu), f (B,), iterations (B,), loops (B,), failed (B,) bool)``: ``iterations``
            the accepted iterations per row, ``loops`` the iteration in which the row became done
            (the torch reference runs ``max(loops)`` iterations), ``failed`` a start whose value or
            gradient was not finite (``f`` is then that value, not NaN-masked).

        Raises:
            ValueError: ``slope`` of another shape.
            MemoryError: the kernel's scratch could not be allocated.
        """
        slope_p = self._slope_address(slope)
        x, z_start = _arr(x0), _arr(z0)
        B, n = z_start.shape
        key = tuple(steps)
        if key not in self._steps:
            st = _arr(np.asarray(steps, dtype=np.float64))
            self._steps[key] = (st, st.ctypes.data)
        st, st_p = self._steps[key]
        # The outputs in two blocks (one address each): z and f, then iterations, loops and failed.
        real, ints = np.empty(B * (n + 1)), np.empty(3 * B, np.int64)
        real_p, ints_p = real.ctypes.data, ints.ctypes.data
        reparam_code = self._reparam(reparam)
        with self._current_goal():
            rc = self._solve(
                B, x.ctypes.data, z_start.ctypes.data, horizon, reparam_code, self.weight, self.penalty_margin,
                self._mid_p, self._half_p, slope_p, budget, history, st.shape[0], st_p, int(first), c1, tol_grad,
                tol_change,
                real_p, real_p + 8 * B * n, ints_p, ints_p + 8 * B, ints_p + 16 * B,
            )  # fmt: skip
        if rc != 0:
            raise MemoryError("the planner kernel could not allocate its scratch")
        iters, loops, failed = ints[:B], ints[B : 2 * B], ints[2 * B :]
        return real[: B * n].reshape(B, n), real[B * n :], iters, loops, failed.astype(bool)

    def backup_plan(self, x0: np.ndarray | Tensor, horizon: int, low: np.ndarray | Tensor,
                    high: np.ndarray | Tensor) -> np.ndarray:  # fmt: skip
        """:func:`agents.planning.backup_plan` in C: ``x0 (B, nx)`` -> the backup's inputs ``(B, H, nu)``.

        Raises:
            ValueError: a kernel without the task's backup controller (:attr:`has_backup_plan`), or
                ``x0`` / the bounds of another shape.
        """
        if not self.has_backup_plan:
            raise ValueError("this planner kernel has no backup controller (the task has none, or it is not traceable)")
        x, lo, hi = _arr(x0), _arr(low), _arr(high)
        if x.ndim != 2 or x.shape[1] != self.nx or lo.shape != (self.nu,) or hi.shape != (self.nu,):
            raise ValueError(f"backup_plan needs x0 (B, {self.nx}) and bounds ({self.nu},), got {x.shape}, {lo.shape}")
        out = np.empty((x.shape[0], horizon, self.nu))
        self._backup_plan(x.shape[0], x.ctypes.data, horizon, lo.ctypes.data, hi.ctypes.data, out.ctypes.data)
        return out

    def stage(self, x: np.ndarray, u: np.ndarray) -> dict[str, np.ndarray]:
        """Every generated map at one point ``x (nx,)``, ``u (nu,)`` (the build's check against torch).

        Returns:
            ``{"step", "step_x" (nx, nx), "step_u" (nx, nu), "running", "running_x", "running_u",
            "penalised", "penalised_x", "terminal", "terminal_x"}`` and the values-only twins
            ``"step_value"``, ``"running_value"``, ``"penalised_value"``, ``"terminal_value"``.
        """
        nx, nu = self.nx, self.nu
        xa, ua = _arr(x), _arr(u)
        shapes = {
            "step": (nx,), "step_x": (nx, nx), "step_u": (nx, nu), "step_value": (nx,),
            "running": (1,), "running_x": (nx,), "running_u": (nu,), "running_value": (1,),
            "penalised": (1,), "penalised_x": (nx,), "penalised_value": (1,),
            "terminal": (1,), "terminal_x": (nx,), "terminal_value": (1,),
        }  # fmt: skip
        out = {k: np.empty(s) for k, s in shapes.items()}
        with self._current_goal():
            self._stage(xa.ctypes.data, ua.ctypes.data, *(a.ctypes.data for a in out.values()))
        return out


def _torch_stage(
    task: TaskModel, penalised: Callable[[Tensor], Tensor], x: np.ndarray, u: np.ndarray,
    costs: TaskModel | SmoothedCosts | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """The torch twins of :meth:`PlannerKernel.stage`'s maps (autograd derivatives; ``costs``: the cost functions)."""
    xt, ut = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(u, dtype=torch.float64)
    jac = torch.autograd.functional.jacobian
    c = task if costs is None else costs
    out = {
        "step": task.step(xt, ut),
        "step_x": jac(lambda a: task.step(a, ut), xt),
        "step_u": jac(lambda b: task.step(xt, b), ut),
        "running": c.running_cost(xt, ut).reshape(1),
        "running_x": jac(lambda a: c.running_cost(a, ut), xt),
        "running_u": jac(lambda b: c.running_cost(xt, b), ut),
        "penalised": penalised(xt).reshape(1),
        "penalised_x": jac(penalised, xt),
        "terminal": c.terminal_cost(xt).reshape(1),
        "terminal_x": jac(c.terminal_cost, xt),
    }
    return {k: v.detach().numpy().reshape(-1) for k, v in out.items()}


def _check(
    kernel: PlannerKernel, task: TaskModel, penalised: Callable[[Tensor], Tensor],
    costs: TaskModel | SmoothedCosts | None = None,
) -> None:  # fmt: skip
    """Compare every generated map with torch at random states and in-box inputs.

    Raises:
        NativeUnavailableError: a map differs by more than ``1e-9`` (relative), naming it.
    """
    rng = np.random.default_rng(0)
    low, high = task.u_low.numpy(), task.u_high.numpy()
    for _ in range(_CHECK_POINTS):
        x = rng.normal(size=task.nx)
        u = low + rng.uniform(size=task.nu) * (high - low)
        got = kernel.stage(x, u)
        for name, want in _torch_stage(task, penalised, x, u, costs).items():
            for key in (name, f"{name}_value") if f"{name}_value" in got else (name,):
                have = got[key].reshape(-1)
                if have.shape != want.shape or not np.allclose(have, want, rtol=_CHECK_TOL, atol=_CHECK_TOL,
                                                              equal_nan=True):  # fmt: skip
                    raise NativeUnavailableError(
                        f"the planner kernel's {key} differs from torch at x={x.tolist()}, u={u.tolist()}: "
                        f"{have.tolist()} against {want.tolist()}"
                    )


def _certificate(syms: TaskSymbols) -> str:
    """The ``{prelude}`` of the backup certificate (:data:`CERTIFICATE_TEMPLATE`) of ``syms.task``'s backups.

    The backups are those of ``task.certifier(backend="torch")``, whose ``lowest_torch`` is
    ``task.backup_margin``: ``task.make_backup_specs()`` (no parameter box), each spec's model,
    controller, constraints, backup set, steps and tightening.

    Raises:
        NativeUnavailableError: a spec without a model or with a parameter box.
        UnsupportedGraphError: a function the tracer cannot take.
    """
    task, xs = syms.task, list(syms.xs)
    specs = list(task.make_backup_specs().values())
    xo: list[tuple[str, Sequence[sp.Symbol]]] = [("x", xs)]
    parts, table, maxrows = [], [], 1
    for i, spec in enumerate(specs):
        if spec.model is None:
            raise NativeUnavailableError("the planner kernel's backup certificate needs each spec's model")
        cases = spec.cases(spec.model)
        if len(cases) != 1:
            raise NativeUnavailableError("the planner kernel's backup certificate takes no parameter box")
        model = cases[0][1].model
        terminal = spec.terminal if cases[0][1].terminal is None else cases[0][1].terminal
        controller = spec.controller

        def closed(x: Tensor, model: Any = model, controller: Any = controller) -> Tensor:
            return model.step(x, controller(x))

        step = syms.trace(closed, "x", len(xs), f"backup {i}'s closed loop")
        rows = syms.trace(spec.safety, "x", None, f"backup {i}'s constraints")
        sets = syms.trace(terminal, "x", None, f"backup {i}'s backup set")
        maxrows = max(maxrows, len(rows), len(sets))
        parts += [
            f"static void closed_value_{i}(const double* x, double* y) {{\n{_c_body([('y', step)], xo)}\n}}",
            f"static void closed_jacobian_{i}(const double* x, double* y, double* D) {{\n"
            f"{_c_body([('y', step), ('D', _jacobian(step, xs))], xo)}\n}}",
            f"static void rows_value_{i}(const double* x, double* v) {{\n{_c_body([('v', rows)], xo)}\n}}",
            f"static void rows_gradient_{i}(const double* x, double* v, double* dv) {{\n"
            f"{_c_body([('v', rows), ('dv', _jacobian(rows, xs))], xo)}\n}}",
            f"static void set_value_{i}(const double* x, double* v) {{\n{_c_body([('v', sets)], xo)}\n}}",
            f"static void set_gradient_{i}(const double* x, double* v, double* dv) {{\n"
            f"{_c_body([('v', sets), ('dv', _jacobian(sets, xs))], xo)}\n}}",
        ]
        table.append(
            f"    {{closed_value_{i}, closed_jacobian_{i}, rows_value_{i}, rows_gradient_{i}, set_value_{i}, "
            f"set_gradient_{i}, {len(rows)}, {len(sets)}, {int(spec.steps)}, {float(spec.tightening)!r}}},"
        )
    backups = "\n".join(parts) + "\nstatic const backup_t BACKUPS[NB] = {\n" + "\n".join(table) + "\n};"
    return CERTIFICATE_TEMPLATE.format(nb=len(specs), maxrows=maxrows, backups=backups)


def native_requested(backend: str, compile: bool, dtype: torch.dtype, batched: bool = True) -> bool:
    """Whether a planner config asks for the generated kernel: ``"native"``, or ``"auto"`` where it can run.

    The kernel computes in float64 and is itself compiled C: ``"auto"`` is native unless the config asks
    for ``torch.compile`` (``compile``), another ``dtype`` or a solver the kernel does not run
    (``batched=False``: GMPC's ``optimizer="torch"``); ``"torch"`` never is.

    Raises:
        ValueError: an unknown ``backend``; ``"native"`` together with any of those three.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    clashes = [
        why
        for why, bad in (
            ("it runs the batched L-BFGS: it needs optimizer='batched'", not batched),
            ("it is already compiled C: it needs compile=False", compile),
            (f"it computes in float64: it needs dtype=torch.float64, got {dtype}", dtype != torch.float64),
        )
        if bad
    ]
    if backend == "native" and clashes:
        raise ValueError(f"backend='native': {clashes[0]}")
    return backend == "native" or (backend == "auto" and not clashes)


def planner_kernel_or_none(cost: PenalisedCost, planner: str) -> tuple[PlannerKernel | None, str | None]:
    """:func:`build_planner_kernel` for a planner that falls back to torch: ``(kernel, None)`` or ``(None, why)``.

    Where the kernel cannot be built (no C compiler, a task function the tracer cannot take) a
    ``RuntimeWarning`` names ``planner`` and why, and the planner runs its torch backend.
    """
    try:
        return build_planner_kernel(cost, torch.float64), None
    except NativeUnavailableError as exc:
        message = f"{planner}: the native backend is unavailable ({exc}); using 'torch'"
        warnings.warn(message, RuntimeWarning, stacklevel=3)
        return None, str(exc)


def build_planner_kernel(cost: PenalisedCost, dtype: torch.dtype = torch.float64) -> PlannerKernel:
    """Trace, differentiate, print, compile and check the planner kernel of ``cost``'s task.

    Args:
        cost: The penalised cost: its task's ``step``, ``running_cost``, ``terminal_cost`` and
            ``safety``, its ``lambda`` and ``delta``.
        dtype: The planner's dtype; the kernel computes in float64 only.

    Returns:
        The kernel (the input box is :func:`agents.planning.action_box`'s).

    Raises:
        NativeUnavailableError: a dtype other than float64, a function the tracer cannot take (or a
            backup certificate with a parameter box), a translation that differs from torch, no C
            compiler or a failed compile.
    """
    if dtype != torch.float64:
        raise NativeUnavailableError(f"the planner kernel computes in float64, the planner asks for {dtype}")
    task = cost.task
    nx, nu = task.nx, task.nu
    syms = TaskSymbols.of(task)
    xs, us, gs = list(syms.xs), list(syms.us), list(syms.gs)
    ng = len(gs)
    costs = cost.costs
    try:
        step = syms.trace(task.step, "xu", nx, "task.step")
        # Smoothed: its expressions, on the same symbols (x0.., u0.., g0.., real); else the exact costs.
        r, t = (costs.running, costs.terminal) if isinstance(costs, SmoothedCosts) else syms.costs()
        safety = [] if cost.penalty_on == "backup" else syms.trace(task.safety, "x", 1, "task.safety")
    except UnsupportedGraphError as exc:
        raise NativeUnavailableError(f"the planner kernel: {exc}") from exc
    running, terminal = [r], [t]
    xu: list[tuple[str, Sequence[sp.Symbol]]] = [("x", xs), ("u", us)]
    xo: list[tuple[str, Sequence[sp.Symbol]]] = [("x", xs)]
    # The goal moves at reset (TaskModel.set_goal): the costs read it from the library's GOAL array, set before
    # every call (PlannerKernel._set_goal), not as constants of the source.
    xug: list[tuple[str, Sequence[sp.Symbol]]] = [*xu, ("GOAL", gs)]
    xog: list[tuple[str, Sequence[sp.Symbol]]] = [*xo, ("GOAL", gs)]
    prelude = _GOAL_SOURCE.format(ng=max(ng, 1))
    penalised: Callable[[Tensor], Tensor] = task.safety
    if cost.penalty_on == "backup":
        penalised = task.backup_margin
        try:
            prelude += _certificate(syms)
        except (UnsupportedGraphError, sp.SympifyError, ValueError) as exc:
            raise NativeUnavailableError(f"the planner kernel cannot translate the backup certificate: {exc}") from exc
        penalised_value, penalised_gradient = "    cert_value(x, l);", "    cert_gradient(x, l, lx);"
    else:
        penalised_value = _c_body([("l", safety)], xo)
        penalised_gradient = _c_body([("l", safety), ("lx", _jacobian(safety, xs))], xo)
    backup_input, has_backup = "    for (int q = 0; q < NU; ++q) u[q] = NAN;\n    (void)x;", False
    if getattr(task, "has_backup", False):
        try:  # the multi-start's backup plan (GMPCConfig.initial_plans); without it that start stays torch's
            pi = syms.trace(task.backup_input, "x", nu, "task.backup_input")
            backup_input, has_backup = _c_body([("u", pi)], xo), True
        except UnsupportedGraphError:
            pass
    try:
        source = PLANNER_TEMPLATE.format(
            nx=nx,
            nu=nu,
            prelude=prelude,
            step_value=_c_body([("y", step)], xu),
            step_jacobian=_c_body([("y", step), ("A", _jacobian(step, xs)), ("Bu", _jacobian(step, us))], xu),
            running_value=_c_body([("r", running)], xug),
            running_gradient=_c_body(
                [("r", running), ("rx", _jacobian(running, xs)), ("ru", _jacobian(running, us))], xug
            ),
            penalised_value=penalised_value,
            penalised_gradient=penalised_gradient,
            terminal_value=_c_body([("t", terminal)], xog),
            terminal_gradient=_c_body([("t", terminal), ("tx", _jacobian(terminal, xs))], xog),
            backup_input=backup_input,
        )
    except Exception as exc:  # SymPy's printers and differentiation fail in many ways on odd expressions
        raise NativeUnavailableError(f"the planner kernel cannot print the task's functions as C: {exc}") from exc
    lib = compile_source(source, prefix="planner")
    low, high = action_box(task, torch.float64)
    mid, half = ((high + low) / 2).numpy(), ((high - low) / 2).numpy()
    digest = hashlib.sha256(source.encode()).hexdigest()
    kernel = PlannerKernel(lib, nx, nu, float(cost.weight), float(cost.penalty_margin), mid, half, digest, task)
    kernel.has_backup_plan = has_backup
    _check(kernel, task, penalised, costs)
    return kernel
