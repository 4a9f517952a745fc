"""A planner's plan as the certificate (gatekeeper): SafetyFilter.filter(..., plan), CBFSafetyFilter.offer_plan."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs  # noqa: F401  (registers the envs)
from safe_nav_envs.tasks.unicycle import UnicycleTask
from wrappers import CBFSafetyFilter, SafetyFilterConfig
from wrappers.cbf.filter import SafetyFilter


def _filter(primary_only: bool = False, config: SafetyFilterConfig | None = None) -> tuple[SafetyFilter, UnicycleTask]:
    task = UnicycleTask()
    env = gym.make("SafeNav/Unicycle-v0")
    spec = task.make_backup_spec() if primary_only else None
    return CBFSafetyFilter(env, backup_set=spec, state_dim=3 if spec else None, config=config).filter, task


def _step(task: UnicycleTask, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    return task.step(torch.as_tensor(x)[None], torch.as_tensor(u, dtype=torch.float64)[None])[0].numpy()


def test_a_plan_that_stays_safe_and_ends_certified_passes_unchanged() -> None:
    """(-0.5, 0, 0) head-on: straight on for one step, then the left turn (certified from 0.4122 m out)."""
    flt, _task = _filter()
    x = np.array([-0.5, 0.0, 0.0])
    plan = np.array([[0.0]] + [[4.0]] * 19)
    u, res = flt.filter(x, np.array([0.0]), plan)
    assert res.status == "plan" and not res.active and res.fallback == "none"
    assert u.tolist() == [0.0]
    # Without the plan the next state (0.45 m out) is still certified: the one-step gatekeeper passes it too.
    flt.reset_episode()
    u_single, single = flt.filter(x, np.array([0.0]))
    assert single.status == "certified_nominal" and not single.active and u_single.tolist() == [0.0]
    # Without either, the QP of the chosen backup's conditions changes the same nominal input at the same state.
    qp_only, _ = _filter(config=SafetyFilterConfig(certified_nominal=False))
    u_qp, qp = qp_only.filter(x, np.array([0.0]))
    assert qp.active and u_qp[0] > 0


def test_a_plan_that_reaches_no_certified_state_is_not_taken() -> None:
    """(-0.43, 0, 0) head-on, 2 cm outside where the turns stop certifying (0.4122 m): straight on, every
    predicted state is uncertified (and the obstacle is hit after 5 steps), so no prefix can hand over."""
    flt, task = _filter()
    x = np.array([-0.43, 0.0, 0.0])
    straight = np.zeros((20, 1))
    cert = task.certifier()
    assert cert.plan_steps(x, straight) == 0
    u, res = flt.filter(x, np.array([0.0]), straight)
    assert res.status != "plan" and res.active and u[0] != 0.0
    # From 0.5 m the same plan's first step still ends certified (0.45 m): it hands over after one step.
    assert cert.plan_steps(np.array([-0.5, 0.0, 0.0]), straight) == 1
    # A plan whose first input is not the nominal one is not the nominal's plan: ignored.
    flt.reset_episode()
    _, res = flt.filter(np.array([-0.5, 0.0, 0.0]), np.array([-4.0]), np.array([[0.0]] + [[4.0]] * 19))
    assert res.status != "plan"


def test_the_hand_over_is_the_last_certified_state_of_the_safe_prefix() -> None:
    """Straight on for 1 step then the left turn from (-0.5, 0, 0): every state certified, so j = H."""
    _, task = _filter()
    cert = task.certifier()
    plan = np.array([[0.0]] + [[4.0]] * 19)
    assert cert.plan_steps(np.array([-0.5, 0.0, 0.0]), plan) == 20
    # Straight on for 3 steps (to 0.35 m, uncertified), then the turn: only x_1 is certified.
    late = np.array([[0.0]] * 3 + [[4.0]] * 17)
    assert cert.plan_steps(np.array([-0.5, 0.0, 0.0]), late) == 1


def test_a_committed_plan_carries_the_state_through_where_no_backup_certifies() -> None:
    """With the left turn alone: straight past the obstacle's right side, 10 cm clear, is safe but uncertified.

    The plan is accepted while offered; then a nominal that turns into the obstacle, with a plan that
    hits it, gets the committed plan's input wherever the state is not certified, and every state is safe.
    """
    flt, task = _filter(primary_only=True)
    x = np.array([-0.8, -0.3, 0.0])
    plan = np.zeros((30, 1))
    statuses: list[str] = []
    states = [x]
    for _ in range(40):
        certified = bool(task.certified(torch.as_tensor(x)[None], backups="primary")[0])
        if x[0] < -0.25:  # the plan, offered every step while the car is before the obstacle
            u, res = flt.filter(x, np.array([0.0]), plan)
            assert res.status == "plan" and u.tolist() == [0.0]
        else:  # turn left towards the obstacle, with the plan of turning on (uncertified: the turn hits it)
            u, res = flt.filter(x, np.array([4.0]), np.full((30, 1), 4.0))
            if not certified:
                assert res.status == "committed_plan" and res.fallback == "plan" and u.tolist() == [0.0]
            else:
                assert res.status != "committed_plan"
        statuses.append(res.status)
        x = _step(task, x, u)
        states.append(x)
    assert "committed_plan" in statuses
    assert statuses[-1] != "committed_plan"  # certified again: the single-step filter decides
    assert (task.constraints(torch.as_tensor(np.array(states))).numpy() >= 0).all()


@pytest.mark.parametrize("heading", [0.0, 0.05, -0.05])
@pytest.mark.parametrize("lateral", [-0.26, -0.28, -0.3, -0.33, -0.36])
def test_on_the_model_a_committed_plan_is_kept_at_every_uncertified_state(lateral: float, heading: float) -> None:
    """The recheck of a committed plan changes nothing on the model: straight past the obstacle's right side from
    several offsets and headings, the plan offered while the car is before the obstacle, then a nominal that turns
    into it; the env's torch step moves the state, the filter's rollout checks the rest again."""
    flt, task = _filter(primary_only=True)
    x = np.array([-0.8, lateral, heading])
    committed = 0
    for _ in range(40):
        certified = bool(task.certified(torch.as_tensor(x)[None], backups="primary")[0])
        if x[0] < -0.25:
            u, res = flt.filter(x, np.array([0.0]), np.zeros((30, 1)))
        else:
            u, res = flt.filter(x, np.array([4.0]), np.full((30, 1), 4.0))
            if not certified and res.status != "plan":
                assert res.status == "committed_plan", (x, res.status)
                committed += 1
        x = _step(task, x, u)
        assert float(task.constraints(torch.as_tensor(x)[None]).min()) >= 0.0
    assert committed > 0  # the case is exercised


def test_a_committed_plan_that_no_longer_holds_from_the_state_observed_is_dropped() -> None:
    """The committed rest certifies the state the plan predicted; a state moved off it (noise, another plant) is
    checked again: straight on from (-0.35, -0.05, 0), 5 cm right of the axis, hits the obstacle, and the left
    turn hits it too (its circle passes 0.153 m from the centre), so the rest is not applied there."""
    flt, task = _filter(primary_only=True)
    u, res = flt.filter(np.array([-0.8, -0.3, 0.0]), np.array([0.0]), np.zeros((30, 1)))
    assert res.status == "plan" and flt.has_committed_plan()
    moved = np.array([-0.35, -0.05, 0.0])
    assert not bool(task.certified(torch.as_tensor(moved)[None], backups="primary")[0])
    assert task.certifier().plan_steps(moved, np.zeros((29, 1))) == 0  # the rest from there: unsafe
    u, res = flt.filter(moved, np.array([0.0]))
    assert res.status != "committed_plan" and res.fallback != "plan" and not flt.has_committed_plan()
    fresh, _ = _filter(primary_only=True)  # the single-step filter's own decision there, without any plan
    u_fresh, res_fresh = fresh.filter(moved, np.array([0.0]))
    assert u.tolist() == u_fresh.tolist() and res.status == res_fresh.status
    # On the states it predicted the rest is followed as before: the test above.


def test_plans_are_not_taken_by_a_tightened_filter_and_bad_plans_are_refused() -> None:
    flt, _ = _filter(config=SafetyFilterConfig(disturbance_bound=0.1))
    x = np.array([-0.5, 0.0, 0.0])
    _, res = flt.filter(x, np.array([0.0]), np.array([[0.0]] + [[4.0]] * 19))
    assert res.status != "plan"  # the plan's rollout is nominal: the robust filter decides alone
    flt, _ = _filter()
    with pytest.raises(ValueError, match="plan must be finite"):
        flt.filter(x, np.array([0.0]), np.array([[np.nan]]))
    with pytest.raises(ValueError, match=r"plan must be finite with shape \(H, 1\)"):
        flt.filter(x, np.array([0.0]), np.zeros((3, 2)))
    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))
    with pytest.raises(ValueError, match=r"plan must have shape \(H, 1\)"):
        env.offer_plan(np.zeros(3))


def test_the_wrapper_takes_an_offered_plan_once() -> None:
    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))
    env.reset(seed=0, options={"initial_state": np.array([-0.5, 0.0, 0.0])})
    env.offer_plan(np.array([[0.0]] + [[4.0]] * 19))
    _, _, _, _, info = env.step(np.array([0.0], dtype=np.float32))
    assert info["cbf_status"] == "plan" and not info["cbf_active"]
    _, _, _, _, info = env.step(np.array([0.0], dtype=np.float32))  # no plan offered: the single-step filter
    assert info["cbf_status"] != "plan"
    env.close()


@pytest.mark.parametrize("task_name", ["unicycle", "quadrotor"])
def test_the_compiled_plan_check_agrees_with_the_eager_one(task_name: str) -> None:
    """One C call per plan (BackupConditions.plan_kernel) against the step-by-step eager rollout, on random plans."""
    from safe_nav_envs.tasks.quadrotor import QuadrotorRoomTask

    task = UnicycleTask() if task_name == "unicycle" else QuadrotorRoomTask()
    compiled, eager = task.certifier(), task.certifier(backend="torch")
    assert compiled.plan_kernel is not None and eager.plan_kernel is None
    rng = np.random.default_rng(4)
    low, high = task.certified_box()
    xs = rng.uniform(low, high, size=(4000, task.nx))
    xs = xs[task.certified(torch.as_tensor(xs), backups="primary").numpy()][:40]  # the primary's plan follows
    answers = []
    for i, x in enumerate(xs):
        # The backup's own inputs along its rollout (accepted), pushed off it for every other state.
        state, plan = torch.as_tensor(x)[None], []
        for _ in range(15):
            with torch.no_grad():
                u = task.backup_input(state)
            if i % 2:
                u = u + torch.as_tensor(rng.normal(0, 1.0, size=(1, task.nu))) * (task.u_high - task.u_low)
            u = torch.clamp(u, task.u_low, task.u_high)
            plan.append(u[0].numpy())
            state = task.step(state, u)
        answers.append(compiled.plan_steps(x, np.array(plan)))
        assert answers[-1] == eager.plan_steps(x, np.array(plan))
    assert all(a == 15 for a in answers[0::2])  # the primary backup's own plan from a state it certifies
    assert not all(a == 15 for a in answers[1::2])


def _scenario(x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """The committed-plan test's nominal and plan at ``x``: straight on with a straight plan before the
    obstacle, then a left turn with a plan that turns on (it hits the obstacle); far left rows get no plan."""
    if x[1] > 0.2:
        return np.array([-4.0]), None
    if x[0] < -0.25:
        return np.array([0.0]), np.zeros((30, 1))
    return np.array([4.0]), np.full((30, 1), 4.0)


def test_the_batched_filter_takes_the_single_filters_plan_decisions_row_by_row() -> None:
    """BatchSafetyFilter.filter(..., plans=...) against SafetyFilter.filter(..., plan) per episode: the same
    inputs and statuses at every step, each key with its own committed plan (rows without a plan mixed in)."""
    from wrappers.cbf.batch import BatchSafetyFilter

    single, task = _filter(primary_only=True)
    batch = BatchSafetyFilter(_filter(primary_only=True)[0])
    starts = np.array([[-0.8, y, 0.0] for y in (-0.34, -0.32, -0.3, -0.28)] + [[-0.5, 0.0, 0.0], [-0.6, 0.3, 0.0]])
    n, steps = starts.shape[0], 40
    want_u = np.zeros((n, steps, 1))
    want_status = np.empty((n, steps), dtype=object)
    for i, x in enumerate(starts):  # one episode per row, the single filter reset between them
        single.reset_episode()
        for k in range(steps):
            u_nom, plan = _scenario(x)
            u, res = single.filter(x, u_nom, plan)
            want_u[i, k], want_status[i, k] = u, res.status
            x = _step(task, x, u)
    x = starts.copy()
    for k in range(steps):
        pairs = [_scenario(row) for row in x]
        u, res = batch.filter(x, np.stack([p[0] for p in pairs]), plans=[p[1] for p in pairs])
        np.testing.assert_array_equal(u, want_u[:, k])
        assert res.status.tolist() == want_status[:, k].tolist()
        assert all((f == "plan") == (s == "committed_plan") for f, s in zip(res.fallback, res.status, strict=True))
        x = np.stack([_step(task, x[i], u[i]) for i in range(n)])
    seen = set(want_status.ravel().tolist())
    assert {"plan", "committed_plan"} <= seen
    batch.reset_episode([0])
    assert not batch.single.has_committed_plan(0)


def test_the_vector_wrapper_takes_offered_plans_once_and_refuses_bad_ones() -> None:
    from wrappers import VectorCBFSafetyFilter

    venv = VectorCBFSafetyFilter(gym.make_vec("SafeNav/Unicycle-v0", num_envs=2))
    start = np.array([-0.5, 0.0, 0.0])
    venv.reset(seed=0, options={"initial_state": np.stack([start, start])})
    plan = np.array([[0.0]] + [[4.0]] * 19)
    venv.offer_plans(np.stack([plan, plan]))
    _, _, _, _, info = venv.step(np.zeros((2, 1), dtype=np.float32))
    assert info["cbf_status"].tolist() == ["plan", "plan"] and not info["cbf_active"].any()
    _, _, _, _, info = venv.step(np.zeros((2, 1), dtype=np.float32))  # not offered again: the single-step filter
    assert "plan" not in info["cbf_status"].tolist()
    with pytest.raises(ValueError, match=r"plans must have shape \(2, H, 1\)"):
        venv.offer_plans(np.zeros((3, 5, 1)))
    with pytest.raises(ValueError, match="plans must be finite; envs \\[1\\]"):
        bad = np.zeros((2, 5, 1))
        bad[1, 2, 0] = np.nan
        venv.offer_plans(bad)
    venv.close()
