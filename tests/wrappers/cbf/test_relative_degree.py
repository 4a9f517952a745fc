"""A barrier's declared relative degree is checked against its Lie derivatives when its conditions are built.

Issue 27 item 1: a wall of relative degree 2 declared 1 was accepted and crossed for 20 steps, flagged
``least_violation``. :func:`wrappers.cbf.barrier.check_relative_degree` (run by every
:class:`~wrappers.cbf.conditions.BarrierConditions`) refuses it naming the barrier; every barrier the package ships
passes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import MultiRobotTask, QuadrotorRoomTask, UnicycleTask
from wrappers import Barrier, BarrierConditions, SafetyFilter
from wrappers.cbf.barrier import check_relative_degree

torch.set_num_threads(1)

NAN_FROM = 0.9


def _f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)


def _g(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((torch.zeros_like(x[..., 0]), torch.ones_like(x[..., 0])), -1).unsqueeze(-1)


WALL = Barrier(lambda x: 1.0 - x[..., 0], 2, (2.0, 2.0), name="wall")


@pytest.mark.parametrize(
    ("rho", "h", "frozen", "match"),
    [
        (1, lambda x: 1.0 - x[..., 0], False, r"'wall': declared relative degree 1, but L_g h = 0 .*degree 2"),
        (2, lambda x: 1.0 - x[..., 1], False, r"'wall': declared relative degree 2, but L_g h != 0 .*degree 1"),
        (3, lambda x: 1.0 - x[..., 0], False, r"'wall': declared relative degree 3, but L_g psi_1 != 0 .*degree 2"),
        (1, lambda x: 1.0 - x[..., 0], True, r"'wall' \(frozen_input\): declared relative degree 1, .*not depend"),
    ],
)
def test_a_wrong_relative_degree_is_refused_with_the_barrier_name(rho: int, h: Any, frozen: bool, match: str) -> None:
    barrier = Barrier(h, rho, 1.0, name="wall", frozen_input=frozen)
    for backend in ("auto", "torch"):
        with pytest.raises(ValueError, match=match):
            BarrierConditions([WALL, barrier], _f, _g, 2, 1, backend=backend)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=match):  # the filter builds them: refused there too
        SafetyFilter(_f, _g, [barrier], [-1.0], [1.0], state_dim=2)


def test_the_issue_wall_declared_too_low_is_refused() -> None:
    """Issue 27: a wall of relative degree 2 declared 1 was crossed for 20 steps, flagged least_violation."""
    with pytest.raises(ValueError, match=r"Barrier 'wall'.*relative degree 2"):
        SafetyFilter(_f, _g, [Barrier(lambda x: 1.0 - x[..., 0], 1, 2.0, name="wall")], [-1.0], [1.0], state_dim=2)


def test_a_term_that_vanishes_on_a_line_is_refused_only_where_it_vanishes_everywhere() -> None:
    """The unicycle's eq. 9 barrier: ``L_g L_f b = 0`` on the head-on line. Generic probes (some on the line) pass;
    probes all on the line cannot tell it from a barrier of higher degree."""
    task = UnicycleTask(barrier_form="paper")
    (barrier,) = task.barriers()
    line = np.stack([task.head_on_state(d) for d in (0.3, 0.5, 0.8, 1.0)])
    rng = np.random.default_rng(0)
    mixed = np.concatenate((line, rng.standard_normal((4, 3))))
    BarrierConditions([barrier], task.f, task.g, 3, 1, probe_states=mixed)
    with pytest.raises(ValueError, match=r"'obstacle': declared relative degree 2, but L_g psi_1 = 0 at every one"):
        BarrierConditions([barrier], task.f, task.g, 3, 1, probe_states=line)


def test_non_finite_probe_states_are_no_evidence() -> None:
    """A barrier valid for p < 0.9 only: the probe states beyond are skipped, the rest decide."""
    root = Barrier(lambda x: torch.sqrt(NAN_FROM - x[..., 0]), 1, 1.0, name="root")
    probes = np.array([[0.95, 0.0], [2.0, 1.0], [0.1, 0.3], [-1.0, 0.5]])
    with pytest.raises(ValueError, match=r"'root'.*L_g h = 0 at every one of the 2 probe states"):
        check_relative_degree(root, _f, _g, torch.as_tensor(probes))
    check_relative_degree(Barrier(root.h, 2, 1.0, name="root"), _f, _g, torch.as_tensor(probes))
    check_relative_degree(Barrier(root.h, 2, 1.0, name="root"), _f, _g, torch.as_tensor(probes[:2]))  # none left


def _shipped_tasks() -> list[Any]:
    out: list[Any] = []
    for cls in (UnicycleTask, QuadrotorRoomTask, MultiRobotTask):
        out += [(cls, form) for form in cls.barrier_forms]
    return out


@pytest.mark.parametrize(("cls", "form"), _shipped_tasks(), ids=lambda v: getattr(v, "__name__", v))
def test_every_shipped_barrier_passes_the_check(cls: Any, form: str) -> None:
    """Every task's ``barriers()`` for every ``barrier_form`` (the explicit barriers even where the backup set is
    the default), at their default gains, at the default probe states and at the task's own states."""
    task = cls(barrier_form=form)
    rng = np.random.default_rng(0)
    x = torch.as_tensor(np.stack([task.sample_initial_state(rng) for _ in range(8)]))
    u = torch.as_tensor(rng.uniform(task.u_low.numpy(), task.u_high.numpy(), (8, task.nu)))
    for barrier in task.barriers():
        check_relative_degree(barrier, task.f, task.g, x, u)
    BarrierConditions(task.barriers(), task.f, task.g, task.nx, task.nu, backend="torch")
