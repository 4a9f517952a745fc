"""The shared rollout and Problem 4 cost of ``agents.planning``."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import planning
from agents.planning import PenalisedCost, action_box, default_penalty, rollout, shift_plan, to_state_batch
from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask


def test_rollout_is_the_models_step() -> None:
    task = UnicycleTask()
    x0 = torch.tensor([[-0.8, 0.1, 0.2], [-0.6, -0.2, 0.0]], dtype=torch.float64)
    U = torch.linspace(-3, 3, 2 * 5).reshape(2, 5, 1).double()
    X = rollout(task, x0, U)
    assert X.shape == (2, 6, 3)
    x = x0
    for k in range(5):
        assert torch.equal(X[:, k], x)
        x = task.step(x, U[:, k])
    assert torch.equal(X[:, 5], x)


def test_rollout_broadcasts_one_state_over_samples() -> None:
    task = QuadrotorRoomTask()
    x0 = torch.tensor([[0.1, 1.0, 1.5, 0.3, -0.2, 0.1]], dtype=torch.float64)
    U = torch.rand(1, 7, 4, 2, dtype=torch.float64) * task.u_high
    X = rollout(task, x0.unsqueeze(1), U)
    assert X.shape == (1, 7, 5, 6)
    assert torch.equal(X[0, 3], rollout(task, x0[0], U[0, 3]))


def test_cost_indexing_by_hand() -> None:
    """running on x_0..x_{H-1}, penalty on x_1..x_H, terminal on x_H."""
    task = UnicycleTask()
    cost = PenalisedCost(task, weight=3.0, penalty_margin=0.5)
    x0 = torch.tensor([-0.9, 0.0, 0.0], dtype=torch.float64)
    U = torch.zeros(3, 1, dtype=torch.float64)
    value, X = cost(x0, U)
    xs = [-0.9 + 0.05 * k for k in range(4)]
    running = sum(abs(x - 0.5) for x in xs[:3])
    penalty = sum(max(0.0, 0.5 - (abs(x) - 0.2)) for x in xs[1:])
    assert value.item() == pytest.approx(running + 3.0 * penalty, rel=1e-12)
    assert X.shape == (4, 3)


def test_cost_includes_terminal(lq_task) -> None:
    cost = PenalisedCost(lq_task, weight=1.0, penalty_margin=0.0)
    x0 = torch.tensor([1.0, 0.0], dtype=torch.float64)
    value, _ = cost(x0, torch.zeros(2, 1, dtype=torch.float64))
    assert value.item() == pytest.approx(3.0)  # |x|^2 = 1 at k = 0, 1 and at the terminal k = 2


def test_shift_plan_repeats_last() -> None:
    U = torch.arange(6.0).reshape(1, 3, 2)
    assert shift_plan(U).tolist() == [[[2.0, 3.0], [4.0, 5.0], [4.0, 5.0]]]


def test_action_box_fits_float32() -> None:
    task = QuadrotorRoomTask()
    low, high = action_box(task)
    assert torch.all(high <= task.u_high) and torch.all(low >= task.u_low)
    assert np.all(high.numpy().astype(np.float32) <= task.u_high.numpy().astype(np.float32))
    assert np.all(high.numpy() <= task.u_high.numpy().astype(np.float32).astype(np.float64))


def test_defaults_and_validation() -> None:
    assert default_penalty(UnicycleTask()) != default_penalty(QuadrotorRoomTask())
    with pytest.raises(ValueError, match="lambda"):
        PenalisedCost(UnicycleTask(), weight=-1.0, penalty_margin=0.1)
    with pytest.raises(ValueError, match="delta"):
        PenalisedCost(UnicycleTask(), weight=1.0, penalty_margin=float("nan"))
    with pytest.raises(ValueError, match="shape"):
        to_state_batch(UnicycleTask(), np.zeros(4), torch.float64)
    with pytest.raises(ValueError, match="finite"):
        to_state_batch(UnicycleTask(), np.array([0.0, np.nan, 0.0]), torch.float64)


@pytest.mark.slow
def test_many_compiled_planners_in_one_process(lq_task, monkeypatch: pytest.MonkeyPatch) -> None:
    """More compiled planners than dynamo's recompile limit still compile (a sweep builds dozens).

    The limit is lowered to 1 here so that the second instance of each planner would be
    refused without ``compile_solver``'s raised limit.
    """
    import torch._dynamo

    from agents import GMPC, MPPI, GMPCConfig, MPPIConfig

    monkeypatch.setattr(torch._dynamo.config, "recompile_limit", 1)
    x = torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    for weight in (1.0, 2.0):
        gmpc = GMPC(lq_task, GMPCConfig(horizon=3, max_iterations=2, compile=True, penalty_weight=weight))
        mppi = MPPI(lq_task, MPPIConfig(horizon=3, samples=8, compile=True, penalty_weight=weight))
        mppi.reset(seed=0)
        assert bool(torch.isfinite(gmpc.plan(x)).all())
        assert bool(torch.isfinite(mppi.plan(x)).all())


def _backup_margin_by_hand(x: np.ndarray) -> float:
    """The unicycle's backup certificate of one state, written out: Euler left turn, 8 steps."""
    v, dt, w, r, tight = 1.0, 0.05, 4.0, 0.2, 0.01
    px, py, th = x
    low = np.hypot(px, py) - r
    for _ in range(8):
        px, py, th = px + dt * v * np.cos(th), py + dt * v * np.sin(th), th + dt * w
        low = min(low, np.hypot(px, py) - r)
    rho = v * dt / (2 * np.sin(w * dt / 2))
    centre = (px - rho * np.sin(th - w * dt / 2), py + rho * np.cos(th - w * dt / 2))
    return min(low, np.hypot(*centre) - rho - r) - tight


def test_backup_penalty_by_hand() -> None:
    """penalty_on="backup": the penalty is on the backup certificate of every predicted state."""
    task = UnicycleTask()
    cost = PenalisedCost(task, weight=3.0, penalty_margin=0.02, penalty_on="backup")
    x0 = torch.tensor([-0.6, 0.0, 0.0], dtype=torch.float64)
    U = torch.zeros(4, 1, dtype=torch.float64)
    value, X = cost(x0, U)
    running = sum(abs(-0.6 + 0.05 * k - 0.5) for k in range(4))
    margins = [_backup_margin_by_hand(X[k].numpy()) for k in range(1, 5)]
    assert min(margins) < 0.02 < max(margins)  # the penalty is active on part of the plan
    penalty = sum(max(0.0, 0.02 - m) for m in margins)
    assert value.item() == pytest.approx(running + 3.0 * penalty, rel=1e-10)
    # The same certificate decides certification; it is differentiable.
    xs = torch.tensor([[-0.6, 0.0, 0.0], [-0.3, 0.3, 0.5], [-0.45, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    margin = task.backup_margin(xs)
    assert margin.detach().numpy() == pytest.approx([_backup_margin_by_hand(x) for x in xs.detach().numpy()], abs=1e-12)
    assert torch.equal(task.certified(xs.detach()), margin.detach() >= 0)
    (grad,) = torch.autograd.grad(margin.sum(), xs)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_penalty_on_validation(lq_task) -> None:
    with pytest.raises(ValueError, match="penalty_on must be one of"):
        PenalisedCost(UnicycleTask(), weight=1.0, penalty_margin=0.1, penalty_on="obstacle")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="backup controller"):
        PenalisedCost(lq_task, weight=1.0, penalty_margin=0.1, penalty_on="backup")
    from agents.gmpc import GMPCConfig
    from agents.mppi import MPPIConfig

    for cls in (GMPCConfig, MPPIConfig):
        with pytest.raises(ValueError, match="penalty_on"):
            cls(penalty_on="l")  # type: ignore[arg-type]


@pytest.fixture()
def _no_inductor_dir(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """``$TORCHINDUCTOR_CACHE_DIR`` unset (restored afterwards), and the once-per-process choice undone."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", "placeholder")  # records the original value to restore
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    planning._private_inductor_cache.cache_clear()
    yield
    planning._private_inductor_cache.cache_clear()


@pytest.mark.usefixtures("_no_inductor_dir")
def test_inductor_cache_is_a_private_per_user_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    planning._private_inductor_cache()
    path = tmp_path / "safe_nav" / "torchinductor"
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(path)
    assert path.is_dir() and (path.stat().st_mode & 0o777) == 0o700 and path.stat().st_uid == os.geteuid()


@pytest.mark.usefixtures("_no_inductor_dir")
def test_inductor_default_written_by_dynamo_counts_as_unset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Importing ``torch._dynamo`` writes inductor's ``<tmp>/torchinductor_<user>`` into the environment."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", os.path.abspath(default_cache_dir()))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    planning._private_inductor_cache()
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "safe_nav" / "torchinductor")


@pytest.mark.usefixtures("_no_inductor_dir")
def test_inductor_cache_set_by_the_user_is_kept(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", "/somewhere/chosen")
    planning._private_inductor_cache()
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == "/somewhere/chosen"


@pytest.mark.usefixtures("_no_inductor_dir")
def test_an_inductor_cache_of_another_user_is_not_used(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    planted = tmp_path / "safe_nav" / "torchinductor"
    planted.mkdir(parents=True)
    planted.chmod(0o777)  # world-writable: another user could have put compiled code in it
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    with pytest.warns(RuntimeWarning, match="writable by group or others"):
        planning._private_inductor_cache()
    chosen = Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])
    assert chosen != planted and (chosen.stat().st_mode & 0o777) == 0o700 and chosen.stat().st_uid == os.geteuid()
    chosen.rmdir()
