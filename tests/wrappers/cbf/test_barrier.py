"""The autograd HOCBF construction against the paper's closed forms, and its compiled path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safe_nav_envs.tasks import QuadrotorRoomTask, UnicycleTask
from wrappers import Barrier, BarrierConditions, affine_condition, affine_conditions, psi_sequence

N_STATES = 200


def _unicycle_states(rng: np.random.Generator, n: int) -> torch.Tensor:
    return torch.as_tensor(np.c_[rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(-math.pi, math.pi, n)])


def _quad_states(rng: np.random.Generator, n: int) -> torch.Tensor:
    return torch.as_tensor(
        np.c_[
            rng.uniform(-0.9, 0.9, n),
            rng.uniform(0.1, 1.9, n),
            rng.uniform(-math.pi, math.pi, n),
            rng.uniform(-3, 3, (n, 2)),
            rng.uniform(-5, 5, n),
        ]
    )


def test_unicycle_psi1_is_eq9() -> None:
    """psi_1 = b_dot + alpha_1 b is the paper's eq. 9 (here with a non-trivial obstacle centre and gains)."""
    task = UnicycleTask(obstacle_center=(0.3, -0.2), speed=1.3, barrier_alpha=(2.5, 4.0))
    x = _unicycle_states(np.random.default_rng(0), N_STATES)
    (barrier,) = task.barriers()
    psi0, psi1 = psi_sequence(barrier, task.f, x)
    px, py, th = x[:, 0] - 0.3, x[:, 1] + 0.2, x[:, 2]
    v, a1, r = 1.3, 2.5, task.obstacle_radius
    eq9 = 2 * px * v * torch.cos(th) + 2 * py * v * torch.sin(th) + a1 * (px**2 + py**2 - r**2)
    torch.testing.assert_close(psi1.detach(), eq9, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(psi0.detach(), px**2 + py**2 - r**2, rtol=1e-12, atol=1e-12)


def test_unicycle_condition_closed_form() -> None:
    """L_f psi_1 + L_g psi_1 u + alpha_2 psi_1, derived by hand from eq. 9."""
    task = UnicycleTask(barrier_alpha=(3.0, 5.0))
    x = _unicycle_states(np.random.default_rng(1), N_STATES)
    a, b = affine_condition(task.barriers()[0], task.f, task.g, x)
    px, py, th, v, a1, a2, r = x[:, 0], x[:, 1], x[:, 2], 1.0, 3.0, 5.0, 0.2
    psi1 = 2 * px * v * torch.cos(th) + 2 * py * v * torch.sin(th) + a1 * (px**2 + py**2 - r**2)
    lf = 2 * v**2 + a1 * (2 * px * v * torch.cos(th) + 2 * py * v * torch.sin(th))
    lg = -2 * px * v * torch.sin(th) + 2 * py * v * torch.cos(th)
    torch.testing.assert_close(a, lf + a2 * psi1, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(b[:, 0], lg, rtol=1e-12, atol=1e-12)


def _eq10(x: torch.Tensor, F: torch.Tensor, a: float, g: float = 9.81) -> torch.Tensor:
    """The paper's eq. 10, its two sign slips corrected (m = 1); one column per wall (ceiling, floor, right, left)."""
    px, pz, t, vx, vz, w = x.unbind(-1)
    c, s = torch.cos(t), torch.sin(t)
    return torch.stack(
        (
            -F * w * c + 3 * a * (g - F * s) - 3 * a**2 * vz + a**3 * (1.9 - pz),
            F * w * c + 3 * a * (F * s - g) + 3 * a**2 * vz + a**3 * (pz - 0.1),
            F * w * s - 3 * a * F * c - 3 * a**2 * vx + a**3 * (0.9 - px),
            -F * w * s + 3 * a * F * c + 3 * a**2 * vx + a**3 * (0.9 + px),
        ),
        dim=-1,
    )


@pytest.mark.parametrize("alpha", [3.0, 1.7])
def test_quadrotor_paper_conditions_are_corrected_eq10(alpha: float) -> None:
    task = QuadrotorRoomTask(barrier_form="paper", barrier_alpha=alpha)
    rng = np.random.default_rng(2)
    x = _quad_states(rng, N_STATES)
    u = torch.as_tensor(np.c_[rng.uniform(0, 19.62, N_STATES), rng.uniform(-1, 1, N_STATES)])
    h, a, b = affine_conditions(task.barriers(), task.f, task.g, x, u)
    got = a + (b @ u.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(got, _eq10(x, u[:, 0], alpha), rtol=1e-10, atol=1e-9)
    # Affine in F and free of M, as the paper says.
    assert torch.all(b[..., 1] == 0)
    torch.testing.assert_close(a, _eq10(x, torch.zeros(N_STATES, dtype=torch.float64), alpha), rtol=1e-10, atol=1e-9)
    torch.testing.assert_close(h, task.constraints(x))


def test_printed_eq10_differs_from_the_corrected_form() -> None:
    """The oracle must be able to fail: the printed ceiling (and left wall) sign slips do not match."""
    task = QuadrotorRoomTask(barrier_form="paper")
    rng = np.random.default_rng(3)
    x = _quad_states(rng, 50)
    F = torch.as_tensor(rng.uniform(0, 19.62, 50))
    _, a, b = affine_conditions(task.barriers(), task.f, task.g, x, torch.stack((F, 0 * F), -1))
    _, pz, t, _, vz, w = x.unbind(-1)
    printed_ceiling = -F * w * torch.cos(t) - 9 * (9.81 - F * torch.sin(t)) - 27 * vz + 27 * (1.9 - pz)
    assert not torch.allclose(a[:, 0] + b[:, 0, 0] * F, printed_ceiling)


def test_quadrotor_exact_conditions_closed_form() -> None:
    """Exact HOCBF, relative degree 2 in F: e.g. floor psi_2 = F sin(t) - g + 2 a vz + a^2 (z - 0.1)."""
    alpha = 3.0
    task = QuadrotorRoomTask(barrier_form="exact", barrier_alpha=alpha)
    x = _quad_states(np.random.default_rng(4), N_STATES)
    _, a, b = affine_conditions(task.barriers(), task.f, task.g, x)
    px, pz, t, vx, vz, _ = x.unbind(-1)
    g, aa = 9.81, alpha
    want_a = torch.stack(
        (
            g - 2 * aa * vz + aa**2 * (1.9 - pz),
            -g + 2 * aa * vz + aa**2 * (pz - 0.1),
            -2 * aa * vx + aa**2 * (0.9 - px),
            2 * aa * vx + aa**2 * (0.9 + px),
        ),
        -1,
    )
    want_b = torch.stack((-torch.sin(t), torch.sin(t), -torch.cos(t), torch.cos(t)), -1)
    torch.testing.assert_close(a, want_a, rtol=1e-12, atol=1e-10)
    torch.testing.assert_close(b[..., 0], want_b, rtol=1e-12, atol=1e-12)


def _elementary_symmetric(alphas: tuple[float, ...]) -> list[float]:
    """``e_0 .. e_n`` of the gains: ``prod_i (D + a_i) = sum_j e_{n-j} D^j``."""
    e = [1.0]
    for a in alphas:
        e = [1.0] + [e[k] + a * e[k - 1] for k in range(1, len(e))] + [a * e[-1]]
    return e


def test_quadrotor_torque_aware_form_is_the_exact_walls_plus_degree_4_torque_rows() -> None:
    task = QuadrotorRoomTask(barrier_form="torque_aware")
    barriers = task.barriers()
    walls = ("ceiling", "floor", "right", "left")
    assert [b.name for b in barriers] == [*walls, *(f"{w}_torque" for w in walls)]
    assert [b.relative_degree for b in barriers] == [2] * 4 + [4] * 4
    assert [b.frozen_input for b in barriers] == [False] * 4 + [True] * 4
    assert all(b.alphas == (3.0,) * b.relative_degree for b in barriers)  # the default: 3.0 at every order
    # A 4-tuple: the torque rows take all four, the walls the first two; other lengths are refused.
    gains = (1.5, 2.0, 4.0, 6.0)
    mixed = QuadrotorRoomTask(barrier_form="torque_aware", barrier_alpha=gains).barriers()
    assert [b.alphas for b in mixed] == [gains[:2]] * 4 + [gains] * 4
    for bad in ((3.0, 3.0), (1.0, 2.0, 3.0)):
        with pytest.raises(ValueError, match=r"torque_aware.*one class-K gain or four"):
            QuadrotorRoomTask(barrier_form="torque_aware", barrier_alpha=bad)
    # Its walls are exactly the "exact" form's, with the same gains.
    exact = QuadrotorRoomTask(barrier_form="exact", barrier_alpha=gains[:2])
    x = _quad_states(np.random.default_rng(7), 50)
    got = affine_conditions(mixed[:4], task.f, task.g, x)
    want = affine_conditions(exact.barriers(), task.f, task.g, x)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=0, atol=0)


@pytest.mark.parametrize("gains", [(3.0, 3.0, 3.0, 3.0), (1.5, 2.0, 4.0, 6.0)])
def test_quadrotor_torque_rows_closed_form(gains: tuple[float, float, float, float]) -> None:
    """psi_4 = (D + a4)(D + a3)(D + a2)(D + a1) b with the input held, linearised in (F, M) at the nominal.

    With ``u = (F, M)`` held, the wall distance's derivatives are (floor, ``b = z - 0.1``):
    ``vz``, ``F s - g``, ``F c w``, ``-F s w^2 - F c M / J``; (left, ``b = x + 0.9``): ``vx``, ``F c``,
    ``-F s w``, ``-F c w^2 + F s M / J``; ceiling and right are their negatives. So
    ``psi_4 = alpha + beta F + gamma F M`` and the linearised condition at ``(F0, M0)`` is
    ``a = alpha - gamma F0 M0``, ``b = (beta + gamma M0, gamma F0)``. Also: a torque row's ``psi_1`` and
    ``psi_2`` (at the held input) are its wall's ``"exact"`` ``psi_1`` and condition, by the shared first gains.
    """
    task = QuadrotorRoomTask(barrier_form="torque_aware", barrier_alpha=gains)
    rng = np.random.default_rng(8)
    x = _quad_states(rng, N_STATES)
    u = torch.as_tensor(np.c_[rng.uniform(0, 19.62, N_STATES), rng.uniform(-1, 1, N_STATES)])
    barriers = task.barriers()
    h, a, b = affine_conditions(barriers[4:], task.f, task.g, x, u)
    px, pz, t, vx, vz, w = x.unbind(-1)
    s, c, J, grav = torch.sin(t), torch.cos(t), 0.1, 9.81
    _, e1, e2, e3, e4 = _elementary_symmetric(gains)
    rows = []
    for sign, dist in ((-1.0, 1.9 - pz), (1.0, pz - 0.1)):  # ceiling, floor
        rows.append((e4 * dist + sign * (e3 * vz - e2 * grav), sign * (e2 * s + e1 * c * w - s * w**2), -sign * c / J))
    for sign, dist in ((-1.0, 0.9 - px), (1.0, px + 0.9)):  # right, left
        rows.append((e4 * dist + sign * e3 * vx, sign * (e2 * c - e1 * s * w - c * w**2), sign * s / J))
    F0, M0 = u[:, 0], u[:, 1]
    want_a = torch.stack([al - ga * F0 * M0 for al, _, ga in rows], -1)
    want_b = torch.stack([torch.stack((be + ga * M0, ga * F0), -1) for _, be, ga in rows], -2)
    torch.testing.assert_close(h, task.constraints(x))
    torch.testing.assert_close(a, want_a, rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(b, want_b, rtol=1e-10, atol=1e-8)
    # psi_1, psi_2 of a torque row = the exact wall's psi_1 and its condition a + b u at the held input.
    _, a_wall, b_wall = affine_conditions(barriers[:4], task.f, task.g, x)
    for i in range(4):
        psis = psi_sequence(barriers[4 + i], task.f, x, task.g, u)
        (wall_psi1,) = psi_sequence(barriers[i], task.f, x)[1:]
        torch.testing.assert_close(psis[1].detach(), wall_psi1.detach(), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(psis[2].detach(), a_wall[:, i] + (b_wall[:, i] * u).sum(-1), rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("form", ["paper", "exact", "torque_aware"])  # the forms built of HOCBF Barriers
def test_compiled_conditions_match_autograd(form: str) -> None:
    task = QuadrotorRoomTask(barrier_form=form)
    bc = BarrierConditions(task.barriers(), task.f, task.g, task.nx, task.nu)
    assert bc.backend == "compiled", bc.fallback_reason
    rng = np.random.default_rng(5)
    x = _quad_states(rng, 64).numpy()
    u = np.c_[rng.uniform(0, 19.62, 64), rng.uniform(-1, 1, 64)]
    ref = [
        t.numpy() for t in affine_conditions(task.barriers(), task.f, task.g, torch.as_tensor(x), torch.as_tensor(u))
    ]
    for i in range(64):
        for got, want in zip(bc(x[i], u[i]), ref, strict=True):
            np.testing.assert_allclose(got, want[i], rtol=1e-12, atol=1e-12)
    for got, want in zip(bc.batch(x, u), ref, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_compiled_handles_generic_operators_and_falls_back_on_branches() -> None:
    """sqrt/exp/tanh/sigmoid/where/norm compile and agree with autograd; data-dependent Python branching falls back."""

    def f(x: torch.Tensor) -> torch.Tensor:
        return torch.stack((torch.tanh(x[..., 1]), -torch.exp(-(x[..., 0] ** 2)) + 0.1 * x[..., 1]), -1)

    def g(x: torch.Tensor) -> torch.Tensor:
        return torch.stack((torch.zeros_like(x[..., 0]), 1.0 + 0.5 * torch.sigmoid(x[..., 0])), -1).unsqueeze(-1)

    def h(x: torch.Tensor) -> torch.Tensor:  # of x0 alone: g moves x1, so h has relative degree 2 as declared
        bump = torch.where(x[..., 0] > 0, 0.1 * x[..., 0], -0.2 * x[..., 0])
        norm = torch.linalg.vector_norm(torch.stack((x[..., 0] - 0.3, 0.5 * x[..., 0] + 1.0), -1), dim=-1)
        return 2.0 - torch.sqrt(x[..., 0] ** 2 + 1.0) + bump - 0.1 * norm

    barrier = Barrier(h, 2, (1.5, lambda p: p + 0.1 * p**3), name="wavy")
    bc = BarrierConditions([barrier], f, g, 2, 1)
    assert bc.backend == "compiled", bc.fallback_reason
    rng = np.random.default_rng(6)
    x = rng.standard_normal((32, 2))
    u = rng.standard_normal((32, 1))
    ref = [t.numpy() for t in affine_conditions([barrier], f, g, torch.as_tensor(x), torch.as_tensor(u))]
    for i in range(32):
        for got, want in zip(bc(x[i], u[i]), ref, strict=True):
            np.testing.assert_allclose(got, want[i], rtol=1e-10, atol=1e-12)

    def h_branchy(x: torch.Tensor) -> torch.Tensor:
        return 1.0 - x[..., 0] ** 2 if bool(x[..., 1].sum() > 0) else 1.0 - x[..., 0] ** 4

    with pytest.warns(RuntimeWarning, match="eager torch"):
        slow = BarrierConditions([Barrier(h_branchy, 2)], f, g, 2, 1)
    assert slow.backend == "torch"
    got = slow(np.array([0.5, 1.0]), np.zeros(1))
    assert np.isfinite(got[1]).all()


def test_barrier_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="relative_degree"):
        Barrier(lambda x: x[..., 0], 0)
    with pytest.raises(ValueError, match="relative_degree"):
        Barrier(lambda x: x[..., 0], 1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="class-K gains"):
        Barrier(lambda x: x[..., 0], 2, (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="> 0"):
        Barrier(lambda x: x[..., 0], 2, -1.0)
    with pytest.raises(ValueError, match="at least one barrier"):
        BarrierConditions([], lambda x: x, lambda x: x.unsqueeze(-1), 1, 1)


def test_captured_constants_may_be_read() -> None:
    """A captured constant read as a Python float is baked in; the conditions still compile."""
    scale = torch.tensor(2.0, dtype=torch.float64)  # a captured constant read as a Python float: allowed

    def h(x: torch.Tensor) -> torch.Tensor:
        return float(scale) - x[..., 0] ** 2

    ok = BarrierConditions([Barrier(h, 1)], lambda x: x, lambda x: torch.ones_like(x).unsqueeze(-1), 1, 1)
    assert ok.backend == "compiled", ok.fallback_reason
