"""The task models: dynamics against hand-written references, batching, dtypes, autograd."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from safe_nav_envs import QuadrotorRoomTask, TaskModel, UnicycleTask


def _unicycle_xdot(x: np.ndarray, u: np.ndarray, v: float = 1.0) -> np.ndarray:
    return np.array([v * math.cos(x[2]), v * math.sin(x[2]), u[0]])


def _quadrotor_xdot(x: np.ndarray, u: np.ndarray, m: float = 1.0, J: float = 0.1, g: float = 9.81) -> np.ndarray:
    _, _, th, vx, vz, om = x
    F, M = u
    return np.array([vx, vz, om, F * math.cos(th) / m, F * math.sin(th) / m - g, -M / J])


CASES = [(UnicycleTask, _unicycle_xdot), (QuadrotorRoomTask, _quadrotor_xdot)]


def _random_states(task: TaskModel, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = rng.uniform(-2.0, 2.0, size=(n, task.nx))
    u = rng.uniform(task.u_low.numpy(), task.u_high.numpy(), size=(n, task.nu))
    return x, u


@pytest.mark.parametrize(("task_cls", "reference"), CASES)
def test_xdot_matches_reference(task_cls: type[TaskModel], reference) -> None:
    task = task_cls()
    x, u = _random_states(task, np.random.default_rng(0), 50)
    got = task.xdot(torch.as_tensor(x), torch.as_tensor(u)).numpy()
    want = np.stack([reference(xi, ui) for xi, ui in zip(x, u, strict=True)])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("task_cls", "reference"), CASES)
def test_jacobians_match_finite_differences(task_cls: type[TaskModel], reference) -> None:
    """d(f + g u)/dx and d(f + g u)/du by autograd equal central differences of the reference."""
    task = task_cls()
    x, u = _random_states(task, np.random.default_rng(1), 10)
    eps = 1e-6
    for xi, ui in zip(x, u, strict=True):
        jx, ju = torch.autograd.functional.jacobian(task.xdot, (torch.as_tensor(xi), torch.as_tensor(ui)))
        fd_x = np.stack(
            [(reference(xi + eps * e, ui) - reference(xi - eps * e, ui)) / (2 * eps) for e in np.eye(task.nx)], -1
        )
        fd_u = np.stack(
            [(reference(xi, ui + eps * e) - reference(xi, ui - eps * e)) / (2 * eps) for e in np.eye(task.nu)], -1
        )
        np.testing.assert_allclose(jx.numpy(), fd_x, atol=1e-6)
        np.testing.assert_allclose(ju.numpy(), fd_u, atol=1e-6)


@pytest.mark.parametrize("task_cls", [UnicycleTask, QuadrotorRoomTask])
@pytest.mark.parametrize("batch", [(), (4,), (3, 5)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batch_shapes_and_dtypes(task_cls: type[TaskModel], batch: tuple[int, ...], dtype: torch.dtype) -> None:
    task = task_cls()
    x = torch.rand(*batch, task.nx, dtype=dtype)
    u = torch.rand(*batch, task.nu, dtype=dtype)
    assert task.f(x).shape == (*batch, task.nx)
    assert task.g(x).shape == (*batch, task.nx, task.nu)
    for out, shape in [
        (task.step(x, u), (*batch, task.nx)),
        (task.running_cost(x, u), batch),
        (task.terminal_cost(x), batch),
        (task.safety(x), batch),
        (task.constraints(x), (*batch, len(task.constraint_names))),
    ]:
        assert out.shape == shape
        assert out.dtype == dtype
    # Batched evaluation equals elementwise evaluation.
    flat_x, flat_u = x.reshape(-1, task.nx), u.reshape(-1, task.nu)
    each = torch.stack([task.step(xi, ui) for xi, ui in zip(flat_x, flat_u, strict=True)]) if flat_x.shape[0] else None
    if each is not None:
        torch.testing.assert_close(task.step(x, u).reshape(-1, task.nx), each)


@pytest.mark.parametrize("task_cls", [UnicycleTask, QuadrotorRoomTask])
def test_torch_func_and_autograd(task_cls: type[TaskModel]) -> None:
    task = task_cls()
    x = torch.rand(7, task.nx, dtype=torch.float64)
    u = torch.rand(7, task.nu, dtype=torch.float64)
    jac = torch.func.vmap(torch.func.jacrev(task.step, argnums=1))(x, u)
    assert jac.shape == (7, task.nx, task.nu)
    torch.testing.assert_close(jac, task.g(x) * task.dt)
    u.requires_grad_(True)
    cost = task.running_cost(task.step(x, u), u).sum() - task.safety(task.step(x, u)).sum()
    (grad,) = torch.autograd.grad(cost, u)
    assert torch.isfinite(grad).all()


def test_env_step_equals_task_step(env_id: str) -> None:
    env = gym.make(env_id)
    _, info = env.reset(seed=3)
    task = env.unwrapped.task
    rng = np.random.default_rng(3)
    for _ in range(10):
        state = info["state"]
        action = rng.uniform(task.u_low.numpy(), task.u_high.numpy()).astype(np.float32)
        _, _, terminated, truncated, info = env.step(action)
        want = task.wrap_angles(task.step(torch.as_tensor(state), torch.as_tensor(action, dtype=torch.float64)))
        np.testing.assert_array_equal(info["state"], want.numpy())
        if terminated or truncated:
            break


def test_wrap_angles() -> None:
    task = QuadrotorRoomTask()
    x = torch.tensor([[0.0, 1.0, 3 * math.pi, 0.0, 0.0, 0.0], [0.0, 1.0, -math.pi - 0.1, 0.0, 0.0, 0.0]])
    wrapped = task.wrap_angles(x)
    assert torch.all(wrapped[:, 2] >= -math.pi) and torch.all(wrapped[:, 2] < math.pi)
    torch.testing.assert_close(torch.cos(wrapped[:, 2]), torch.cos(x[:, 2]))
    torch.testing.assert_close(torch.sin(wrapped[:, 2]), torch.sin(x[:, 2]))
    assert torch.equal(wrapped[:, [0, 1, 3, 4, 5]], x[:, [0, 1, 3, 4, 5]])


def test_safety_is_min_of_constraints() -> None:
    task = QuadrotorRoomTask()
    x = torch.tensor([0.5, 1.85, math.pi / 2, 0.0, 0.0, 0.0])
    torch.testing.assert_close(task.constraints(x), torch.tensor([0.05, 1.75, 0.4, 1.4], dtype=x.dtype))
    torch.testing.assert_close(task.safety(x), torch.tensor(0.05, dtype=x.dtype))
    uni = UnicycleTask()
    torch.testing.assert_close(uni.safety(torch.tensor([0.0, 0.5, 0.0])), torch.tensor(0.3))


@pytest.mark.parametrize(
    ("task", "factors", "reference"),
    [
        (UnicycleTask(), {"speed": 1.1}, lambda x, u: _unicycle_xdot(x, u, v=1.1)),
        (QuadrotorRoomTask(), {"mass": 1.2, "inertia": 0.8}, lambda x, u: _quadrotor_xdot(x, u, m=1.2, J=0.08)),
    ],
    ids=["unicycle", "quadrotor"],
)
def test_mismatched_copy_scales_the_dynamics_only(task: TaskModel, factors: dict, reference) -> None:
    task.backup_margin(torch.zeros(task.nx, dtype=torch.float64))  # builds the cached certifier
    plant = task.mismatched(factors)
    assert "_certifiers" not in vars(plant) and "_certifiers" in vars(task)
    for name, factor in factors.items():
        assert getattr(plant, name) == pytest.approx(getattr(type(task)(), name) * factor)
        assert getattr(task, name) == getattr(type(task)(), name)  # the nominal model is untouched
    assert torch.equal(plant.u_high, task.u_high) and torch.equal(plant.goal, task.goal)
    rng = np.random.default_rng(0)
    x, u = _random_states(task, rng, 5)
    for xi, ui in zip(x, u, strict=True):
        xdot = plant.xdot(torch.as_tensor(xi), torch.as_tensor(ui)).numpy()
        np.testing.assert_allclose(xdot, reference(xi, ui), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(plant.constraints(torch.as_tensor(xi)), task.constraints(torch.as_tensor(xi)))
    with pytest.raises(ValueError, match=r"allowed: \["):
        task.mismatched({"dt": 2.0})


def test_a_task_written_against_backup_margin_keeps_its_tightening() -> None:
    """``BACKUP_MARGIN``, the old name of ``BACKUP_TIGHTENING``: read through and adopted from a subclass, warning."""
    from safe_nav_envs.tasks.unicycle import UnicycleTask

    with pytest.warns(DeprecationWarning, match="use BACKUP_TIGHTENING"):
        assert UnicycleTask.BACKUP_MARGIN == UnicycleTask.BACKUP_TIGHTENING == 0.01
    with pytest.warns(DeprecationWarning, match="OldTask.BACKUP_MARGIN is deprecated"):

        class OldTask(UnicycleTask):
            BACKUP_MARGIN = 0.05

    assert OldTask.BACKUP_TIGHTENING == 0.05
    spec = OldTask().backup_spec()
    assert spec is not None and spec.tightening == 0.05
    with pytest.warns(DeprecationWarning, match="use BACKUP_TIGHTENING"):
        assert OldTask().BACKUP_MARGIN == 0.05
