"""Backup-set CBF conditions: known answers, sensitivities against finite differences, the filter hook, errors."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import UnicycleTask
from wrappers import (
    BackupConditions,
    BackupSpec,
    NonFiniteConditionError,
    ParameterBox,
    ParameterCase,
    SafetyFilter,
    SafetyFilterConfig,
    StepModel,
)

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
    bs = BackupSpec(pi_b, _wall, _at_rest, dt=DT, steps=steps, sample_every=every, alpha=alpha, tightening=0.0)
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
        ("tightening", -0.1),
        ("tightening", math.nan),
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
        "tightening": 0.0,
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


# --- the plant's own step (issue 23): a semi-implicit double integrator, on flat ground and on a hill ----------------
#
# p_dd = c p + a, |a| <= A, wall p <= 1, backup: full braking a = -A. The plant steps semi-implicitly (as Gymnasium's
# classic-control envs do): v+ = v + dt (c p + a), p+ = p + dt v+. c = 0 is the plain double integrator; c > 0 is a
# hill whose top (where full braking only just holds the mass, c p = A) is p* = A / c = 0.8 < 1: the form of the
# pendulum's linearisation about upright (theta_dd = 15 theta + 3 u), where the Pendulum-v1 example failed,
# in closed form. On flat ground the Euler model is conservative for this plant (the test below says exactly by
# how much), so the flat double integrator cannot show the Euler-model filter failing; the hill does.
HILL_DT, HILL_A, HILL_C, HILL_STEPS = 0.1, 3.2, 4.0, 40
HILL_TOP = HILL_A / HILL_C  # 0.8


def _hill_f(c: float) -> Callable[[torch.Tensor], torch.Tensor]:
    return lambda x: torch.stack((x[..., 1], c * x[..., 0]), -1)


def _hill_semi_step(c: float) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The plant's step as an env would write it: velocity first, then the position with the new velocity."""

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        v = x[..., 1] + HILL_DT * (c * x[..., 0] + u[..., 0])
        return torch.stack((x[..., 0] + HILL_DT * v, v), -1)

    return step


def _full_brake(x: torch.Tensor) -> torch.Tensor:
    return torch.full((*x.shape[:-1], 1), -HILL_A, dtype=x.dtype)


def _hill_backup_set(x: torch.Tensor) -> torch.Tensor:
    """On the near side of the top, at rest or moving away: invariant under full braking on both integrators."""
    return torch.stack((HILL_TOP - x[..., 0], -x[..., 1]), -1)


def _hill_certifier(model: StepModel, c: float = HILL_C, tightening: float = 0.0, **kw: object) -> BackupConditions:
    """Discrete conditions with ``gamma = 1`` (``h(F(x, u)) >= 0``: nothing but the next state's certificate)."""
    terminal = _hill_backup_set if c > 0 else (lambda x: -x[..., 1])
    spec = BackupSpec(
        _full_brake, _wall, terminal, dt=HILL_DT, steps=HILL_STEPS, model=model, conditions="discrete", gamma=1.0,
        tightening=tightening,
    )  # fmt: skip
    return BackupConditions(None, None, spec, 2, 1, [-HILL_A], [HILL_A], **kw)  # type: ignore[arg-type]


def _euler_brake(p: float, v: float, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed form of the explicit-Euler braking trajectory ``(p_k, v_k)``, ``k = 0 .. steps`` (see the test)."""
    k = np.arange(HILL_STEPS + 1, dtype=np.float64)
    dt, acc = HILL_DT, HILL_A
    if c == 0:
        return p + dt * (k * v - dt * acc * k * (k - 1) / 2), v - k * dt * acc
    s, y = math.sqrt(c), p - acc / c
    grow, fall = (v + s * y) * (1 + s * dt) ** k, (v - s * y) * (1 - s * dt) ** k
    return acc / c + (grow - fall) / (2 * s), (grow + fall) / 2


def _semi_brake(p: float, v: float, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed form of the semi-implicit braking trajectory ``(p_k, v_k)``, ``k = 0 .. steps`` (see the test)."""
    k = np.arange(HILL_STEPS + 1, dtype=np.float64)
    dt, acc = HILL_DT, HILL_A
    if c == 0:
        return p + dt * (k * v - dt * acc * k * (k + 1) / 2), v - k * dt * acc
    root = math.sqrt(c + c**2 * dt**2 / 4)
    r, q = root + c * dt / 2, root - c * dt / 2  # the stable and unstable slopes, r q = c
    lam = 1 + c * dt**2 / 2 + dt * root  # the unstable eigenvalue; the stable one is 1 / lam
    y = p - acc / c
    alpha, beta = (v + r * y) / (q + r), (q * y - v) / (q + r)
    return acc / c + alpha * lam**k + beta * lam**-k, alpha * q * lam**k - beta * r * lam**-k


def _certificate(traj: tuple[np.ndarray, np.ndarray], c: float) -> float:
    """``min(min_k (1 - p_k), backup set rows at K)``: what ``BackupConditions.lowest`` computes (tightening 0)."""
    p, v = traj
    rows = [float((1.0 - p).min()), float(-v[-1])]
    if c > 0:
        rows.append(float(HILL_TOP - p[-1]))
    return min(rows)


def test_euler_model_accepts_a_throttle_step_the_semi_implicit_plant_cannot_recover_from() -> None:
    """Known answer: at rest at ``p0 = 0.52`` on the hill, the Euler-model certifier accepts one step of full
    throttle; the plant-step certifier refuses it, and rightly: the plant then cannot stop before the wall.

    Hand solution (``y = p - p*``, full braking ``a = -A`` gives ``y_dd = c y``; ``s = sqrt(c) = 2``, ``dt = 0.1``):

    - Euler, ``y+ = y + dt v``, ``v+ = v + dt c y``: ``U = v + s y`` and ``W = v - s y`` are multiplied by
      ``1 + s dt`` and ``1 - s dt`` per step, so ``y_k = (U (1+s dt)^k - W (1-s dt)^k) / (2 s)``,
      ``v_k = (U (1+s dt)^k + W (1-s dt)^k) / 2``: the rollout turns back before the top iff ``U < 0``.
    - Semi-implicit, ``v+ = v + dt c y``, ``y+ = (1 + c dt^2) y + dt v``: the matrix has determinant 1 and
      eigenvalues ``lam^(+-1)``, ``lam = 1 + c dt^2/2 + dt sqrt(c + c^2 dt^2/4)``, eigenvectors ``(1, q)`` and
      ``(1, -r)`` with ``r, q = sqrt(c + c^2 dt^2/4) +- c dt/2`` (``r = 2.209975``); ``y_k = alpha lam^k +
      beta lam^-k``, ``alpha = (v + r y) / (q + r)``: it turns back iff ``v + r y < 0``. Since ``r > s`` the plant
      brakes *better* than the Euler model at the same state (Euler's certified set is inside the plant's).
    - What the Euler model gets wrong is the step itself: from rest at ``p0`` full throttle gives
      ``v1 = dt (c p0 + A)``, and the Euler model predicts ``p1 = p0`` while the plant is at
      ``p1 = p0 + dt v1``. Euler accepts iff ``v1 + s (p0 - p*) < 0``, i.e. ``p0 < (s p* - dt A) / (s + dt c)
      = 8/15 = 0.5333``. The plant's next state turns back iff ``v1 + r (p0 + dt v1 - p*) < 0``, i.e.
      ``p0 < (r (p* - A dt^2) - A dt) / (c dt + r (1 + c dt^2)) = 0.5104``.
    - At ``p0 = 0.52`` (between the two): ``v1 = 0.528``; the plant's ``alpha = 0.0064 > 0``: ``y_k`` grows like
      ``lam^k`` and the plant crosses the wall under full braking, hence under *any* admissible input (the
      semi-implicit map is monotone in ``(p, v, a)`` for ``c >= 0``, and ``a >= -A``).

    The certificates equal these closed forms (minimum over every step of ``1 - p_k`` and the backup set's rows
    ``p* - p_K``, ``-v_K``) to 1e-9.
    """
    euler = _hill_certifier(StepModel.integrate(_hill_f(HILL_C), _di_g, HILL_DT, "euler"))
    plant = _hill_certifier(StepModel.from_step(_hill_semi_step(HILL_C), HILL_DT))
    s, c, dt, acc = 2.0, HILL_C, HILL_DT, HILL_A
    r = math.sqrt(c + c**2 * dt**2 / 4) + c * dt / 2
    euler_edge = (s * HILL_TOP - dt * acc) / (s + dt * c)
    plant_edge = (r * (HILL_TOP - acc * dt**2) - acc * dt) / (c * dt + r * (1 + c * dt**2))
    assert euler_edge == pytest.approx(8 / 15, abs=1e-15) and plant_edge == pytest.approx(0.5104040, abs=1e-7)
    p0 = 0.52
    assert plant_edge < p0 < euler_edge
    x0, throttle = np.array([p0, 0.0]), np.array([acc])
    v1 = dt * (c * p0 + acc)
    euler_next, plant_next = np.array([p0, v1]), np.array([p0 + dt * v1, v1])
    np.testing.assert_allclose(euler.next_state(x0[None], throttle[None])[0], euler_next, rtol=0, atol=1e-15)
    np.testing.assert_allclose(plant.next_state(x0[None], throttle[None])[0], plant_next, rtol=0, atol=1e-15)
    # (a) The Euler model certifies where it believes the throttle leads; the plant's step leads elsewhere.
    euler_value = _certificate(_euler_brake(float(euler_next[0]), float(euler_next[1]), c), c)
    plant_value = _certificate(_semi_brake(float(plant_next[0]), float(plant_next[1]), c), c)
    assert euler_value == pytest.approx(0.277785464832, abs=1e-9) and plant_value < -30.0
    np.testing.assert_allclose(euler.lowest(euler_next[None]), [euler_value], rtol=0, atol=1e-9)
    np.testing.assert_allclose(plant.lowest(plant_next[None]), [plant_value], rtol=0, atol=1e-9)
    assert euler.accepts(x0, throttle) and not plant.accepts(x0, throttle)
    assert euler.certified(x0[None])[0] and plant.certified(x0[None])[0]  # the start itself is fine for both
    # The plant's next state is doomed: full braking crosses the wall, at the step the closed form says.
    p_k, _ = _semi_brake(float(plant_next[0]), float(plant_next[1]), c)
    crossing = int(np.argmax(p_k > 1.0))
    assert crossing > 0
    x = plant_next.copy()
    for _ in range(crossing):
        x = np.array([x[0] + dt * (x[1] + dt * (c * x[0] - acc)), x[1] + dt * (c * x[0] - acc)])
    assert x[0] > 1.0 and x[0] == pytest.approx(p_k[crossing], abs=1e-9)
    # The Euler model does not certify the plant's actual state either (its certified set is the smaller one):
    # its filter notices one step late, when braking no longer helps.
    assert not euler.certified(plant_next[None])[0]


@pytest.mark.parametrize("seed", [0, 1])
def test_certificates_equal_the_closed_forms_at_random_states(seed: int) -> None:
    """Known answer: both certifiers' ``lowest`` equals the closed-form braking trajectories of the test above (hill)
    and their ``c = 0`` limits ``p_k = p + dt (k v - dt A k (k -+ 1) / 2)`` (flat), at random states, to 1e-9."""
    rng = np.random.default_rng(seed)
    xs = np.c_[rng.uniform(-1.0, 0.8, 64), rng.uniform(-0.5, 2.0, 64)]
    for c in (0.0, HILL_C):
        euler = _hill_certifier(StepModel.integrate(_hill_f(c), _di_g, HILL_DT, "euler"), c)
        plant = _hill_certifier(StepModel.from_step(_hill_semi_step(c), HILL_DT), c)
        ref_e = [_certificate(_euler_brake(p, v, c), c) for p, v in xs]
        ref_s = [_certificate(_semi_brake(p, v, c), c) for p, v in xs]
        np.testing.assert_allclose(euler.lowest(xs), ref_e, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(plant.lowest(xs), ref_s, rtol=1e-12, atol=1e-9)
        # Euler's certified set is inside the plant's (the plant brakes better): see the docstring above.
        assert not np.any(euler.certified(xs) & ~plant.certified(xs))


def test_on_flat_ground_the_euler_model_is_conservative_by_exactly_dt_v() -> None:
    """Known answer, and why the flat double integrator is not the counterexample (the hill above is): with full
    braking the velocities agree (``v_k = v - k dt A`` on both), the Euler positions sum ``v_0 .. v_{k-1}`` and the
    semi-implicit ones ``v_1 .. v_k``, so the semi-implicit stopping point is closer by exactly ``dt v``: its
    certificate is the Euler one ``+ dt v`` (``v >= 0``, the wall binding). And one step of any input ``a`` from
    ``(p, v)``: the plant lands ``dt^2 a`` ahead of the Euler prediction, but from there stops ``dt v+ = dt (v + dt
    a)`` shorter, so the plant's certificate of where it goes is the Euler model's certificate of where it believes it
    goes ``+ dt v`` (while ``v+ > 0``): never lower for ``v >= 0``; the Euler-model filter cannot be led past the
    wall that way (only by at most ``dt |v| < dt^2 A`` from ``-dt A < v < 0``)."""
    euler = _hill_certifier(StepModel.integrate(_hill_f(0.0), _di_g, HILL_DT, "euler"), 0.0)
    plant = _hill_certifier(StepModel.from_step(_hill_semi_step(0.0), HILL_DT), 0.0)
    rng = np.random.default_rng(7)
    xs = np.c_[rng.uniform(-0.5, 0.5, 32), rng.uniform(0.2, 1.5, 32)]  # v+ = v + dt a > 0 for |a| <= 1
    np.testing.assert_allclose(plant.lowest(xs) - euler.lowest(xs), HILL_DT * xs[:, 1], rtol=0, atol=1e-12)
    us = rng.uniform(-1.0, 1.0, (32, 1))
    e_next, p_next = euler.next_state(xs, us), plant.next_state(xs, us)
    np.testing.assert_allclose(p_next[:, 0] - e_next[:, 0], HILL_DT**2 * us[:, 0], rtol=0, atol=1e-14)
    np.testing.assert_allclose(plant.lowest(p_next) - euler.lowest(e_next), HILL_DT * xs[:, 1], rtol=0, atol=1e-12)


def _hill_closed_loop(flt: SafetyFilter, x0: np.ndarray, steps: int) -> np.ndarray:
    """The semi-implicit plant (numpy, written out) under ``flt``, full throttle as the nominal: states ``(T+1, 2)``."""
    xs = [np.asarray(x0, dtype=np.float64)]
    for _ in range(steps):
        p, v = xs[-1]
        u, _ = flt.filter(xs[-1], np.array([HILL_A]))
        v = v + HILL_DT * (HILL_C * p + u[0])
        xs.append(np.array([p + HILL_DT * v, v]))
        if xs[-1][0] > 1.0:
            break
    return np.array(xs)


HILL_STARTS = [(p, v) for p in np.linspace(-1.0, HILL_TOP, 5) for v in np.linspace(0.0, 2.0, 5)]


def test_closed_loop_euler_model_filter_crosses_the_wall_plant_step_filter_never_does() -> None:
    """Closed loop on the semi-implicit hill plant, full throttle at the wall as the nominal, from every start of a
    5 x 5 grid that the Euler model certifies (and so does the plant's step: its certified set is the larger):

    - the filter on the plant's own step never crosses the wall in 400 steps (40 s), and every state it visits
      stays certified (the induction of ``wrappers.cbf.backup`` on the plant), ending at the top ``p* = 0.8``;
    - the filter on the Euler model of the same ``f, g`` crosses it from most starts within 60 steps (the mechanism
      of the test above: it accepts a throttle step whose true next state cannot be saved).

    Both with ``tightening = 1e-9``, for rounding: the loop converges to the top, an unstable equilibrium on the
    certified set's boundary, where with ``tightening = 0`` the last bit of the QP's boundary input is amplified
    ``~lam^40 = 3e3`` times along the rollout; once a rounding error leaves the state just beyond the top, no input
    saves it (with ``tightening = 0`` here most starts cross after ~300 steps even on the plant's own step).
    """
    euler = _hill_certifier(StepModel.integrate(_hill_f(HILL_C), _di_g, HILL_DT, "euler"), tightening=1e-9)
    plant = _hill_certifier(StepModel.from_step(_hill_semi_step(HILL_C), HILL_DT), tightening=1e-9)
    bounds = ([-HILL_A], [HILL_A])
    # The Euler model's filter without blends (the backup action itself): with SafetyFilterConfig.backup_blend its
    # smoother inputs happen not to cross from these starts, but only the plant's own step certifies the plant.
    euler_filter = SafetyFilter(None, None, [], *bounds, conditions=euler, config=SafetyFilterConfig(backup_blend=()))
    plant_filter = SafetyFilter(None, None, [], *bounds, conditions=plant)
    assert euler_filter.verifies and plant_filter.verifies
    starts = np.array(HILL_STARTS)
    certified = euler.certified(starts)
    assert certified.sum() >= 15 and plant.certified(starts[certified]).all()
    crossed = near_top = 0
    for x0 in starts[certified]:
        traj = _hill_closed_loop(plant_filter, x0, 400)
        assert traj.shape[0] == 401 and traj[:, 0].max() <= HILL_TOP, (x0, traj[:, 0].max())
        near_top += bool(traj[-1, 0] > HILL_TOP - 1e-3)  # not over-cautious: the throttle takes it to the top
        # lowest >= -tightening / 10: certified with the tightening up to rounding, so certified without it.
        assert plant.lowest(traj).min() >= -1e-10, x0
        crossed += bool(_hill_closed_loop(euler_filter, x0, 60)[:, 0].max() > 1.0)
    assert crossed >= certified.sum() // 2, (crossed, certified.sum())  # 13 of 17 here
    assert near_top >= certified.sum() - 1  # all but the start at the foot (-1, 0), which the hill holds back


def test_compiled_plant_step_filter_holds_with_the_default_tightening() -> None:
    """The documented guarantee with the defaults (the spec's default ``tightening``, compiled backend): on the plant
    whose step the filter was given, the closed loop never crosses the wall (400 steps, full throttle, 6 certified
    starts). With ``tightening = 0`` it did: the compiled step (SymPy rearranges it) differs from the plant's in the
    last bit at 45 % of (x, u), and at the hill's top, an unstable point on the certified set's edge, that ulp is never
    recovered (15 of 17 starts crossed)."""
    default = BackupSpec.__dataclass_fields__["tightening"].default
    assert 0 < default <= 1e-6  # type: ignore[operator]
    plant = _hill_certifier(StepModel.from_step(_hill_semi_step(HILL_C), HILL_DT), tightening=default)  # type: ignore[arg-type]
    assert plant.backend == "compiled"
    flt = SafetyFilter(None, None, [], [-HILL_A], [HILL_A], conditions=plant)
    starts = np.array(HILL_STARTS)
    crossed = [
        x0.tolist() for x0 in starts[plant.certified(starts)][1:7] if _hill_closed_loop(flt, x0, 400)[:, 0].max() > 1
    ]
    assert not crossed, crossed


# --- a parameter box: the certificate at the box's vertices against dense sampling of the box -------------------------
# p_dd = c p + a / m (a hill of unknown steepness c, a mass of unknown m), full braking a = -A: the deceleration
# A / m - c p is weakest for the heaviest mass and, beyond p = 0, the steepest hill, but *strongest* for the steepest
# hill at p < 0 (the hill pulls the mass back there): the worst case over the box is not a vertex by construction
# everywhere, which is what dense sampling checks. The backup set moves with the parameters (the top A / (m c)).
BOX = ParameterBox({"m": 0.8, "c": 2.0}, {"m": 1.25, "c": 4.0})


def _mass_hill_model(m: float, c: float) -> StepModel:
    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        v = x[..., 1] + HILL_DT * (c * x[..., 0] + u[..., 0] / m)
        return torch.stack((x[..., 0] + HILL_DT * v, v), -1)

    return StepModel.from_step(step, HILL_DT)


def _mass_hill_terminal(m: float, c: float) -> Callable[[torch.Tensor], torch.Tensor]:
    top = HILL_A / (m * c)
    return lambda x: torch.stack((top - x[..., 0], -x[..., 1]), -1)


def _mass_hill_case(point: Mapping[str, float]) -> ParameterCase:
    return ParameterCase(_mass_hill_model(point["m"], point["c"]), _mass_hill_terminal(point["m"], point["c"]))


def _mass_hill_certifier(m: float, c: float, box: ParameterBox | None = None, **kw: object) -> BackupConditions:
    spec = BackupSpec(
        _full_brake, _wall, _mass_hill_terminal(m, c), dt=HILL_DT, steps=HILL_STEPS, model=_mass_hill_model(m, c),
        conditions="discrete", gamma=1.0, parameters=box, at_parameters=None if box is None else _mass_hill_case,
    )  # fmt: skip
    return BackupConditions(None, None, spec, 2, 1, [-HILL_A], [HILL_A], **kw)  # type: ignore[arg-type]


def _dense_parameters(seed: int = 0) -> list[tuple[float, float]]:
    """40 uniform points of the box and its 5 x 5 grid (ends included): 65 parameters."""
    rng = np.random.default_rng(seed)
    (m_lo, c_lo), (m_hi, c_hi) = BOX.low.values(), BOX.high.values()
    uniform = zip(rng.uniform(m_lo, m_hi, 40), rng.uniform(c_lo, c_hi, 40), strict=True)
    grid = [(m, c) for m in np.linspace(m_lo, m_hi, 5) for c in np.linspace(c_lo, c_hi, 5)]
    return [(float(m), float(c)) for m, c in [*uniform, *grid]]


def test_parameter_box_certificate_holds_at_every_densely_sampled_parameter() -> None:
    """The box certifier (one rollout per vertex, each with its own model and backup set) against single-point
    certifiers at 65 parameters sampled densely in the box (40 uniform + a 5 x 5 grid):

    - known answer: the box's certificate is the minimum of its four vertex certificates (its definition);
    - every state the box certifies is certified at every sampled parameter (no counterexample between vertices);
    - every input the box accepts at such a state leads, on the plant of every sampled parameter, to a state that
      parameter's certifier certifies (the induction of ``wrappers.cbf.backup`` holds for each true parameter);
    - it is not vacuous: it certifies a good part of the states, and fewer than the nominal parameter's certifier.
    """
    box = _mass_hill_certifier(1.0, 3.0, BOX)
    assert box.points == BOX.points() and len(box.rollouts) == 4 and box.m == 4 * (HILL_STEPS + 2)
    rng = np.random.default_rng(11)
    xs = np.c_[rng.uniform(-1.5, 1.0, 1200), rng.uniform(-1.0, 3.0, 1200)]
    low = box.lowest(xs)
    vertices = [_mass_hill_certifier(p["m"], p["c"], backend="torch") for p in BOX.points()]
    np.testing.assert_allclose(low, np.min([v.lowest(xs) for v in vertices], axis=0), rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        np.testing.assert_allclose(box.lowest_torch(torch.as_tensor(xs)).numpy(), low, rtol=1e-12, atol=1e-12)
    certified = low >= 0
    nominal = _mass_hill_certifier(1.0, 3.0, backend="torch").certified(xs)
    assert 0.25 * xs.shape[0] < certified.sum() < nominal.sum() and not np.any(certified & ~nominal)
    x_ok = xs[certified]
    u_ok = rng.uniform(-HILL_A, HILL_A, (x_ok.shape[0], 1))
    accepted = box.batch_accepts(x_ok, u_ok)
    assert 0 < accepted.sum() < accepted.size
    for m, c in _dense_parameters():
        single = _mass_hill_certifier(m, c, backend="torch")
        misses = x_ok[~single.certified(x_ok)]
        assert misses.size == 0, f"box-certified states not certified at m={m}, c={c}: {misses[:5].tolist()}"
        refused = ~single.batch_accepts(x_ok[accepted], u_ok[accepted])
        assert not refused.any(), f"box-accepted inputs refused at m={m}, c={c}: {x_ok[accepted][refused][:5]}"


def test_parameter_box_errors_name_the_point() -> None:
    """A parameter point whose model or backup set is bad is named in the error."""

    def bad_model(point: Mapping[str, float]) -> ParameterCase:
        if point["m"] > 1.0:
            return ParameterCase(StepModel.from_step(lambda x, u: x[..., :1], HILL_DT))
        return _mass_hill_case(point)

    spec = BackupSpec(
        _full_brake, _wall, _hill_backup_set, dt=HILL_DT, steps=5, model=_mass_hill_model(1.0, 3.0),
        parameters=BOX, at_parameters=bad_model,
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"the model at \{'m': 1.25, 'c': 2.0\}: step must map"):
        BackupConditions(None, None, spec, 2, 1)

    def other_rows(point: Mapping[str, float]) -> ParameterCase:
        return ParameterCase(_mass_hill_model(point["m"], point["c"]), lambda x: -x[..., 1])

    spec = BackupSpec(
        _full_brake, _wall, _hill_backup_set, dt=HILL_DT, steps=5, model=_mass_hill_model(1.0, 3.0),
        parameters=BOX, at_parameters=other_rows,
    )  # fmt: skip
    with pytest.raises(ValueError, match="every parameter point's terminal must have the spec's rows"):
        BackupConditions(None, None, spec, 2, 1)


# --- discrete-time conditions -----------------------------------------------------------------------------------------
def _linear_spec(gamma: float = 0.3, **kw: Any) -> tuple[BackupSpec, np.ndarray, np.ndarray, np.ndarray]:
    """A linear plant (RK4 of ``x_dot = A x + B u``: linear in ``(x, u)``), a linear backup ``u = K x``, affine
    constraints and backup set: every implicit barrier ``h_j(x) = l(x_{k_j}) - tightening`` is affine in ``x``, so
    ``h_j(F(x, u))`` is affine in ``u``. Returns the spec and ``A``, ``B``, ``K``."""
    rng = np.random.default_rng(21)
    a_mat = 0.5 * rng.standard_normal((3, 3))
    b_mat = rng.standard_normal((3, 2))
    k_mat = -0.3 * rng.standard_normal((2, 3))
    at, bt, kt = (torch.as_tensor(m) for m in (a_mat, b_mat, k_mat))

    def times(mat: torch.Tensor) -> Callable[[torch.Tensor], torch.Tensor]:
        # mat @ x written out: the C translation traces an unbatched state, and a 1-D matmul is not taken.
        return lambda x: (x.unsqueeze(-2) * mat).sum(-1)

    model = StepModel.integrate(times(at), lambda x: bt.expand(*x.shape[:-1], 3, 2), 0.1, "rk4")
    c1, c2 = torch.tensor([1.0, -0.5, 0.2], dtype=torch.float64), torch.tensor([0.3, 0.8, -1.0], dtype=torch.float64)
    spec = BackupSpec(
        times(kt),
        lambda x: torch.stack((1.0 - (x * c1).sum(-1), 2.0 + (x * c2).sum(-1)), -1),
        lambda x: 0.5 - x[..., 0] - 0.1 * x[..., 2],
        dt=0.1, steps=12, sample_every=3, tightening=0.05, model=model, conditions="discrete", gamma=gamma, **kw,
    )  # fmt: skip
    return spec, a_mat, b_mat, k_mat


def test_discrete_conditions_are_exact_when_h_of_F_is_affine_in_u() -> None:
    """Known answer: with ``h_j o F`` affine in ``u`` the linearised discrete condition is the condition itself:
    ``a + b u = h_j(F(x, u)) - (1 - gamma) h_j(x)`` for every ``u``, not only at the linearisation point ``u_ref``.
    The reference rolls the linear closed loop out in numpy, with the model's own ``F`` as a matrix ``[Phi Gamma]``
    (read off the step's columns)."""
    gamma = 0.3
    spec, _, _, k_mat = _linear_spec(gamma)
    cond = BackupConditions(None, None, spec, 3, 2)
    assert cond.form == "discrete" and cond.names[:2] == ("l0@k3", "l1@k3") and cond.m == 4 * 2 + 1
    assert spec.model is not None
    with torch.no_grad():
        phi = spec.model.step(torch.eye(3, dtype=torch.float64), torch.zeros(3, 2, dtype=torch.float64)).numpy().T
        gam = spec.model.step(torch.zeros(2, 3, dtype=torch.float64), torch.eye(2, dtype=torch.float64)).numpy().T
    closed = phi + gam @ k_mat
    c1, c2 = np.array([1.0, -0.5, 0.2]), np.array([0.3, 0.8, -1.0])

    def barriers(x: np.ndarray) -> np.ndarray:
        out, xk = [], x
        for k in range(1, spec.steps + 1):
            xk = xk @ closed.T
            if k % spec.sample_every == 0:
                out += [1.0 - xk @ c1, 2.0 + xk @ c2]
        out.append(0.5 - xk[:, 0] - 0.1 * xk[:, 2])
        return np.stack(out, -1) - spec.tightening

    rng = np.random.default_rng(22)
    xs, u_ref = rng.standard_normal((32, 3)), rng.standard_normal((32, 2))
    h, a, b = cond.batch(xs, u_ref)
    np.testing.assert_allclose(h, barriers(xs), rtol=0, atol=1e-9)
    for _ in range(4):
        u = 3.0 * rng.standard_normal((32, 2))
        exact = barriers(xs @ phi.T + u @ gam.T) - (1.0 - gamma) * barriers(xs)
        np.testing.assert_allclose(a + np.einsum("bmj,bj->bm", b, u), exact, rtol=0, atol=1e-9)


def _pendulum_discrete(backend: str, **kw: Any) -> BackupConditions:
    """Gymnasium's pendulum stepped as it steps (semi-implicit, speed clipped), a saturated PD, an ellipse."""

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        thd = torch.clamp(x[..., 1] + 0.05 * (15.0 * torch.sin(x[..., 0]) + 3.0 * u[..., 0]), -8.0, 8.0)
        return torch.stack((x[..., 0] + 0.05 * thd, thd), -1)

    spec = BackupSpec(
        lambda x: 2.0 * torch.tanh((-20.0 * x[..., 0:1] - 5.0 * x[..., 1:2]) / 2.0),
        lambda x: torch.stack((0.6 - x[..., 0], 0.6 + x[..., 0]), -1),
        lambda x: 0.01 - (x[..., 0] ** 2 + 0.1 * x[..., 1] ** 2),
        dt=0.05, steps=30, sample_every=2, model=StepModel.from_step(step, 0.05), gamma=0.5, **kw,
    )  # fmt: skip
    return BackupConditions(None, None, spec, 2, 1, [-2.0], [2.0], backend=backend)  # type: ignore[arg-type]


def test_discrete_conditions_are_exact_at_the_linearisation_point_and_second_order_off_it() -> None:
    """Known answer on a non-affine ``h o F`` (the pendulum's own step, ``sin`` and a clip): at ``u = u_ref`` the
    linearised condition is exact, ``a + b u_ref = h_j(F(x, u_ref)) - (1 - gamma) h_j(x)``; at ``u_ref + d`` it is
    off by ``O(d^2)`` (halving ``d`` quarters the error). The exact values are the eager rollout's barriers at
    ``F(x, u)`` (``BackupRollout.barriers``)."""
    cond = _pendulum_discrete("auto")
    rollout = cond.rollouts[0]
    rng = np.random.default_rng(23)
    xs = np.c_[rng.uniform(-0.3, 0.3, 16), rng.uniform(-1.0, 1.0, 16)]
    u_ref = rng.uniform(-1.0, 1.0, (16, 1))
    _, a, b = cond.batch(xs, u_ref)

    def exact(u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            nxt = rollout.model.step(torch.as_tensor(xs), torch.as_tensor(u))
            return (rollout.barriers(nxt) - 0.5 * rollout.barriers(torch.as_tensor(xs))).numpy()

    np.testing.assert_allclose(a + b[..., 0] * u_ref, exact(u_ref), rtol=0, atol=1e-9)
    errors = [np.abs(a + b[..., 0] * (u_ref + d) - exact(u_ref + d)).max() for d in (0.2, 0.1)]
    assert errors[0] > 1e-6 and 3.0 < errors[0] / errors[1] < 5.0, errors


@pytest.mark.parametrize("system", ["linear", "pendulum", "pendulum step_error"])
def test_discrete_conditions_compiled_equal_eager(system: str) -> None:
    """The generated C of the discrete form (conditions, certificate, verification; with a ``step_error``
    tightening) equals eager torch autograd (``backend="torch"``) at random states and inputs, to 1e-9."""
    rng = np.random.default_rng(24)
    if system == "linear":
        spec = _linear_spec()[0]
        conds = [BackupConditions(None, None, spec, 3, 2, backend=b) for b in ("auto", "torch")]
        xs, us = rng.standard_normal((24, 3)), rng.standard_normal((24, 2))
    else:
        kw = {"step_error": [2e-3, 1e-3]} if system == "pendulum step_error" else {}
        conds = [_pendulum_discrete(b, **kw) for b in ("auto", "torch")]
        xs, us = np.c_[rng.uniform(-0.5, 0.5, 24), rng.uniform(-3.0, 3.0, 24)], rng.uniform(-2.0, 2.0, (24, 1))
    compiled, eager = conds
    assert compiled.backend == "compiled" and eager.backend == "torch" and compiled.form == "discrete"
    for got, ref in zip(compiled.batch(xs, us), eager.batch(xs, us), strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(compiled.lowest(xs), eager.lowest(xs), rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(compiled.batch_accepts(xs, us), eager.batch_accepts(xs, us))
    single = [c(xs[0], us[0]) for c in conds]
    for got, ref in zip(*single, strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)


# --- bad steps: named errors, and never NaN into the control loop -----------------------------------------------------
def _di_step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    v = x[..., 1] + HILL_DT * u[..., 0]
    return torch.stack((x[..., 0] + HILL_DT * v, v), -1)


def _di_step_spec(step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], **kw: Any) -> BackupSpec:
    return BackupSpec(
        _brake(0.2), _wall, _at_rest, dt=HILL_DT, steps=20, model=StepModel.from_step(step, HILL_DT), **kw
    )


def test_sequential_mode_with_backup_conditions_is_refused_for_a_user_system() -> None:
    """``mode="sequential"`` prioritises conditions one by one; a backup certificate is one trajectory: refused."""
    cond = BackupConditions(None, None, _di_step_spec(_di_step), 2, 1, [-1.0], [1.0])
    with pytest.raises(ValueError, match=r"mode='sequential' cannot be used with backup conditions"):
        SafetyFilter(None, None, [], [-1.0], [1.0], SafetyFilterConfig(mode="sequential"), conditions=cond)
    assert SafetyFilter(None, None, [], [-1.0], [1.0], SafetyFilterConfig(mode="joint"), conditions=cond).verifies


def test_a_bad_step_is_named_when_the_certifier_is_built() -> None:
    with pytest.raises(ValueError, match=r"the model: step must map a batch \(1, 2\) to \(1, 2\), got \(1, 1\)"):
        BackupConditions(None, None, _di_step_spec(lambda x, u: x[..., :1]), 2, 1)
    with pytest.raises(ValueError, match="the model: step returned a non-finite value at the zero state"):
        BackupConditions(None, None, _di_step_spec(lambda x, u: _di_step(x, u) / x[..., :1]), 2, 1)
    with pytest.raises(ValueError, match=r"step_error must have 2 entries \(one per state\), got 3"):
        BackupConditions(None, None, _di_step_spec(_di_step, step_error=[1e-3, 1e-3, 0.0]), 2, 1)
    with pytest.raises(ValueError, match="a BackupSpec without a model needs f and g"):
        BackupConditions(None, None, BackupSpec(_brake(0.2), _wall, _at_rest, dt=HILL_DT, steps=5), 2, 1)


@pytest.mark.parametrize("backend", ["auto", "torch"])
@pytest.mark.parametrize("where", ["state", "input"])
def test_a_step_that_is_nan_somewhere_never_puts_nan_into_the_control_loop(backend: str, where: str) -> None:
    """A plant step that is NaN only in part of the space (a small force ``-0.05 (sqrt(0.5 - p) - sqrt(0.5))``, NaN
    beyond ``p = 0.5``; or the same in ``u - 0.4``, NaN for inputs ``u > 0.9``), finite at the zero state so it is
    accepted: where the backup rollout or the nominal's next state meets the NaN, the certificate is ``-inf`` (not
    NaN), the conditions are marked infeasible and the filter applies the (finite) backup action, flagged
    (``status="nonfinite_condition"``, a ``RuntimeWarning``); elsewhere it filters as usual."""

    def nan_beyond(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        cut = x[..., 0] if where == "state" else u[..., 0] - 0.4
        force = -0.05 * (torch.sqrt(0.5 - cut) - math.sqrt(0.5))
        v = x[..., 1] + HILL_DT * (u[..., 0] + force)
        return torch.stack((x[..., 0] + HILL_DT * v, v), -1)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # sqrt of a negative number at some probe states
        cond = BackupConditions(None, None, _di_step_spec(nan_beyond), 2, 1, [-1.0], [1.0], backend=backend)  # type: ignore[arg-type]
    flt = SafetyFilter(None, None, [], [-1.0], [1.0], conditions=cond)
    if where == "state":
        bad, nominal = np.array([0.2, 1.0]), np.array([0.5])  # its backup rollout passes p = 0.5
        assert cond.lowest(bad[None])[0] == -np.inf
    else:
        bad, nominal = np.array([-2.0, 0.3]), np.array([1.0])  # certified, but the nominal's next state is NaN
        assert cond.certified(bad[None])[0] and not cond.accepts(bad, nominal)
    with pytest.warns(RuntimeWarning, match=r"no answer at state .* not finite, applied 'backup'"):
        u, res = flt.filter(bad, nominal)
    assert np.all(np.isfinite(u)) and -1.0 <= u[0] <= 1.0
    assert (res.fallback, res.status, res.infeasible) == ("backup", "nonfinite_condition", True)
    assert not np.isnan(res.barrier_values).any()  # -inf: marked infeasible (the report's condition_values are NaN)
    np.testing.assert_allclose(u, cond.backup_action(bad), rtol=0, atol=0)
    good = np.array([-2.0, 0.3])  # away from the NaN the nominal passes untouched
    assert cond.lowest(good[None])[0] > 0
    u_good, res_good = flt.filter(good, np.array([0.5]))
    assert res_good.fallback == "none" and u_good[0] == 0.5
