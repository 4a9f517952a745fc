"""Backup-set CBF conditions: known answers, sensitivities against finite differences, the filter hook, errors."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import UnicycleTask
from wrappers import BackupConditions, BackupSpec, NonFiniteConditionError, SafetyFilter, SafetyFilterConfig

torch.set_num_threads(1)

DT = 0.05


# --- the double integrator p_dd = u, |u| <= 1, wall at p = 1, full braking --------------------------------------------
def _di_f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), dim=-1)


def _di_g(x: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(x[..., 1])
    return torch.stack((zero, zero + 1.0), dim=-1).unsqueeze(-1)


def _brake(eps: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """Smooth full braking ``-tanh(v / eps)``; the Euler rollout is stable near rest for ``eps > dt / 2``."""
    return lambda x: -torch.tanh(x[..., 1:2] / eps)


def _deadbeat_brake(x: torch.Tensor) -> torch.Tensor:
    """``-clamp(v / dt, -1, 1)``: exactly -1 for ``v >= dt``, then one step to rest (Lipschitz, for closed forms)."""
    return -torch.clamp(x[..., 1:2] / DT, -1.0, 1.0)


def _wall(x: torch.Tensor) -> torch.Tensor:
    return 1.0 - x[..., 0]


def _at_rest(x: torch.Tensor) -> torch.Tensor:
    # At rest or moving away; 1e-3 m/s of slack because the smooth brake only approaches v = 0.
    return 1e-3 - x[..., 1]


def _di_conditions(
    eps: float = DT, steps: int = 30, every: int = 1, alpha: float = 5.0, controller: Callable | None = None
) -> BackupConditions:
    pi_b = _brake(eps) if controller is None else controller
    bs = BackupSpec(pi_b, _wall, _at_rest, dt=DT, steps=steps, sample_every=every, alpha=alpha)
    return BackupConditions(_di_f, _di_g, bs, 2, 1, [-1.0], [1.0])


@pytest.mark.parametrize("v", [0.5, 1.0, 1.25])
def test_double_integrator_barriers_equal_the_euler_braking_closed_form(v: float) -> None:
    """While braking at -1, Euler gives p_k = p + k v dt - dt^2 k (k - 1) / 2; stopped, it stays put."""
    p = -0.3
    cond = _di_conditions(steps=30, controller=_deadbeat_brake)
    h, _, _ = cond(np.array([p, v]), np.zeros(1))
    stop = round(v / DT)  # v is a multiple of dt: the brake ends exactly at v = 0
    ks = np.arange(1, 31)
    kk = np.minimum(ks, stop)
    p_k = p + kk * v * DT - DT**2 * kk * (kk - 1) / 2
    np.testing.assert_allclose(h[:-1], 1.0 - p_k, atol=1e-12)
    np.testing.assert_allclose(h[-1], 1e-3 - 0.0, atol=1e-9)
    # The Euler stopping point p + v^2/2 + v dt/2 lies v dt / 2 beyond the continuous one, p + v^2/2.
    np.testing.assert_allclose(1.0 - h[:-1].min(), p + v**2 / 2 + v * DT / 2, atol=1e-12)
    assert 1.0 - h[:-1].min() - (p + v**2 / 2) == pytest.approx(v * DT / 2, abs=1e-12)
    assert cond.names[0] == "l0@k1" and cond.names[-1] == "terminal@k30" and cond.m == 31


@pytest.mark.parametrize("v", [0.5, 1.0, 1.25])
def test_double_integrator_smooth_brake_equals_its_euler_sum_and_stops_a_little_later(v: float) -> None:
    """The smooth brake: barriers equal the rollout's sum p + dt sum v_k; it brakes softer, so it stops later."""
    p = -0.3
    cond = _di_conditions(steps=40)
    h, _, _ = cond(np.array([p, v]), np.zeros(1))
    pk, vk, ps = p, v, []
    for _ in range(40):
        pk, vk = pk + vk * DT, vk - math.tanh(vk / DT) * DT
        ps.append(pk)
    np.testing.assert_allclose(h[:-1], 1.0 - np.array(ps), atol=1e-12)
    stop = 1.0 - h[:-1].min()
    assert p + v**2 / 2 + v * DT / 2 < stop < p + v**2 / 2 + 2 * v * DT


def test_double_integrator_forbids_accelerating_when_close_and_allows_it_when_far() -> None:
    cond = _di_conditions(eps=0.05, steps=40)
    flt = SafetyFilter(_di_f, _di_g, [], [-1.0], [1.0], conditions=cond)
    # Close: braking now stops at 0.4 + 0.5 + 0.025 = 0.925 < 1, full throttle would not.
    x_close = np.array([0.4, 1.0])
    _, a, b = cond(x_close, np.zeros(1))
    assert np.any(a + b[:, 0] * 1.0 < 0)  # accelerating towards the wall is forbidden
    assert np.all(a + b[:, 0] * -1.0 >= 0)  # braking is allowed
    u, res = flt.filter(x_close, np.array([1.0]))
    assert u[0] < 0.5 and res.active and not res.infeasible
    # Far: full throttle is fine.
    x_far = np.array([-3.0, 1.0])
    _, a, b = cond(x_far, np.zeros(1))
    assert np.all(a + b[:, 0] * 1.0 >= 0)
    u, res = flt.filter(x_far, np.array([1.0]))
    assert u[0] == 1.0 and res.status == "inactive"


def test_double_integrator_closed_loop_never_hits_the_wall() -> None:
    cond = _di_conditions(eps=0.05, steps=40)
    flt = SafetyFilter(_di_f, _di_g, [], [-1.0], [1.0], conditions=cond)
    x = np.array([-1.0, 0.5])
    for _ in range(200):
        u, _ = flt.filter(x, np.array([1.0]))
        x = x + np.array([x[1], u[0]]) * DT
        assert x[0] < 1.0
    assert x[0] > 0.5  # it got close: the filter is not overly conservative


# --- the unicycle with the constant full turn -------------------------------------------------------------------------
TASK = UnicycleTask()
U_MAX, SPEED, R_OBS = 4.0, 1.0, 0.2
TURN = SPEED / U_MAX


def _turn(x: torch.Tensor) -> torch.Tensor:
    return torch.full((*x.shape[:-1], 1), U_MAX, dtype=x.dtype)


def _circle(x: torch.Tensor) -> torch.Tensor:
    """The full-turn circle about ``c(x)`` clears the obstacle; 4 cm for Euler leaving the continuous circle."""
    c = x[..., :2] + TURN * torch.stack((-torch.sin(x[..., 2]), torch.cos(x[..., 2])), dim=-1)
    return torch.linalg.vector_norm(c - TASK.obstacle_center.to(x), dim=-1) - (TURN + R_OBS + 0.04)


def _smooth_turn(x: torch.Tensor) -> torch.Tensor:
    # A state-dependent backup, so that the controller's own derivative enters the sensitivity.
    return U_MAX * torch.tanh(2.0 + x[..., 1:2] + 0.3 * torch.sin(x[..., 2:3]))


def _unicycle_conditions(controller: Callable[[torch.Tensor], torch.Tensor] = _turn, **kw: object) -> BackupConditions:
    bs = BackupSpec(controller, TASK.constraints, _circle, dt=DT, steps=16, sample_every=4, alpha=5.0)
    return BackupConditions(TASK.f, TASK.g, bs, 3, 1, [-U_MAX], [U_MAX], **kw)  # type: ignore[arg-type]


def _fd_gradients(cond: BackupConditions, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    grad = np.zeros((cond.m, x.shape[0]))
    for i in range(x.shape[0]):
        e = np.zeros_like(x)
        e[i] = eps
        grad[:, i] = (cond(x + e, np.zeros(cond.nu))[0] - cond(x - e, np.zeros(cond.nu))[0]) / (2 * eps)
    return grad


@pytest.mark.parametrize("case", ["double_integrator", "unicycle", "unicycle_smooth_turn", "unicycle_jacrev"])
def test_sensitivity_matches_central_finite_differences(case: str) -> None:
    rng = np.random.default_rng(1)
    if case == "double_integrator":
        cond, f, g = _di_conditions(eps=0.3, steps=25, every=5), _di_f, _di_g
        states = np.c_[rng.uniform(-2, 1, 8), rng.uniform(-1, 2, 8)]
    else:
        kw = {"gradient": "jacrev"} if case == "unicycle_jacrev" else {}
        cond = _unicycle_conditions(_smooth_turn if case == "unicycle_smooth_turn" else _turn, **kw)
        f, g = TASK.f, TASK.g
        states = np.c_[rng.uniform(-1.5, 1.5, (8, 2)), rng.uniform(-math.pi, math.pi, 8)]
    for x in states:
        h, grad = cond.gradients(x)
        np.testing.assert_allclose(grad, _fd_gradients(cond, x), atol=1e-6, rtol=1e-6)
        # And the conditions are built from exactly this gradient: a = dh.f + alpha h, b = dh.g.
        _, a, b = cond(x, np.zeros(cond.nu))
        xt = torch.as_tensor(x)[None]
        np.testing.assert_allclose(a, grad @ f(xt)[0].numpy() + cond.backup_set.alpha * h, atol=1e-12)
        np.testing.assert_allclose(b, grad @ g(xt)[0].numpy(), atol=1e-12)


def test_unicycle_terminal_barrier_is_invariant_under_the_turn_up_to_euler() -> None:
    """With a constant turn, c(x) is fixed in continuous time: h_S at the end of the rollout ~ h_S now."""
    cond = _unicycle_conditions()
    x = np.array([-0.6, 0.1, 0.3])
    h, _, _ = cond(x, np.zeros(1))
    h_now = float(_circle(torch.as_tensor(x)))
    assert abs(h[-1] - h_now) < 0.04  # the design margin covers the Euler drift of the circle
    traj = cond.rollout(x)
    assert traj.shape == (17, 3)
    np.testing.assert_allclose(h[:-1], TASK.constraints(torch.as_tensor(traj[4::4]))[:, 0].numpy(), atol=1e-12)


HEAD_ON = [(-0.8, 0.0, 0.0), (-0.6, 0.0, 0.0), (-0.45, 0.0, 0.0)]


def _closed_loop_min_clearance(flt: SafetyFilter, x0: np.ndarray, steps: int = 60) -> tuple[float, set[str]]:
    x = torch.as_tensor(x0, dtype=torch.float64)
    lowest, statuses = math.inf, set()
    for _ in range(steps):
        u, res = flt.filter(x.numpy(), np.zeros(1))  # the nominal drives straight
        statuses.add(res.status)
        x = TASK.step(x, torch.as_tensor(u))
        lowest = min(lowest, float(TASK.constraints(x)[0]))
    return lowest, statuses


@pytest.mark.parametrize("fallback", ["least_violation", "backup"])
def test_unicycle_head_on_straight_nominal_never_enters_the_obstacle(fallback: str) -> None:
    cfg = SafetyFilterConfig(infeasible_fallback=fallback)  # type: ignore[arg-type]
    flt = SafetyFilter(TASK.f, TASK.g, [], [-U_MAX], [U_MAX], cfg, conditions=_unicycle_conditions())
    assert flt.backend == "compiled" and flt.nx == 3 and flt.m == 5
    for x0 in HEAD_ON:
        lowest, _ = _closed_loop_min_clearance(flt, np.array(x0))
        assert lowest > 0.0, (x0, lowest)
    # Random starts in the set where the backup trajectory is safe.
    rng = np.random.default_rng(3)
    cond = _unicycle_conditions()
    tried = 0
    while tried < 5:
        x0 = np.r_[rng.uniform(-1.0, -0.3, 1), rng.uniform(-0.4, 0.4, 1), rng.uniform(-0.8, 0.8, 1)]
        if np.min(cond(x0, np.zeros(1))[0]) <= 0:
            continue
        tried += 1
        lowest, _ = _closed_loop_min_clearance(flt, x0)
        assert lowest > 0.0, (x0.tolist(), lowest)


def test_hocbf_filter_goes_through_the_obstacle_head_on() -> None:
    """The contrast: on the symmetry line the HOCBF's L_g vanishes and the straight nominal is never corrected."""
    flt = SafetyFilter(TASK.f, TASK.g, TASK.barriers(), [-U_MAX], [U_MAX], state_dim=3)
    lowest, _ = _closed_loop_min_clearance(flt, np.array(HEAD_ON[1]))
    assert lowest < 0.0


def test_backup_fallback_applies_the_backup_action_when_infeasible() -> None:
    cond = _unicycle_conditions()
    flt = SafetyFilter(
        TASK.f, TASK.g, [], [-U_MAX], [U_MAX], SafetyFilterConfig(infeasible_fallback="backup"), conditions=cond
    )
    x = np.array([-0.3, 0.0, 0.0])  # too close: no input satisfies every condition
    u, res = flt.filter(x, np.zeros(1))
    assert res.status == "backup" and res.infeasible and u[0] == U_MAX
    np.testing.assert_array_equal(cond.backup_action(x), [U_MAX])


# --- batch, shapes, non-finite states, errors -------------------------------------------------------------------------
def test_batch_equals_single_and_shapes() -> None:
    rng = np.random.default_rng(2)
    for cond in (_unicycle_conditions(), _di_conditions(eps=0.2, steps=10, every=3)):
        xs = rng.standard_normal((6, cond.nx))
        h, a, b = cond.batch(xs, np.zeros((6, cond.nu)))
        assert h.shape == (6, cond.m) and a.shape == (6, cond.m) and b.shape == (6, cond.m, cond.nu)
        assert h.dtype == a.dtype == b.dtype == np.float64
        for i, x in enumerate(xs):
            hi, ai, bi = cond(x, np.zeros(cond.nu))
            np.testing.assert_allclose(hi, h[i], atol=1e-12)
            np.testing.assert_allclose(ai, a[i], atol=1e-12)
            np.testing.assert_allclose(bi, b[i], atol=1e-12)


def test_multiple_constraints_give_one_barrier_each() -> None:
    def two(x: torch.Tensor) -> torch.Tensor:
        return torch.stack((1.0 - x[..., 0], 5.0 + x[..., 0]), dim=-1)

    bs = BackupSpec(_brake(0.2), two, _at_rest, dt=DT, steps=6, sample_every=3)
    cond = BackupConditions(_di_f, _di_g, bs, 2, 1)
    assert cond.m == 2 * 2 + 1 and cond.names == ("l0@k3", "l1@k3", "l0@k6", "l1@k6", "terminal@k6")
    h, _, _ = cond(np.array([0.0, 0.5]), np.zeros(1))
    assert h[0] + h[1] == pytest.approx(6.0) and h[2] + h[3] == pytest.approx(6.0)


def test_non_finite_state_or_rollout_is_marked_infeasible_never_nan() -> None:
    cond = _unicycle_conditions()
    h, a, b = cond(np.array([np.nan, 0.0, 0.0]), np.zeros(1))
    assert not np.isnan(h).any() and not np.isnan(a).any() and not np.isnan(b).any()
    assert np.all(a == -np.inf) and np.all(b == 0) and cond.fallback_reason == "non-finite state"
    # A backup that blows up (log of a negative number) somewhere along the rollout.
    bs = BackupSpec(lambda x: torch.log(x[..., 1:2]), _wall, _at_rest, dt=DT, steps=5)
    bad = BackupConditions(_di_f, _di_g, bs, 2, 1, [-1.0], [1.0])
    h, a, b = bad.batch(np.array([[0.0, -1.0], [0.0, 0.5]]), np.zeros((2, 1)))
    assert not np.isnan(np.r_[h.ravel(), a.ravel(), b.ravel()]).any()
    assert np.all(a[0] == -np.inf) and np.all(np.isfinite(a[1]))
    assert bad.fallback_reason == "non-finite backup rollout or sensitivity"
    assert np.all(np.isfinite(bad.backup_action(np.array([0.0, -1.0]))))
    # The backup action itself is NaN there: never applied (nor the nominal); the declared safe input, else raise.
    with pytest.raises(NonFiniteConditionError, match=r"x = \[0\.0, -1\.0\]"):
        SafetyFilter(_di_f, _di_g, [], [-1.0], [1.0], conditions=bad).filter(np.array([0.0, -1.0]), np.array([0.3]))
    flt = SafetyFilter(_di_f, _di_g, [], [-1.0], [1.0], SafetyFilterConfig(safe_action=(0.0,)), conditions=bad)
    with pytest.warns(RuntimeWarning, match="no answer"):
        u, res = flt.filter(np.array([0.0, -1.0]), np.array([0.3]))
    assert res.infeasible and u.tolist() == [0.0] and res.fallback == "safe_action"


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("dt", 0.0),
        ("dt", math.inf),
        ("steps", 0),
        ("steps", 2.0),
        ("sample_every", 0),
        ("sample_every", 31),
        ("alpha", -1.0),
        ("margin", -0.1),
        ("margin", math.nan),
        ("controller", None),
        ("safety", 3.0),
        ("terminal", "h"),
    ],
)
def test_bad_backup_set_fields_raise_naming_the_field(field: str, value: object) -> None:
    kw: dict[str, object] = {
        "controller": _brake(0.1),
        "safety": _wall,
        "terminal": _at_rest,
        "dt": DT,
        "steps": 30,
        "sample_every": 1,
        "alpha": 5.0,
        "margin": 0.0,
    }
    kw[field] = value
    with pytest.raises(ValueError, match=field):
        BackupSpec(**kw)  # type: ignore[arg-type]


def test_bad_conditions_arguments_raise() -> None:
    bs = BackupSpec(_brake(0.1), _wall, _at_rest, dt=DT, steps=5)
    with pytest.raises(ValueError, match="backup_set"):
        BackupConditions(_di_f, _di_g, "bs", 2, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="nx"):
        BackupConditions(_di_f, _di_g, bs, 0, 1)
    with pytest.raises(ValueError, match="gradient"):
        BackupConditions(_di_f, _di_g, bs, 2, 1, gradient="fd")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="u_low and u_high"):
        BackupConditions(_di_f, _di_g, bs, 2, 1, u_low=[-1.0])
    with pytest.raises(ValueError, match="f must map"):
        BackupConditions(lambda x: x[..., :1], _di_g, bs, 2, 1)
    with pytest.raises(ValueError, match="controller must map"):
        BackupConditions(_di_f, _di_g, BackupSpec(lambda x: x, _wall, _at_rest, dt=DT, steps=5), 2, 1)
    with pytest.raises(ValueError, match="safety must map"):
        BackupConditions(_di_f, _di_g, BackupSpec(_brake(0.1), lambda x: x[None], _at_rest, dt=DT, steps=5), 2, 1)
    cond = BackupConditions(_di_f, _di_g, bs, 2, 1)
    with pytest.raises(ValueError, match="x must have shape"):
        cond(np.zeros(3), np.zeros(1))
    with pytest.raises(ValueError, match="u_ref must have shape"):
        cond.batch(np.zeros((2, 2)), np.zeros((3, 1)))
    with pytest.raises(ValueError, match="backup_action"):
        SafetyFilter(_di_f, _di_g, [], [-1.0], [1.0], SafetyFilterConfig(infeasible_fallback="backup"))
    with pytest.raises(ValueError, match="infeasible_fallback"):
        SafetyFilterConfig(infeasible_fallback="brake")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least one barrier"):
        SafetyFilter(_di_f, _di_g, [], [-1.0], [1.0])
