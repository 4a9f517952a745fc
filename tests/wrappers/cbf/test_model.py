"""StepModel and one_step_error: integrators against hand formulas, the error bound against a dense grid, bad input."""

from __future__ import annotations

import math
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
import torch
from scipy.linalg import expm

from wrappers import StepModel, one_step_error
from wrappers.cbf.model import INTEGRATORS

torch.set_num_threads(1)

Fn = Callable[[torch.Tensor], torch.Tensor]


# --- systems ----------------------------------------------------------------------------------------------------------
def _di_f(x: torch.Tensor) -> torch.Tensor:
    """Double integrator ``p_dot = v``, ``v_dot = a``: drift ``(v, 0)``."""
    return torch.stack((x[..., 1], torch.zeros_like(x[..., 1])), -1)


def _di_g(x: torch.Tensor) -> torch.Tensor:
    """Double integrator input matrix ``(0, 1)^T``."""
    zero = torch.zeros_like(x[..., 1])
    return torch.stack((zero, zero + 1.0), -1).unsqueeze(-1)


# Gymnasium's Pendulum-v1: theta_dd = 3 g / (2 l) sin(theta) + 3 / (m l^2) u with g = 10, m = l = 1.
PEND_DT, PEND_GRAVITY, PEND_GAIN = 0.05, 15.0, 3.0


def _pend_f(x: torch.Tensor) -> torch.Tensor:
    return torch.stack((x[..., 1], PEND_GRAVITY * torch.sin(x[..., 0])), -1)


def _pend_g(x: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(x[..., 0])
    return torch.stack((zero, zero + PEND_GAIN), -1).unsqueeze(-1)


def _linear(a: np.ndarray, b: np.ndarray) -> tuple[Fn, Fn]:
    """``x_dot = A x + B u`` as batch-first torch ``f``, ``g``."""
    at, bt = torch.as_tensor(a), torch.as_tensor(b)

    def f(x: torch.Tensor) -> torch.Tensor:
        return x @ at.T

    def g(x: torch.Tensor) -> torch.Tensor:
        return bt.expand(*x.shape[:-1], *bt.shape)

    return f, g


def _step(model: StepModel, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model.step(torch.as_tensor(x), torch.as_tensor(u)).numpy()


# --- 3. integrators: known answers ------------------------------------------------------------------------------------
def _linear_system(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((3, 3)), rng.standard_normal((3, 2))


def _taylor4(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``T4(Ah) = sum_{k<=4} (Ah)^k / k!`` and the input map ``h sum_{k<=3} (Ah)^k / (k+1)! B``."""
    ah = a * h
    eye = np.eye(a.shape[0])
    t4 = eye + ah + ah @ ah / 2 + ah @ ah @ ah / 6 + ah @ ah @ ah @ ah / 24
    phi = eye + ah / 2 + ah @ ah / 6 + ah @ ah @ ah / 24
    return t4, h * phi @ b


def test_rk4_on_a_linear_system_is_the_fourth_order_taylor_polynomial_of_expm() -> None:
    """Known answer: for ``x_dot = A x + B u`` with ``u`` held, one classical RK4 step of ``h`` is
    ``x+ = T4(Ah) x + h (I + Ah/2 + (Ah)^2/6 + (Ah)^3/24) B u`` with ``T4`` the degree-4 Taylor polynomial of
    ``expm(Ah)`` (expand ``k1 .. k4``: each stage adds one power of ``Ah``). So it matches the exact zero-order-hold
    step ``expm`` to ``O(h^5)``: halving ``h`` divides the error by ~32."""
    a, b = _linear_system()
    f, g = _linear(a, b)
    rng = np.random.default_rng(1)
    x, u = rng.standard_normal((16, 3)), rng.standard_normal((16, 2))
    dt = 0.1
    t4, phi_b = _taylor4(a, b, dt)
    got = _step(StepModel.integrate(f, g, dt, "rk4"), x, u)
    np.testing.assert_allclose(got, x @ t4.T + u @ phi_b.T, rtol=0, atol=1e-12)

    def zoh_error(h: float) -> float:
        big = np.zeros((5, 5))
        big[:3, :3], big[:3, 3:] = a * h, b * h
        e = expm(big)  # [[expm(Ah), int_0^h expm(As) ds B], [0, I]]
        exact = x @ e[:3, :3].T + u @ e[:3, 3:].T
        return float(np.abs(_step(StepModel.integrate(f, g, h, "rk4"), x, u) - exact).max())

    ratio = zoh_error(0.1) / zoh_error(0.05)
    assert 25.0 < ratio < 40.0, ratio  # 2^5 = 32: a local error of order 5


@pytest.mark.parametrize("integrator", INTEGRATORS)
def test_substeps_compose_n_steps_of_dt_over_n(integrator: str) -> None:
    """Known answer: ``substeps=n`` is the composition of ``n`` steps of ``dt / n`` with the input held (exactly the
    same floating-point operations); for RK4 on a linear system that is ``(T4(A dt/n))^n`` and its input sum."""
    a, b = _linear_system(2)
    f, g = _linear(a, b)
    first = (1,) if integrator == "semi_implicit" else ()
    rng = np.random.default_rng(3)
    x, u = rng.standard_normal((8, 3)), rng.standard_normal((8, 2))
    dt, n = 0.2, 4
    whole = StepModel.integrate(f, g, dt, integrator, substeps=n, first=first)  # type: ignore[arg-type]
    part = StepModel.integrate(f, g, dt / n, integrator, first=first)  # type: ignore[arg-type]
    assert whole.substeps == n and whole.dt == dt and whole.integrator == integrator
    composed = x
    for _ in range(n):
        composed = _step(part, composed, u)
    np.testing.assert_array_equal(_step(whole, x, u), composed)
    if integrator == "rk4":
        t4, phi_b = _taylor4(a, b, dt / n)
        ref = x
        for _ in range(n):
            ref = ref @ t4.T + u @ phi_b.T
        np.testing.assert_allclose(_step(whole, x, u), ref, rtol=0, atol=1e-12)


def test_semi_implicit_double_integrator_equals_the_hand_formula() -> None:
    """Known answer: semi-implicit Euler with ``first=(1,)`` (the velocity) is ``v+ = v + dt a``,
    ``p+ = p + dt v+``; explicit Euler is ``p+ = p + dt v``, ``v+ = v + dt a``; with two substeps of ``h = dt/2``
    the semi-implicit step is ``v+ = v + dt a``, ``p+ = p + h (v + h a) + h (v + 2 h a) = p + dt v + 3 h^2 a``."""
    rng = np.random.default_rng(4)
    x, a = rng.uniform(-2, 2, (32, 2)), rng.uniform(-3, 3, (32, 1))
    dt = 0.1
    p, v, acc = x[:, 0], x[:, 1], a[:, 0]
    semi = _step(StepModel.integrate(_di_f, _di_g, dt, "semi_implicit", first=(1,)), x, a)
    np.testing.assert_allclose(semi[:, 1], v + dt * acc, rtol=0, atol=1e-14)
    np.testing.assert_allclose(semi[:, 0], p + dt * (v + dt * acc), rtol=0, atol=1e-14)
    euler = _step(StepModel.integrate(_di_f, _di_g, dt, "euler"), x, a)
    np.testing.assert_allclose(euler, np.c_[p + dt * v, v + dt * acc], rtol=0, atol=1e-14)
    two = _step(StepModel.integrate(_di_f, _di_g, dt, "semi_implicit", substeps=2, first=(1,)), x, a)
    h = dt / 2
    np.testing.assert_allclose(two, np.c_[p + dt * v + 3 * h**2 * acc, v + dt * acc], rtol=0, atol=1e-14)


def test_semi_implicit_pendulum_equals_gymnasiums_pendulum_step() -> None:
    """Known answer: Gymnasium's ``Pendulum-v1`` steps ``thdot+ = thdot + (15 sin th + 3 u) dt``, then
    ``th+ = th + thdot+ dt`` (below its speed limit 8 and torque limit 2): ``integrate(..., "semi_implicit",
    first=(1,))`` of its ``f, g``, to rounding."""
    model = StepModel.integrate(_pend_f, _pend_g, PEND_DT, "semi_implicit", first=(1,))
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(5)
    for _ in range(20):
        x = np.array([rng.uniform(-math.pi, math.pi), rng.uniform(-6.0, 6.0)])
        u = rng.uniform(-2.0, 2.0, 1)
        env.state = x.copy()  # type: ignore[attr-defined]
        env.step(u)
        np.testing.assert_allclose(_step(model, x[None], u[None])[0], env.state, rtol=0, atol=1e-12)  # type: ignore[attr-defined]


def test_from_step_keeps_the_step_and_the_flags() -> None:
    """``from_step`` is the given map as is: ``integrator == "step"``, continuous only with ``f, g``."""

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + 0.5 * u

    bare = StepModel.from_step(step, 0.1)
    assert bare.step is step and bare.integrator == "step" and not bare.continuous and not bare.is_euler
    with_fg = StepModel.from_step(step, 0.1, f=_di_f, g=_di_g)
    assert with_fg.continuous and with_fg.f is _di_f
    assert StepModel.integrate(_di_f, _di_g, 0.1).is_euler
    assert not StepModel.integrate(_di_f, _di_g, 0.1, substeps=2).is_euler


# --- 2. one_step_error against a brute-force maximum on a dense grid ------------------------------------------------
def _grid_max(
    model: StepModel, plant: StepModel, low: list[float], high: list[float], u_low: list[float], u_high: list[float]
) -> np.ndarray:
    """``max |plant - model|`` per coordinate over a ``41^(nx + nu)`` grid of the box (its corners included)."""
    axes = [np.linspace(lo, hi, 41) for lo, hi in zip([*low, *u_low], [*high, *u_high], strict=True)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
    nx = len(low)
    return np.abs(_step(plant, pts[:, :nx], pts[:, nx:]) - _step(model, pts[:, :nx], pts[:, nx:])).max(0)


PEND_BOX = ([-0.7, -8.0], [0.7, 8.0], [-2.0], [2.0])

ERROR_CASES = {
    "pendulum euler vs semi_implicit": (
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "euler"),
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "semi_implicit", first=(1,)),
        PEND_BOX,
    ),
    "pendulum euler vs rk4 x4": (
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "euler"),
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "rk4", substeps=4),
        PEND_BOX,
    ),
    "pendulum semi_implicit vs rk4 x3": (
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "semi_implicit", first=(1,)),
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "rk4", substeps=3),
        PEND_BOX,
    ),
    # sin(theta) peaks inside the box: the largest difference is not at a corner.
    "pendulum euler vs semi_implicit, interior maximum": (
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "euler"),
        StepModel.integrate(_pend_f, _pend_g, PEND_DT, "semi_implicit", first=(1,)),
        ([0.0, -8.0], [3.0, 8.0], [-2.0], [2.0]),
    ),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_one_step_error_covers_the_dense_grid_maximum_and_is_not_much_larger(case: str) -> None:
    """The bound (the Sobol sample's and the corners' maximum times ``inflation``) against the maximum over a dense
    grid: ``>=`` it per coordinate (the bound covers the grid), and ``<= inflation * 1.05 *`` it (the sample does
    not find a maximum 5 % above the grid's: it is the same function on the same box)."""
    model, plant, (low, high, u_low, u_high) = ERROR_CASES[case]
    inflation = 1.5
    bound = one_step_error(model, plant, low, high, u_low, u_high, samples=4096, inflation=inflation)
    grid = _grid_max(model, plant, low, high, u_low, u_high)
    assert bound.shape == (2,) and bound.dtype == np.float64
    assert np.all(bound >= grid), (bound, grid)
    assert np.all(bound <= inflation * 1.05 * grid), (bound, grid)
    assert np.any(grid > 0)


def test_pendulum_euler_vs_semi_implicit_error_is_dt_squared_times_the_largest_acceleration() -> None:
    """Known answer: the steps agree in ``thdot`` (both advance it by Euler first) and differ in ``theta`` by
    ``dt (thdot+ - thdot) = dt^2 |15 sin(theta) + 3 u|``, largest at the box's corner ``theta = 0.7``, ``u = 2``:
    ``dt^2 (15 sin 0.7 + 6)``; the corners are always sampled, so the bound is that times ``inflation``. On a box
    where the maximum is inside (``sin`` peaks at ``pi/2``) the sample gets close to it, never above."""
    model, plant, (low, high, u_low, u_high) = ERROR_CASES["pendulum euler vs semi_implicit"]
    bound = one_step_error(model, plant, low, high, u_low, u_high, samples=64, inflation=1.5)
    expected = PEND_DT**2 * (PEND_GRAVITY * math.sin(0.7) + PEND_GAIN * 2.0)
    np.testing.assert_allclose(bound, [1.5 * expected, 0.0], rtol=1e-12, atol=0)
    # With theta in [0, 3] the largest |15 sin(theta) + 3 u| is 15 + 6 at theta = pi/2, u = 2: inside the box in
    # theta, so no corner has it. 4096 Sobol points in 3-D get within 1 % of it (0.3 % here), never above it, and
    # the default inflation 1.5 covers it.
    model, plant, (low, high, u_low, u_high) = ERROR_CASES["pendulum euler vs semi_implicit, interior maximum"]
    sampled = one_step_error(model, plant, low, high, u_low, u_high, samples=4096, inflation=1.0)
    peak = PEND_DT**2 * (PEND_GRAVITY + PEND_GAIN * 2.0)
    assert peak * 0.99 <= sampled[0] <= peak * (1 + 1e-12) and sampled[1] == 0.0
    assert one_step_error(model, plant, low, high, u_low, u_high, samples=4096)[0] >= peak


@pytest.mark.parametrize("dt", [0.05, 0.1, 0.2])
def test_double_integrator_euler_vs_semi_implicit_error_is_exactly_dt_squared_a_max(dt: float) -> None:
    """Known answer: explicit and semi-implicit Euler of ``p_dd = a`` differ by ``dt^2 |a|`` in ``p`` (``p + dt v``
    against ``p + dt (v + dt a)``) and by 0 in ``v``, whatever the state: the bound with ``inflation = 1`` is
    ``(dt^2 a_max, 0)`` on any box, here with ``|a| <= 1.5`` (asymmetric input box: the larger end counts)."""
    euler = StepModel.integrate(_di_f, _di_g, dt, "euler")
    semi = StepModel.integrate(_di_f, _di_g, dt, "semi_implicit", first=(1,))
    bound = one_step_error(euler, semi, [-3.0, -5.0], [1.0, 5.0], [-1.5], [0.5], samples=16, inflation=1.0)
    np.testing.assert_allclose(bound, [dt**2 * 1.5, 0.0], rtol=1e-12, atol=1e-15)
    # The same model as the plant: no error at all.
    assert np.all(one_step_error(euler, euler, [-1.0, -1.0], [1.0, 1.0], [-1.0], [1.0], samples=8) == 0.0)


# --- 5. bad input: a clear error naming it ----------------------------------------------------------------------------
def _semi_di_step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    v = x[..., 1] + 0.1 * u[..., 0]
    return torch.stack((x[..., 0] + 0.1 * v, v), -1)


def test_a_step_of_the_wrong_shape_or_non_finite_at_zero_is_named() -> None:
    with pytest.raises(ValueError, match=r"step must map a batch \(1, 2\) to \(1, 2\), got \(1, 3\)"):
        StepModel.from_step(lambda x, u: torch.cat((x, u), -1), 0.1).check(2, 1)
    with pytest.raises(ValueError, match=r"step must map a batch \(1, 2\) to \(1, 2\), got \(2,\)"):
        StepModel.from_step(lambda x, u: x[0], 0.1).check(2, 1)
    with pytest.raises(ValueError, match=r"step must map .* got None"):
        StepModel.from_step(lambda x, u: x.numpy(), 0.1).check(2, 1)  # type: ignore[arg-type, return-value]
    with pytest.raises(ValueError, match="step returned a non-finite value at the zero state"):
        StepModel.from_step(lambda x, u: x / x.sum(-1, keepdim=True), 0.1).check(2, 1)
    with pytest.raises(ValueError, match="step failed on a state batch of shape"):
        StepModel.from_step(lambda x, u: x @ torch.ones(3, 3, dtype=x.dtype), 0.1).check(2, 1)
    with pytest.raises(ValueError, match=r"g must map a batch \(1, 2\) to \(1, 2, 1\)"):
        StepModel.from_step(_semi_di_step, 0.1, f=_di_f, g=lambda x: x).check(2, 1)
    with pytest.raises(ValueError, match="f returned a non-finite value"):
        StepModel.from_step(_semi_di_step, 0.1, f=lambda x: x / 0.0, g=_di_g).check(2, 1)
    StepModel.from_step(_semi_di_step, 0.1).check(2, 1)  # a good step passes


@pytest.mark.parametrize("integrator", ["Euler", "rk45", "midpoint", ""])
def test_an_unknown_integrator_is_named_with_the_allowed_ones(integrator: str) -> None:
    with pytest.raises(ValueError, match=r"integrator must be one of 'euler', 'semi_implicit', 'rk4', got"):
        StepModel.integrate(_di_f, _di_g, 0.1, integrator)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"substeps": 0}, "substeps must be an int >= 1"),
        ({"substeps": -2}, "substeps must be an int >= 1"),
        ({"substeps": 2.0}, "substeps must be an int >= 1"),
        ({"substeps": True}, "substeps must be an int >= 1"),
        ({"integrator": "semi_implicit"}, "first .* is given exactly for integrator='semi_implicit'"),
        ({"integrator": "euler", "first": (1,)}, "first .* is given exactly for integrator='semi_implicit'"),
        ({"integrator": "semi_implicit", "first": (-1,)}, "first must hold state indices"),
        ({"dt": 0.0}, "dt must be a finite number > 0"),
        ({"dt": -0.1}, "dt must be a finite number > 0"),
        ({"dt": math.nan}, "dt must be a finite number > 0"),
        ({"dt": math.inf}, "dt must be a finite number > 0"),
    ],
)
def test_bad_integrate_arguments_are_named(kwargs: dict[str, object], match: str) -> None:
    args: dict[str, object] = {"dt": 0.1, "integrator": "euler", "substeps": 1, "first": ()}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        StepModel.integrate(_di_f, _di_g, **args)  # type: ignore[arg-type]


def test_bad_step_model_fields_are_named() -> None:
    with pytest.raises(ValueError, match="step must be a callable"):
        StepModel.from_step("step", 0.1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pass both f and g"):
        StepModel.from_step(_semi_di_step, 0.1, f=_di_f)
    with pytest.raises(ValueError, match="g must be a callable"):
        StepModel.from_step(_semi_di_step, 0.1, f=_di_f, g=3.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="f and g must be callables"):
        StepModel.integrate(None, _di_g, 0.1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="integrator must be one of"):
        StepModel(step=_semi_di_step, dt=0.1, integrator="leapfrog")
    with pytest.raises(ValueError, match=r"first must hold state indices < nx = 2"):
        StepModel.integrate(_di_f, _di_g, 0.1, "semi_implicit", first=(2,)).check(2, 1)


def test_bad_one_step_error_arguments_are_named() -> None:
    euler = StepModel.integrate(_di_f, _di_g, 0.1, "euler")
    semi = StepModel.integrate(_di_f, _di_g, 0.1, "semi_implicit", first=(1,))
    box = ([-1.0, -1.0], [1.0, 1.0], [-1.0], [1.0])
    with pytest.raises(ValueError, match=r"low/high: the box is inverted"):
        one_step_error(euler, semi, [1.0, -1.0], [-1.0, 1.0], [-1.0], [1.0])
    with pytest.raises(ValueError, match=r"u_low/u_high: the box is inverted"):
        one_step_error(euler, semi, *box[:2], [1.0], [-1.0])
    with pytest.raises(ValueError, match="low/high must be finite vectors of one non-zero length"):
        one_step_error(euler, semi, [-1.0], [1.0, 1.0], [-1.0], [1.0])
    with pytest.raises(ValueError, match="low/high must be finite vectors"):
        one_step_error(euler, semi, [-1.0, -math.inf], [1.0, 1.0], [-1.0], [1.0])
    with pytest.raises(ValueError, match="same dt"):
        one_step_error(euler, StepModel.integrate(_di_f, _di_g, 0.05), *box)
    with pytest.raises(ValueError, match="samples must be an int >= 1"):
        one_step_error(euler, semi, *box, samples=0)
    with pytest.raises(ValueError, match="inflation must be a finite number >= 1"):
        one_step_error(euler, semi, *box, inflation=0.9)
    nan_plant = StepModel.from_step(lambda x, u: _semi_di_step(x, u) + torch.sqrt(0.5 - x[..., :1]), 0.1)
    with pytest.raises(ValueError, match="non-finite value or a wrong shape"):
        one_step_error(euler, nan_plant, *box)
