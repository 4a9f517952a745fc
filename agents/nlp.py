"""NLP MPC on CasADi + IPOPT: the receding-horizon problem with hard safety constraints, an outside anchor.

The same problem as the gradient-based planners (:mod:`agents.planning`), with the soft
penalty replaced by hard constraints and solved to a local optimum by an interior-point
method instead of L-BFGS, so that GMPC's closed-loop cost can be set against it
(DECISIONS.md#ipopt-baseline). From the current state ``x_0`` (a parameter), multiple
shooting over ``H`` steps with the states as decision variables::

    min_{U, X}  sum_{k=0}^{H-1} r~(x_k, u_k) + phi~(x_H)
    s.t.        x_{k+1} = step(x_k, u_k)                      k = 0 .. H-1  (equalities)
                constraints(x_k) >= constraint_margin         k = 1 .. H    (every entry; if ``constraint``)
                u_low <= u_k <= u_high                        k = 0 .. H-1

``step`` is the task's Euler step (:meth:`~safe_nav_envs.TaskModel.step`), ``r`` and
``phi`` its ``running_cost`` and ``terminal_cost``, indexed as GMPC's (not multiplied by
``dt``), the box the one GMPC plans in (:func:`agents.planning.action_box`). The constraint
of the fixed ``x_0`` is left out (no input changes it).

**One source for the model.** No dynamics or cost is written here: each of the task's torch
functions (``step``, ``running_cost``, ``terminal_cost``, ``constraints``) is traced once into
SymPy by the filter's translation (:func:`wrappers.cbf.symbolic.trace_sympy`) and the SymPy
expressions are turned into CasADi ``SX`` expressions by ``sympy.lambdify`` with CasADi's
functions as its namespace (:mod:`agents.casadi_model`, :func:`casadi_functions`); every
translation is checked against the torch function at random points when the agent is built. A function the tracer cannot
translate (data-dependent control flow, an unsupported operator) is a ``ValueError``.

**Smoothing.** The SafeNav running cost ``||p - goal||`` has no derivative at the goal, where
a hovering quadrotor sits, and IPOPT's Newton steps need one. Every square root (and absolute
value) in the traced *costs* gets ``cost_smoothing^2`` under it, ``sqrt(d^2 + eps^2)``, which
moves a stage's cost by at most ``eps`` (by ``eps^2 / (2 d)`` at distance ``d``); the dynamics
and constraints are not touched, and the cost an episode reports is always the env's own.
(The same transform as GMPC's ``cost_smoothing``: :func:`agents.smoothing.smoothed`.) The costs
take the goal as an argument and every solve the task's current goal as a parameter, so a goal
moved at reset (``TaskModel.set_goal``) is the one IPOPT plans to.

**Warm start and fallback.** Each step starts IPOPT from the previous solution shifted by one
step (the last input repeated, its state stepped); the first step of an episode from the task's
backup controller rolled out (:meth:`~safe_nav_envs.TaskModel.backup_input`, a safe trajectory
from every certified state) or, for a task without one, from the box centre held. A solve is
used if IPOPT reports ``Solve_Succeeded`` or ``Solved_To_Acceptable_Level`` and its solution is
finite. A warm-started solve that is not is tried once more from the cold guess (``cold_retry``:
from a warm start on the constraint boundary IPOPT can report a feasible problem infeasible).
If that fails too (an infeasible start, the iteration budget, a failed restoration) the agent
applies a fallback plan and says so in :attr:`NLPMPC.last_status`, ``"<IPOPT status> -> <kind>"``:
``"shifted_plan"``, the previous plan shifted by one step, if every state it predicts is safe
(with an exact model it is then still a safe plan); else ``"backup"``, the task's backup
controller rolled out, if it has one; else the shifted plan anyway; else ``"box_centre"`` (the
box centre held). The fallback plan is the next step's warm start. The action is always finite
and inside the box. The episode core counts the statuses per episode into the
records (``EpisodeRecord.solver_status``).

CasADi is an optional dependency (``pip install -e ".[nlp]"``): this module imports it only
when an agent is built.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from agents.casadi_model import CasadiMissingError, casadi_functions, import_casadi, translate
from agents.planning import action_box, check_count, to_state_batch
from safe_nav_envs.tasks.base import TaskModel

__all__ = [
    "ACCEPTED_STATUSES",
    "FALLBACK_KINDS",
    "NLPMPC",
    "CasadiMissingError",
    "NLPMPCConfig",
    "NLPMPCStats",
    "casadi_functions",
    "import_casadi",
]

#: IPOPT return statuses whose solution is applied (anything else falls back).
ACCEPTED_STATUSES: frozenset[str] = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})
#: Where a fallback action comes from, in order of preference (see the module docstring).
FALLBACK_KINDS: tuple[str, ...] = ("shifted_plan", "backup", "box_centre")
#: IPOPT options the config sets through its own fields (``ipopt_options`` may not name them).
_OWN_OPTIONS: Mapping[str, str] = {"max_iter": "max_iter", "tol": "tol", "print_level": "print_level", "sb": "(always)"}
#: IPOPT option values: strings, integers or reals.
IpoptValue = str | int | float


@dataclass(frozen=True)
class NLPMPCConfig:
    """Settings of :class:`NLPMPC`.

    Attributes:
        horizon: Prediction horizon ``H`` in steps (GMPC's default, 20).
        max_iter: IPOPT's iteration budget per control step (IPOPT's ``max_iter``); a solve that
            runs out falls back (module docstring). Default 200 (DECISIONS.md#ipopt-baseline).
        tol: IPOPT's convergence tolerance (its ``tol``, on the scaled KKT error); default 1e-8,
            IPOPT's own.
        print_level: IPOPT's output verbosity, 0 (silent, the default) to 12.
        warm_start: Start each solve from the previous solution shifted by one step (else from
            the cold guess every step: the backup rollout, or the box centre held). The fallback
            is the shifted previous plan either way.
        cold_retry: After a warm-started solve IPOPT does not finish (module docstring), solve
            once more from the cold guess before falling back: from a warm start that lies on the
            constraint boundary (the previous plan, with its constraints active) IPOPT's local
            infeasibility detection can fire on a feasible problem (DECISIONS.md#ipopt-baseline).
            The status then ends in ``" (cold retry)"``. Default ``True``.
        constraint: Impose ``constraints(x_k) >= constraint_margin`` at every predicted step as
            hard constraints (default); ``False`` drops them (an unconstrained tracking MPC).
        constraint_margin: The right-hand side of the safety constraints, in the constraints'
            units (m for the SafeNav tasks), ``>= 0``. Default 1e-3: above IPOPT's constraint
            tolerance, so that a plan that touches the constraint keeps the applied state
            strictly safe (``l > 0``) under an exact model.
        cost_smoothing: ``eps >= 0`` of the smoothed costs, in the costs' units (m for the
            SafeNav distance cost): every square root and absolute value of the traced running
            and terminal costs becomes ``sqrt(. + eps^2)`` (module docstring). ``0``: the exact
            costs, without a derivative at the goal. Default 1e-2: with smaller values IPOPT runs out of
            iterations on many quadrotor steps, whose plans end hovering at the goal
            (DECISIONS.md#ipopt-baseline, which also measures the effect on the closed-loop cost).
        ipopt_options: Further IPOPT options, name -> value (a mapping, or pairs; stored as sorted
            pairs), e.g. ``{"mu_strategy": "adaptive"}``; an unknown name or a bad value is a
            ``ValueError`` when the agent is built. ``max_iter``, ``tol`` and ``print_level`` are
            the fields above.
    """

    horizon: int = 20
    max_iter: int = 200
    tol: float = 1e-8
    print_level: int = 0
    warm_start: bool = True
    cold_retry: bool = True
    constraint: bool = True
    constraint_margin: float = 1e-3
    cost_smoothing: float = 1e-2
    ipopt_options: Mapping[str, IpoptValue] | tuple[tuple[str, IpoptValue], ...] = ()

    def __post_init__(self) -> None:
        check_count("horizon", self.horizon, 1)
        check_count("max_iter", self.max_iter, 1)
        check_count("print_level", self.print_level, 0)
        if self.print_level > 12:
            raise ValueError(f"print_level must be in 0 .. 12, got {self.print_level!r}")
        _check_real("tol", self.tol, positive=True)
        _check_real("constraint_margin", self.constraint_margin)
        _check_real("cost_smoothing", self.cost_smoothing)
        for name in ("warm_start", "cold_retry", "constraint"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        object.__setattr__(self, "ipopt_options", _option_pairs(self.ipopt_options))

    @property
    def ipopt(self) -> dict[str, IpoptValue]:
        """Every IPOPT option the solver is built with, name -> value (the fields and ``ipopt_options``)."""
        own: dict[str, IpoptValue] = {"max_iter": self.max_iter, "tol": self.tol, "print_level": self.print_level}
        return {**own, "sb": "yes", **dict(self.ipopt_options)}  # type: ignore[arg-type]


def _check_real(name: str, value: object, positive: bool = False) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is a finite real ``>= 0`` (``> 0`` if ``positive``)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):  # type: ignore[operator]
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")


def _option_pairs(options: object) -> tuple[tuple[str, IpoptValue], ...]:
    """``ipopt_options`` as sorted ``(name, value)`` pairs.

    Raises:
        ValueError: not a mapping or pairs, a name that is not a string or is one of the config's
            own fields, a value that is not a string, int or float (a bool is refused).
    """
    try:
        pairs = list(options.items()) if isinstance(options, Mapping) else [tuple(p) for p in options]  # type: ignore[attr-defined]
    except TypeError:
        raise ValueError(f"ipopt_options must map option names to values, got {options!r}") from None
    out: dict[str, IpoptValue] = {}
    for pair in pairs:
        if len(pair) != 2 or not isinstance(pair[0], str):
            raise ValueError(f"ipopt_options must map option names (str) to values, got {pair!r}")
        name, value = pair
        if name in _OWN_OPTIONS:
            raise ValueError(f"ipopt_options: set IPOPT's {name!r} with NLPMPCConfig.{_OWN_OPTIONS[name]}")
        if isinstance(value, bool) or not isinstance(value, str | int | float):
            raise ValueError(f"ipopt_options[{name!r}] must be a str, int or float, got {value!r}")
        out[name] = value
    return tuple(sorted(out.items()))


@dataclass
class NLPMPCStats:
    """Counters since the last :meth:`NLPMPC.reset` (one batch row is one solve).

    Attributes:
        solves: IPOPT solves.
        iterations: IPOPT iterations summed over solves.
        fallbacks: Solves whose solution was not applied (a fallback was).
        status: How often each status (:attr:`NLPMPC.last_status`'s strings) occurred.
        last_status: The statuses of the latest :meth:`NLPMPC.plan`, one per problem.
        last_iterations: IPOPT iterations of the latest plan, one per problem.
    """

    solves: int = 0
    iterations: int = 0
    fallbacks: int = 0
    status: dict[str, int] = field(default_factory=dict)
    last_status: list[str] = field(default_factory=list)
    last_iterations: list[int] = field(default_factory=list)


# --- the agent ---------------------------------------------------------------------------------------------------


@dataclass
class _Plan:
    """One problem's plan: inputs ``U (H, nu)`` and the states they predict ``X (H, nx)`` (``x_1 .. x_H``)."""

    U: np.ndarray
    X: np.ndarray


class NLPMPC:
    """Receding-horizon NLP MPC solved by IPOPT (module docstring): an :class:`agents.Agent` and a batch planner.

    Args:
        task: The task model; the problem is built from its torch functions once.
        config: Settings.

    Attributes:
        task: The task model.
        config: The settings.
        stats: Counters, reset by :meth:`reset`.

    Raises:
        CasadiMissingError: CasADi is missing (an ``ImportError`` naming the ``nlp`` extra).
        ValueError: a task function cannot be translated, or an IPOPT option is unknown or has a
            bad value (the message names it).
    """

    def __init__(self, task: TaskModel, config: NLPMPCConfig | None = None) -> None:
        self.task = task
        self.config = NLPMPCConfig() if config is None else config
        self._casadi = import_casadi()
        self._model = translate(self._casadi, task, self.config.cost_smoothing)
        low, high = action_box(task, torch.float64)
        self._low, self._high = low.numpy(), high.numpy()
        self._solver = self._build_solver()
        self.stats = NLPMPCStats()
        self._plans: list[_Plan | None] = []
        self._last_x: np.ndarray | None = None
        self._last_cost: list[float] = []

    @classmethod
    def from_env(cls, env: Any, config: NLPMPCConfig | None = None) -> NLPMPC:
        """Build from a SafeNav env (its public ``env.unwrapped.task``)."""
        return cls(env.unwrapped.task, config)

    # --- the NLP ------------------------------------------------------------
    def _build_solver(self) -> Any:
        """The IPOPT solver of the multiple-shooting problem; its bounds in ``self._lbw`` ... ``self._ubg``."""
        ca, m, cfg = self._casadi, self._model, self.config
        H, nx, nu = cfg.horizon, self.task.nx, self.task.nu
        x0, goal = ca.SX.sym("x0", nx), ca.SX.sym("goal", int(self.task.goal.numel()))
        p = ca.vertcat(x0, goal)  # the parameters of every solve: the state and the task's current goal
        w, eqs, ineqs = [], [], []
        cost: Any = 0
        x = x0
        for k in range(H):
            u, x_next = ca.SX.sym(f"u{k}", nu), ca.SX.sym(f"x{k + 1}", nx)
            w += [u, x_next]
            cost += m.running(x, u, goal)
            eqs.append(x_next - m.step(x, u))
            if cfg.constraint:
                ineqs.append(m.constraints(x_next) - cfg.constraint_margin)
            x = x_next
        cost += m.terminal(x, goal)
        n_in = H * m.nc if cfg.constraint else 0
        self._lbg = np.zeros(H * nx + n_in)
        self._ubg = np.concatenate((np.zeros(H * nx), np.full(n_in, np.inf)))
        free = np.full(nx, np.inf)
        self._lbw = np.tile(np.concatenate((self._low, -free)), H)
        self._ubw = np.tile(np.concatenate((self._high, free)), H)
        nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*eqs, *ineqs)}
        return self._nlpsol("ipopt_mpc", nlp, cfg.ipopt)

    def _nlpsol(self, name: str, nlp: dict[str, Any], ipopt: Mapping[str, IpoptValue]) -> Any:
        """``casadi.nlpsol`` with these IPOPT options, probed on a one-variable problem first.

        Raises:
            ValueError: naming every option IPOPT refuses (unknown, of the wrong type, a bad value).
        """
        bad = [k for k in ipopt if not self._option_ok(k, ipopt[k])]
        if bad:
            listed = ", ".join(f"{k}={ipopt[k]!r}" for k in bad)
            raise ValueError(f"IPOPT refuses the option(s) {listed} (unknown name or bad value); see IPOPT's options")
        options = {"print_time": False, "error_on_fail": False, **{f"ipopt.{k}": v for k, v in ipopt.items()}}
        return self._casadi.nlpsol(name, "ipopt", nlp, options)

    def _option_ok(self, name: str, value: IpoptValue) -> bool:
        """Whether IPOPT takes option ``name = value``: builds and solves ``min x^2`` with it (about a ms)."""
        ca = self._casadi
        if name in _OWN_OPTIONS:  # set by the config's own (validated) fields
            return True
        z = ca.SX.sym("z")
        options = {"print_time": False, "error_on_fail": False, "ipopt.sb": "yes", "ipopt.print_level": 0}
        try:
            probe = ca.nlpsol("ipopt_option_probe", "ipopt", {"x": z, "f": z * z}, {**options, f"ipopt.{name}": value})
            probe(x0=1.0)
        except RuntimeError:
            return False
        return str(probe.stats().get("return_status")) != "Invalid_Option"

    # --- Agent protocol -----------------------------------------------------
    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        """Forget the warm starts and the counters; ``seed`` (one, or one per problem) is unused (deterministic)."""
        del seed
        self._plans = []
        self._last_x = None
        self._last_cost = []
        self.stats = NLPMPCStats()

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """First input of the plan from ``info["state"]`` (or ``obs``): float64 ``(nu,)``, finite, in the box."""
        state = info["state"] if info is not None and "state" in info else obs
        return self.plan(torch.as_tensor(np.asarray(state, dtype=np.float64)))[0].numpy()

    @property
    def last_status(self) -> tuple[str, ...]:
        """The status of each problem of the latest :meth:`plan`: IPOPT's, or ``"<IPOPT status> -> <fallback>"``.

        Read by the episode core after every step (``EpisodeRecord.solver_status``).
        """
        return tuple(self.stats.last_status)

    # --- planning -----------------------------------------------------------
    def plan(self, x: Tensor | np.ndarray) -> Tensor:
        """Solve from states ``x (B, nx)`` (or ``(nx,)``), one IPOPT solve per row; first inputs ``(B, nu)``.

        Row ``b`` is warm-started from row ``b``'s previous plan; a batch of another size than
        the previous one starts cold. The inputs are float64, finite and inside the box (a
        failed solve applies its fallback: module docstring).

        Raises:
            ValueError: a wrong shape or a non-finite state.
        """
        xb, _ = to_state_batch(self.task, x, torch.float64)
        states = xb.numpy()
        if len(self._plans) != states.shape[0]:
            self._plans = [None] * states.shape[0]
        st = self.stats
        st.last_status, st.last_iterations, self._last_cost = [], [], []
        first = np.empty((states.shape[0], self.task.nu))
        for b, x0 in enumerate(states):
            plan, status, iterations, cost = self._solve_row(x0, self._plans[b])
            self._plans[b] = plan
            first[b] = plan.U[0]
            st.solves += 1
            st.iterations += iterations
            st.fallbacks += status not in ACCEPTED_STATUSES
            st.status[status] = st.status.get(status, 0) + 1
            st.last_status.append(status)
            st.last_iterations.append(iterations)
            self._last_cost.append(cost)
        self._last_x = states
        return torch.as_tensor(np.clip(first, self._low, self._high))

    def _solve_row(self, x0: np.ndarray, previous: _Plan | None) -> tuple[_Plan, str, int, float]:
        """One solve from ``x0 (nx,)``: ``(plan, status, IPOPT iterations, objective)`` (objective NaN on fallback)."""
        shifted = None if previous is None else self._shift(previous)
        warm = shifted is not None and self.config.warm_start
        cold = None if warm else self._cold(x0)
        guess = shifted if warm else cold[0] if cold is not None else None
        assert guess is not None
        plan, status, iterations, cost = self._ipopt(x0, guess)
        if plan is None and warm and self.config.cold_retry:
            cold = self._cold(x0)
            plan, status, more, cost = self._ipopt(x0, cold[0])
            iterations += more
            status += " (cold retry)"
        if plan is not None:
            return plan, status, iterations, cost
        fallback, kind = self._fallback(x0, shifted, cold)
        return fallback, f"{status} -> {kind}", iterations, math.nan

    def _fallback(self, x0: np.ndarray, shifted: _Plan | None, cold: tuple[_Plan, str] | None) -> tuple[_Plan, str]:
        """The plan a failed solve applies and its kind (:data:`FALLBACK_KINDS`, module docstring).

        The shifted previous plan's inputs, stepped from ``x0`` (the applied input may have differed
        from the plan's: a filter, a disturbance), if every state they predict is safe
        (``constraints > 0``); else the backup controller's rollout if the task has one; else the
        shifted inputs anyway; else the box centre held.
        """
        rolled = None if shifted is None else self._rollout(x0, shifted.U)
        if rolled is not None and self._predicted_safe(rolled):
            return rolled, "shifted_plan"
        cold = self._cold(x0) if cold is None else cold
        if cold[1] == "backup" or rolled is None:
            return cold
        return rolled, "shifted_plan"

    def _rollout(self, x0: np.ndarray, U: np.ndarray) -> _Plan:
        """``U (H, nu)`` stepped from ``x0 (nx,)`` on the model: the plan with its states ``(H, nx)``."""
        X, x = np.empty((U.shape[0], self.task.nx)), x0
        for k in range(U.shape[0]):
            x = np.asarray(self._model.step(x, U[k]), dtype=np.float64).reshape(-1)
            X[k] = x
        return _Plan(U, X)

    def _predicted_safe(self, plan: _Plan) -> bool:
        """Whether every state of ``plan`` is finite and satisfies every constraint strictly (``> 0``)."""
        if not np.all(np.isfinite(plan.X)):
            return False
        values = np.asarray(self._model.constraints.map(plan.X.shape[0])(plan.X.T), dtype=np.float64)
        return bool(np.all(values > 0))

    def _ipopt(self, x0: np.ndarray, guess: _Plan) -> tuple[_Plan | None, str, int, float]:
        """IPOPT from ``guess``: ``(plan or None if not accepted, status, iterations, objective)``."""
        w0 = np.concatenate((guess.U, guess.X), axis=1).reshape(-1)
        try:
            goal = self.task.goal.detach().to(torch.float64).reshape(-1).numpy()
            out = self._solver(
                x0=w0, p=np.concatenate((x0, goal)), lbx=self._lbw, ubx=self._ubw, lbg=self._lbg, ubg=self._ubg
            )
            stats = self._solver.stats()
            status, iterations = str(stats.get("return_status", "unknown")), int(stats.get("iter_count", 0))
            w = np.asarray(out["x"], dtype=np.float64).reshape(self.config.horizon, -1)
            cost = float(out["f"])
        except RuntimeError:  # CasADi raises on what IPOPT could not even start
            return None, "solver_exception", 0, math.nan
        if status not in ACCEPTED_STATUSES:
            return None, status, iterations, math.nan
        if not (np.all(np.isfinite(w)) and math.isfinite(cost)):
            return None, f"{status} (non-finite)", iterations, math.nan
        nu = self.task.nu
        return _Plan(np.clip(w[:, :nu], self._low, self._high), w[:, nu:]), status, iterations, cost

    def _shift(self, plan: _Plan) -> _Plan:
        """Drop the applied first input and state; repeat the last input and step the last state with it."""
        last = np.asarray(self._model.step(plan.X[-1], plan.U[-1]), dtype=np.float64).reshape(-1)
        if not np.all(np.isfinite(last)):
            last = plan.X[-1]
        return _Plan(np.vstack((plan.U[1:], plan.U[-1:])), np.vstack((plan.X[1:], last[None])))

    def _cold(self, x0: np.ndarray) -> tuple[_Plan, str]:
        """The cold guess from ``x0``: the backup controller rolled out (``"backup"``), else the box centre held.

        A non-finite backup input or state (a broken backup) falls to the box centre too.
        """
        H = self.config.horizon
        if self.task.has_backup:
            U, X, x = np.empty((H, self.task.nu)), np.empty((H, self.task.nx)), x0
            with torch.no_grad():
                for k in range(H):
                    U[k] = np.clip(self.task.backup_input(torch.as_tensor(x)).numpy(), self._low, self._high)
                    x = np.asarray(self._model.step(x, U[k]), dtype=np.float64).reshape(-1)
                    X[k] = x
            if np.all(np.isfinite(U)) and np.all(np.isfinite(X)):
                return _Plan(U, X), "backup"
        plan = self._rollout(x0, np.tile((self._low + self._high) / 2, (H, 1)))
        plan.X[~np.isfinite(plan.X)] = 0.0  # a guess only: IPOPT needs finite numbers
        return plan, "box_centre"

    # --- inspection ---------------------------------------------------------
    @property
    def last_plan(self) -> Tensor | None:
        """The latest plans ``U (B, H, nu)`` (a fallback row: its fallback plan), or None."""
        if not self._plans or any(p is None for p in self._plans):
            return None
        return torch.as_tensor(np.stack([p.U for p in self._plans if p is not None]))

    @property
    def last_trajectory(self) -> Tensor | None:
        """The states ``(B, H+1, nx)`` the latest plans predict (``x_0`` first), or None."""
        if self._last_x is None or not self._plans or any(p is None for p in self._plans):
            return None
        rows = [np.vstack((x0[None], p.X)) for x0, p in zip(self._last_x, self._plans, strict=True) if p is not None]
        return torch.as_tensor(np.stack(rows))

    @property
    def last_cost(self) -> Tensor | None:
        """IPOPT's objective ``(B,)`` of the latest solves (smoothed costs; NaN where a row fell back), or None."""
        return torch.as_tensor(self._last_cost) if self._last_cost else None
