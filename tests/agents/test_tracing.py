"""A task's functions as SymPy expressions (agents/tracing.py): the symbols every translation shares."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
import torch

from agents.tracing import TaskSymbols, with_goal
from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers.cbf.symbolic import UnsupportedGraphError


@pytest.mark.parametrize("task_cls", [UnicycleTask, QuadrotorRoomTask])
def test_the_traced_step_and_costs_are_the_task_s_at_random_points_and_goals(task_cls: type) -> None:
    task = task_cls()
    syms = TaskSymbols.of(task)
    step = syms.trace(task.step, "xu", task.nx, "task.step")
    running, terminal = syms.costs()
    assert running.free_symbols <= {*syms.xs, *syms.us, *syms.gs}
    f_step = sp.lambdify([*syms.xs, *syms.us], step)
    f_run = sp.lambdify([*syms.xs, *syms.us, *syms.gs], running)
    f_term = sp.lambdify([*syms.xs, *syms.gs], terminal)
    gen = torch.Generator().manual_seed(3)
    for _ in range(5):
        x = torch.randn(task.nx, dtype=torch.float64, generator=gen)
        u = task.u_low + (task.u_high - task.u_low) * torch.rand(task.nu, dtype=torch.float64, generator=gen)
        goal = torch.randn(syms.g_example.shape, dtype=torch.float64, generator=gen)
        xl, ul, gl = x.tolist(), u.tolist(), goal.tolist()
        np.testing.assert_allclose(f_step(*xl, *ul), task.step(x, u).numpy(), rtol=1e-12, atol=1e-12)
        saved, task.goal = task.goal, goal  # the expressions hold at any goal: it is a symbol, not a constant
        try:
            want_run, want_term = float(task.running_cost(x, u)), float(task.terminal_cost(x))
        finally:
            task.goal = saved
        assert f_run(*xl, *ul, *gl) == pytest.approx(want_run, rel=1e-12, abs=1e-12)
        assert f_term(*xl, *gl) == pytest.approx(want_term, rel=1e-12, abs=1e-12)


def test_two_traces_of_one_task_give_identical_expressions() -> None:
    task = UnicycleTask()
    assert TaskSymbols.of(task).costs() == TaskSymbols.of(task).costs()


def test_with_goal_restores_the_goal_even_when_the_function_raises() -> None:
    task = UnicycleTask()
    before = task.goal.clone()

    def boom(x: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        with_goal(task, boom)(torch.zeros(task.nx), torch.zeros_like(before))
    assert torch.equal(task.goal, before)


def test_a_function_with_the_wrong_number_of_values_is_named() -> None:
    task = UnicycleTask()
    with pytest.raises(UnsupportedGraphError, match=r"task\.step gave 3 values, expected 4"):
        TaskSymbols.of(task).trace(task.step, "xu", task.nx + 1, "task.step")
