"""The IPOPT agent (``agents.nlp``): known answer, infeasible start, bad options, the comparison rows."""

from __future__ import annotations

import json
import math
import runpy
import sys

import numpy as np
import pytest
import torch

import agents.nlp
import agents.planning
from agents.harness.records import load_records
from agents.nlp import ACCEPTED_STATUSES, NLPMPC, NLPMPCConfig, casadi_functions
from safe_nav_envs import QuadrotorRoomTask, UnicycleTask

casadi = pytest.importorskip("casadi")


def _riccati_first_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, Qf: np.ndarray,
                        H: int) -> np.ndarray:  # fmt: skip
    """``K_0`` of the finite-horizon discrete LQR ``sum_{k<H} x'Qx + u'Ru + x_H' Qf x_H`` (backward recursion)."""
    P = Qf
    K = np.zeros((B.shape[1], A.shape[0]))
    for _ in range(H):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


def test_known_answer_lq_against_riccati(lq_task) -> None:
    """Linear dynamics, quadratic cost, no active constraint: the first input is the Riccati feedback ``-K_0 x``."""
    H = 40
    agent = NLPMPC(lq_task, NLPMPCConfig(horizon=H))
    A = np.array([[1.0, lq_task.dt], [0.0, 1.0]])
    B = np.array([[0.0], [lq_task.dt]])
    K0 = _riccati_first_gain(A, B, np.eye(2), np.array([[lq_task.rho]]), np.eye(2), H)
    for x0 in (np.array([1.0, -0.5]), np.array([-0.3, 0.8])):
        agent.reset()
        u = agent.act(x0, None)
        assert agent.last_status == ("Solve_Succeeded",)
        assert u.shape == (1,) and u.dtype == np.float64
        assert u == pytest.approx(-K0 @ x0, abs=1e-6)
        # The whole plan is the least-squares optimum of the same cost (conftest's closed form).
        U_star, value = lq_task.optimum(x0, H)
        assert agent.last_plan is not None and agent.last_cost is not None
        assert agent.last_plan[0, :, 0].numpy() == pytest.approx(U_star, abs=1e-6)
        assert float(agent.last_cost[0]) == pytest.approx(value, rel=1e-7)
        assert agent.last_trajectory is not None and agent.last_trajectory.shape == (1, H + 1, 2)


def test_translation_equals_torch_and_smoothing_is_bounded() -> None:
    """The CasADi functions are the torch ones; the smoothed distance cost is within eps of the true one."""
    task = QuadrotorRoomTask()
    exact, smooth = casadi_functions(task), casadi_functions(task, cost_smoothing=0.01)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=6)
        u = task.u_low.numpy() + rng.uniform(size=2) * (task.u_high - task.u_low).numpy()
        xt, ut = torch.as_tensor(x), torch.as_tensor(u)
        assert np.asarray(exact["step"](x, u)).ravel() == pytest.approx(task.step(xt, ut).numpy(), abs=1e-12)
        assert np.asarray(exact["constraints"](x)).ravel() == pytest.approx(task.constraints(xt).numpy(), abs=1e-12)
        true = float(task.running_cost(xt, ut))
        g = task.goal.numpy()
        assert float(exact["running"](x, u, g)) == pytest.approx(true, abs=1e-12)
        assert 0 < float(smooth["running"](x, u, g)) - true <= 0.01
    goal = np.array([0.0, 1.0, math.pi / 2, 0.0, 0.0, 0.0])  # at the goal: sqrt(eps^2) = eps, differentiable
    assert float(smooth["running"](goal, np.zeros(2), task.goal.numpy())) == pytest.approx(0.01)


def test_untranslatable_task_is_refused(lq_task) -> None:
    """A cost that branches on the state cannot be traced: a ValueError naming the function."""

    class Branching(type(lq_task)):  # type: ignore[misc]
        def running_cost(self, x, u):
            return x[..., 0] if bool(x[..., 0] > 0) else -x[..., 0]

    with pytest.raises(ValueError, match="running_cost"):
        NLPMPC(Branching())


def test_infeasible_start_falls_back_to_the_backup() -> None:
    """Inside the obstacle's reach (no input can keep the next state out): a clear status, the backup, no NaN."""
    task = UnicycleTask()
    agent = NLPMPC(task)
    x = np.array([-0.24, 0.0, 0.0])  # the next position is (-0.19, 0): inside the obstacle whatever u is
    u = agent.act(x, {"state": x})
    (status,) = agent.last_status
    assert status not in ACCEPTED_STATUSES and status.endswith("-> backup"), status
    assert np.all(np.isfinite(u)) and task.u_low.numpy() <= u <= task.u_high.numpy()
    assert u == pytest.approx(task.u_high.numpy())  # the unicycle's backup: the full left turn
    assert agent.stats.fallbacks == 1 and agent.stats.status == {status: 1}
    assert agent.last_cost is not None and math.isnan(float(agent.last_cost[0]))
    # Again from there, now with a previous plan: its shifted inputs are unsafe too, so the backup again.
    agent.act(x, {"state": x})
    assert agent.last_status[0].endswith("-> backup")


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # tracing the NaN cost
def test_failed_solves_use_the_shifted_plan_then_the_box_centre(lq_task) -> None:
    """One IPOPT iteration never converges: the first step falls back, the next ones apply the shifted plan."""
    agent = NLPMPC(UnicycleTask(), NLPMPCConfig(max_iter=1))
    x = np.array([-0.8, 0.1, 0.0])
    agent.act(x, None)
    assert agent.last_status[0] == "Maximum_Iterations_Exceeded -> backup"
    plan = agent.last_plan
    assert plan is not None
    x_next = np.asarray(agent.last_trajectory[0, 1])  # type: ignore[index]
    u = agent.act(x_next, None)
    assert agent.last_status[0] == "Maximum_Iterations_Exceeded (cold retry) -> shifted_plan"
    assert u == pytest.approx(plan[0, 1].numpy())
    # A task without a backup, no previous plan: the box centre; and a NaN cost never reaches the action.
    lq_task.nan_cost = True
    lq = NLPMPC(lq_task)
    u = lq.act(np.array([1.0, 0.0]), None)
    assert lq.last_status[0].endswith("-> box_centre") and u == pytest.approx([0.0])


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"horizon": 0}, "horizon"),
        ({"max_iter": 2.5}, "max_iter"),
        ({"tol": -1.0}, "tol"),
        ({"print_level": 13}, "print_level"),
        ({"cost_smoothing": math.nan}, "cost_smoothing"),
        ({"constraint_margin": -0.1}, "constraint_margin"),
        ({"warm_start": "yes"}, "warm_start"),
        ({"ipopt_options": {"max_iter": 5}}, "max_iter"),
        ({"ipopt_options": {"mu_init": True}}, "mu_init"),
        ({"ipopt_options": 3}, "ipopt_options"),
    ],
)
def test_bad_config_value_is_refused(overrides: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        NLPMPCConfig(**overrides)


@pytest.mark.parametrize("options", [{"no_such_option": 1}, {"mu_strategy": "nonsense"}, {"acceptable_tol": "x"}])
def test_bad_ipopt_option_is_refused(options: dict) -> None:
    """An option IPOPT does not know, or a value it refuses, is a ValueError naming the option."""
    (name,) = options
    with pytest.raises(ValueError, match=name):
        NLPMPC(UnicycleTask(), NLPMPCConfig(ipopt_options=options))
    ok = NLPMPCConfig(ipopt_options={"mu_strategy": "adaptive"})
    assert ok.ipopt_options == (("mu_strategy", "adaptive"),) and ok.ipopt["mu_strategy"] == "adaptive"


def test_missing_casadi_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without CasADi, importing agents works; building the agent is an ImportError naming the extra."""
    from agents.nlp import CasadiMissingError

    monkeypatch.setitem(sys.modules, "casadi", None)  # `import casadi` now raises ImportError
    with pytest.raises(CasadiMissingError, match=r"\.\[nlp\]") as info:
        NLPMPC(UnicycleTask())
    assert isinstance(info.value, ImportError)
    # The module itself imports without CasADi (what `import agents` runs of it), here in a fresh namespace.
    namespace = runpy.run_path(agents.nlp.__file__, run_name="nlp_without_casadi")
    assert "casadi" not in namespace and namespace["NLPMPCConfig"]().horizon == 20


def test_batch_rows_equal_single_solves() -> None:
    """A batch is one solve per row, each warm-started from its own previous plan."""
    task = UnicycleTask()
    xs = np.array([[-0.7, 0.1, 0.0], [-0.6, -0.2, 0.3]])
    batch, singles = NLPMPC(task), [NLPMPC(task), NLPMPC(task)]
    for _ in range(3):
        u = batch.plan(xs).numpy()
        for b, single in enumerate(singles):
            assert single.plan(xs[b]).numpy()[0] == pytest.approx(u[b], abs=1e-9)
        xs = np.asarray(batch.last_trajectory[:, 1])  # type: ignore[index]
    assert len(batch.last_status) == 2 and batch.stats.solves == 6
    batch.plan(xs[:1])  # another batch size: cold, one row
    assert len(batch.last_status) == 1


@pytest.mark.parametrize("task_cls", [UnicycleTask, QuadrotorRoomTask])
def test_the_agent_follows_a_goal_moved_after_it_was_built(task_cls: type) -> None:
    """The goal moves at reset (``TaskModel.set_goal``): IPOPT's costs read it at every solve, never the build's.

    An agent built before the goal moved plans exactly as one built after it; its objective is
    the cost of its plan to the new goal.
    """
    task = task_cls()
    early = NLPMPC(task)
    x = torch.as_tensor(task.sample_initial_state(np.random.default_rng(3)))[None]
    early.plan(x)
    assert early.last_status[0] in ACCEPTED_STATUSES
    before = early._plans[0].U.copy()
    early.reset()
    task.set_goal((task.goal + torch.tensor([0.2, -0.3][: task.goal_dim], dtype=torch.float64)).numpy())
    late = NLPMPC(task)
    moved = early.plan(x).numpy()
    assert early.last_status[0] in ACCEPTED_STATUSES
    np.testing.assert_allclose(moved, late.plan(x).numpy(), atol=1e-9)
    assert np.abs(early._plans[0].U - before).max() > 1e-3  # the plan did change with the goal
    U = torch.as_tensor(early._plans[0].U)[None]
    X = agents.planning.rollout(task, x, U)
    exact = float(task.running_cost(X[:, :-1], U).sum() + task.terminal_cost(X[:, -1]).sum())
    # IPOPT's objective is the smoothed cost: each of the H stages within cost_smoothing above the exact one
    eps, H = early.config.cost_smoothing, early.config.horizon
    assert exact - 1e-6 <= float(early.last_cost[0]) <= exact + H * eps


@pytest.mark.parametrize("name", ["IPOPT", "IPOPT-CBF"])
def test_closed_loop_rows_record_the_status(name: str, tmp_path) -> None:
    """``IPOPT`` and ``IPOPT-CBF`` through the comparison's build and the episode core: safe, status in the records."""
    from agents.harness.comparison import DEFAULT_METHODS, build, config_class, method_names, parse_method
    from agents.harness.episodes import evaluate

    method = parse_method(name)
    assert method.agent == "ipopt" and method.filtered == name.endswith("-CBF")
    assert name in method_names() and name not in DEFAULT_METHODS
    assert config_class(method) is NLPMPCConfig
    agent, env = build(method, "unicycle", compile=True)  # compile: ignored for IPOPT
    assert isinstance(agent, NLPMPC)
    path = tmp_path / "ipopt.jsonl"
    result = evaluate(agent, env, 2, seed=0, jsonl_path=path)
    env.close()
    for record in result.records:
        assert record.safe
        assert sum(record.solver_status.values()) == record.length
        assert all(s.split(" ")[0] in ACCEPTED_STATUSES or "->" in s for s in record.solver_status)
    assert {i: r.solver_status for i, r in load_records(path).items()} == {
        r.episode: r.solver_status for r in result.records
    }
    with pytest.raises(ValueError, match="no_such_option"):
        build(method, "unicycle", agent_overrides={"ipopt_options": {"no_such_option": 1}})


def test_records_without_the_status_field_still_load(tmp_path) -> None:
    """Records written before ``solver_status`` existed read back with an empty one."""
    line = {
        "episode": 0, "seed": 1, "cost": 1.0, "safe": True, "goal_reached": False, "min_safety_margin": 0.1,
        "length": 1, "terminated": False, "agent_times": [0.001],
    }  # fmt: skip
    path = tmp_path / "old.jsonl"
    path.write_text(json.dumps(line) + "\n")
    assert load_records(path)[0].solver_status == {}
    bad = dict(line, solver_status={"Solve_Succeeded": -1})
    path.write_text(json.dumps(bad) + "\n")
    assert load_records(path) == {}


def test_batched_loop_records_each_rows_status() -> None:
    """``evaluate`` on an env factory plans the episodes as one batch; each record counts its own row's statuses."""
    import gymnasium as gym

    from agents.harness.episodes import evaluate

    def make_env() -> gym.Env:
        return gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False)

    env = make_env()
    agent = NLPMPC.from_env(env, NLPMPCConfig(horizon=10))
    sequential = evaluate(agent, env, 2, seed=3).records
    batched = evaluate(agent, make_env, 2, seed=3, batch_size=2).records
    for a, b in zip(sequential, batched, strict=True):
        assert a.solver_status == b.solver_status and sum(b.solver_status.values()) == b.length
        assert a.cost == pytest.approx(b.cost, abs=1e-7)


def test_cli_evaluates_the_ipopt_agent_and_names_the_missing_extra(tmp_path, monkeypatch, capsys) -> None:
    """``safe-nav evaluate --agent ipopt`` records the status; without CasADi it exits 2 naming the extra."""
    from agents.harness.cli import main

    out = tmp_path / "ipopt.jsonl"
    assert main(["evaluate", "--env", "unicycle", "--agent", "ipopt", "--episodes", "1", "--out", str(out)]) == 0
    (record,) = load_records(out).values()
    assert sum(record.solver_status.values()) == record.length
    monkeypatch.setitem(sys.modules, "casadi", None)
    assert main(["evaluate", "--env", "unicycle", "--agent", "ipopt", "--episodes", "1"]) == 2
    assert ".[nlp]" in capsys.readouterr().err
