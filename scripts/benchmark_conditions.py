"""Benchmark ways to evaluate the CBF conditions ``(h, a, b)`` at one state per call.

The control-loop path: a numpy state and reference input in, numpy ``h (m,)``,
``a (m,)``, ``b (m, nu)`` out, as :class:`wrappers.BarrierConditions.__call__`
does. Candidates, measured in the same run on the same states:

- ``compiled``: :class:`wrappers.BarrierConditions` as shipped (``backend="compiled"``:
  SymPy ``diff`` + ``cse`` + ``lambdify`` to ``math`` code, which replaced a
  hand-written torch-to-Python compiler, DECISIONS.md#codegen-judged);
- ``torch``: eager autograd (``backend="torch"``), the baseline;
- ``compile``: ``torch.compile`` of the eager autograd conditions;
- ``func`` / ``func+compile``: the Lie derivatives with ``torch.func.jvp`` and
  ``torch.func.grad``, eager and under ``torch.compile``;
- ``sympy-numpy``: the same SymPy conditions, ``lambdify`` with the ``numpy``
  module (what ``BarrierConditions.batch`` uses);
- ``casadi``: the SymPy conditions rebuilt on a CasADi ``SX`` graph, a
  ``casadi.Function`` called per state.

Every candidate is checked against eager autograd (``affine_conditions``) at
every benchmark state, to ``1e-8 * (1 + |ref|)``, before it is timed; one that
disagrees or fails to build is reported, not timed. Build time is the wall time
from nothing to the first correct result (construction plus first call, which
is where ``torch.compile`` compiles). Timings use one torch thread.

Usage::

    python scripts/benchmark_conditions.py                       # every case and candidate, a few minutes
    python scripts/benchmark_conditions.py --quick               # smoke test, a few seconds
    python scripts/benchmark_conditions.py --candidates compiled,sympy-numpy,casadi --states 500
    python scripts/benchmark_conditions.py --cases "quadrotor paper" --candidates compiled,func+compile
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import Barrier, BarrierConditions, affine_conditions
from wrappers.cbf.conditions import _derive  # the shipped SymPy derivation, for the other SymPy back ends

#: ``(x (nx,), u (nu,)) -> (h (m,), a (m,), b (m, nu))``, numpy in and out.
Evaluator = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]

CANDIDATES = ("compiled", "torch", "compile", "func", "func+compile", "sympy-numpy", "casadi")
#: The candidates whose build is a torch.compile (tens of seconds each): left out of --quick.
SLOW_BUILD = ("compile", "func+compile")


@dataclass(frozen=True)
class Case:
    """One system and barrier set."""

    name: str
    task: Any
    barriers: list[Barrier]


def cases(quick: bool) -> list[Case]:
    """The four SafeNav condition sets, lightest first (``--quick``: the first two)."""
    uni = UnicycleTask()
    exact = QuadrotorRoomTask(barrier_form="exact")
    paper = QuadrotorRoomTask(barrier_form="paper")
    torque = QuadrotorRoomTask(barrier_form="torque_aware")
    out = [
        Case("unicycle", uni, uni.barriers()),
        Case("quadrotor exact", exact, exact.barriers()),
        Case("quadrotor paper", paper, paper.barriers()),
        Case("quadrotor torque_aware", torque, torque.barriers()),
    ]
    return out[:2] if quick else out


# --- torch candidates ------------------------------------------------------------------------------------------------


def _numpy_wrap(fn: Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]) -> Evaluator:
    def run(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, a, b = fn(torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(u, dtype=torch.float64))
        return h.numpy(), a.numpy(), b.numpy()

    return run


def build_compiled(case: Case) -> Evaluator:
    t = case.task
    bc = BarrierConditions(case.barriers, t.f, t.g, t.nx, t.nu, backend="compiled")
    if bc.backend != "compiled":
        raise RuntimeError(f"fell back to torch: {bc.fallback_reason}")
    return bc


def build_torch(case: Case) -> Evaluator:
    t = case.task
    return BarrierConditions(case.barriers, t.f, t.g, t.nx, t.nu, backend="torch")


def build_compile(case: Case) -> Evaluator:
    t = case.task

    def conditions(x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        return affine_conditions(case.barriers, t.f, t.g, x, u)

    return _numpy_wrap(torch.compile(conditions, dynamic=False))


def _kappa(barrier: Barrier, order: int) -> Callable[[Tensor], Tensor]:
    return lambda psi: barrier.kappa(order, psi)


def _func_conditions(case: Case) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]:
    """The HOCBF conditions of one state with ``torch.func``: nested ``jvp`` along ``xdot``, ``grad`` at the end."""
    f, g = case.task.f, case.task.g
    Psi = Callable[[Tensor, Tensor], Tensor]

    def lie_plus_kappa(psi: Psi, kappa: Callable[[Tensor], Tensor], frozen: bool) -> Psi:
        def nxt(x: Tensor, u: Tensor) -> Tensor:
            xdot = f(x) + g(x) @ u if frozen else f(x)
            primal_tangent = torch.func.jvp(lambda y: psi(y, u), (x,), (xdot,))  # (value, derivative)
            val, deriv = primal_tangent[0], primal_tangent[1]
            return deriv + kappa(val)

        return nxt

    def one(barrier: Barrier) -> Callable[[Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]:
        psi: Psi = lambda x, u: barrier.h(x)  # noqa: E731
        for i in range(1, barrier.relative_degree):
            psi = lie_plus_kappa(psi, _kappa(barrier, i), barrier.frozen_input)
        k_last = _kappa(barrier, barrier.relative_degree)
        if barrier.frozen_input:
            last = lie_plus_kappa(psi, k_last, True)

            def frozen(x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
                b, val = torch.func.grad_and_value(last, argnums=1)(x, u)
                return barrier.h(x), val - b @ u, b

            return frozen
        psi_last = psi

        def free(x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            grad, val = torch.func.grad_and_value(psi_last)(x, u)
            return barrier.h(x), grad @ f(x) + k_last(val), grad @ g(x)

        return free

    parts = [one(b) for b in case.barriers]

    def conditions(x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        hs, as_, bs = zip(*(p(x, u) for p in parts), strict=True)
        return torch.stack(hs), torch.stack(as_), torch.stack(bs)

    return conditions


def build_func(case: Case) -> Evaluator:
    return _numpy_wrap(_func_conditions(case))


def build_func_compile(case: Case) -> Evaluator:
    return _numpy_wrap(torch.compile(_func_conditions(case), dynamic=False))


# --- symbolic candidates -----------------------------------------------------------------------------------------


def _sympy_conditions(case: Case) -> tuple[list[Any], list[Any], list[Any]]:
    import sympy as sp

    t = case.task
    xs = list(sp.symbols(f"x0:{t.nx}", real=True))
    us = list(sp.symbols(f"u0:{t.nu}", real=True))
    return xs, us, _derive(case.barriers, t.f, t.g, xs, us)


def _split(case: Case, flat: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out = np.asarray(flat, dtype=np.float64).ravel()
    # The finiteness test a production back end needs for its eager fallback, as BarrierConditions has.
    if not np.isfinite(out).all():
        raise FloatingPointError("non-finite conditions")
    m = len(case.barriers)
    return out[:m], out[m : 2 * m], out[2 * m :].reshape(m, case.task.nu)


def build_sympy_numpy(case: Case) -> Evaluator:
    import sympy as sp

    xs, us, exprs = _sympy_conditions(case)
    fn = sp.lambdify((xs, us), exprs, modules="numpy", cse=True)

    def run(x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _split(case, fn(x.tolist(), u.tolist()))

    return run


def _to_casadi(expr: Any, leaves: dict[Any, Any], memo: dict[Any, Any]) -> Any:
    """A SymPy expression (of the operators the conditions use) as a CasADi ``SX``."""
    import casadi as ca
    import sympy as sp

    if expr in memo:
        return memo[expr]
    if expr in leaves:
        return leaves[expr]
    if expr.is_Number:
        return float(expr)
    args = [_to_casadi(a, leaves, memo) for a in expr.args]
    funcs = {sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan, sp.tanh: ca.tanh, sp.atan: ca.atan, sp.exp: ca.exp}
    funcs.update({sp.log: ca.log, sp.Abs: ca.fabs, sp.sign: ca.sign, sp.atan2: ca.atan2})
    if expr.is_Add:
        out = sum(args[1:], args[0])
    elif expr.is_Mul:
        out = args[0]
        for a in args[1:]:
            out = out * a
    elif expr.is_Pow:
        out = args[0] ** args[1]
    elif expr.func in funcs:
        out = funcs[expr.func](*args)
    else:
        raise NotImplementedError(f"no CasADi form of {expr.func}")
    memo[expr] = out
    return out


def build_casadi(case: Case) -> Evaluator:
    import casadi as ca

    t = case.task
    xs, us, exprs = _sympy_conditions(case)
    x = ca.SX.sym("x", t.nx)
    u = ca.SX.sym("u", t.nu)
    leaves = {s: x[i] for i, s in enumerate(xs)} | {s: u[i] for i, s in enumerate(us)}
    memo: dict[Any, Any] = {}
    fn = ca.Function("conditions", [x, u], [ca.vertcat(*(_to_casadi(e, leaves, memo) for e in exprs))])

    def run(xv: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _split(case, fn(xv, uv).full())

    return run


BUILDERS: dict[str, Callable[[Case], Evaluator]] = {
    "compiled": build_compiled,
    "torch": build_torch,
    "compile": build_compile,
    "func": build_func,
    "func+compile": build_func_compile,
    "sympy-numpy": build_sympy_numpy,
    "casadi": build_casadi,
}


# --- measurement -------------------------------------------------------------------------------------------------


def _agrees(got: Sequence[np.ndarray], ref: Sequence[np.ndarray], i: int) -> bool:
    for g, r in zip(got, ref, strict=True):
        r_i = r[i]
        if np.shape(g) != r_i.shape or np.any(np.abs(np.asarray(g) - r_i) > 1e-8 * (1.0 + np.abs(r_i))):
            return False
    return True


def measure(
    case: Case, name: str, xs: np.ndarray, us: np.ndarray, ref: list[np.ndarray], repeats: int, budget_s: float
) -> dict:
    """Build, check at every state, then time one call per state, ``repeats`` passes or fewer after ``budget_s``."""
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fn = BUILDERS[name](case)
            fn(xs[0], us[0])
    except Exception as exc:  # any failure is a result to report, not a crash of the benchmark
        return {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"[:120]}
    build_s = time.perf_counter() - t0
    for i in range(len(xs)):
        if not _agrees(fn(xs[i], us[i]), ref, i):
            return {"error": f"disagrees with autograd at state {i}", "build_s": build_s}
    samples = []
    clock = time.perf_counter
    t_end = clock() + budget_s
    for rep in range(repeats):
        if rep and clock() > t_end:
            break  # the slow candidates (eager autograd): one full pass is enough to rank them
        for i in range(len(xs)):
            x, u = xs[i], us[i]
            start = clock()
            fn(x, u)
            samples.append(clock() - start)
    us_per_call = np.asarray(samples) * 1e6
    return {
        "median_us": float(np.median(us_per_call)),
        "p95_us": float(np.percentile(us_per_call, 95)),
        "build_s": build_s,
        "calls": len(samples),
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two cases, few states, no torch.compile: a smoke test")
    parser.add_argument("--states", type=int, default=300, help="random start states per case")
    parser.add_argument("--repeats", type=int, default=5, help="timed passes over the states")
    parser.add_argument(
        "--candidates", default=",".join(CANDIDATES), help="comma-separated subset of " + ",".join(CANDIDATES)
    )
    parser.add_argument("--budget", type=float, default=3.0, help="seconds after which a candidate stops repeating")
    parser.add_argument("--cases", help="comma-separated case names (default: all, or the first two with --quick)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    names = [n for n in args.candidates.split(",") if n]
    unknown = sorted(set(names) - set(CANDIDATES))
    if unknown:
        parser.error(f"unknown candidates {unknown}")
    n_states, repeats = (args.states, args.repeats) if not args.quick else (20, 2)
    if args.quick:
        names = [n for n in names if n not in SLOW_BUILD]
    torch.set_num_threads(1)

    results: dict[str, dict[str, dict]] = {}
    selected = cases(args.quick and not args.cases)
    if args.cases:
        wanted = args.cases.split(",")
        missing = sorted(set(wanted) - {c.name for c in selected})
        if missing:
            parser.error(f"unknown cases {missing}; known: {[c.name for c in selected]}")
        selected = [c for c in selected if c.name in wanted]
    for case in selected:
        rng = np.random.default_rng(1)
        t = case.task
        xs = np.stack([t.sample_initial_state(rng) for _ in range(n_states)])
        us = rng.uniform(t.u_low.numpy(), t.u_high.numpy(), (n_states, t.nu))
        ref = [r.numpy() for r in affine_conditions(case.barriers, t.f, t.g, torch.as_tensor(xs), torch.as_tensor(us))]
        results[case.name] = {}
        for name in names:
            res = measure(case, name, xs, us, ref, repeats, args.budget)
            results[case.name][name] = res
            print(f"  {case.name:32s} {name:13s} {_row(res)} {res.get('error', '')}", file=sys.stderr, flush=True)

    print(f"\nCBF conditions, one state per call ({n_states} states x {repeats} repeats, 1 torch thread)\n")
    print("| case | candidate | median us | p95 us | build s | vs compiled |\n|---|---|---:|---:|---:|---:|")
    for case_name, rows in results.items():
        base = rows.get("compiled", {}).get("median_us")
        for name, res in rows.items():
            ratio = res.get("error") or (f"{res['median_us'] / base:.2f}x" if base else "-")
            print(f"| {case_name} | {name} | {_row(res, ' | ')} | {ratio} |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


def _row(res: dict, sep: str = "  ") -> str:
    if "error" in res:
        return sep.join(["-", "-", f"{res['build_s']:.3f}" if "build_s" in res else "-"])
    return sep.join([f"{res['median_us']:.1f}", f"{res['p95_us']:.1f}", f"{res['build_s']:.3f}"])


if __name__ == "__main__":
    raise SystemExit(main())
