"""Envs the project does not own, with the safety filter a user would put on them: the stress suite's user systems.

The package's guarantee is meant for anyone's env, so the stress suite also runs envs written
elsewhere, filtered the way docs/bring-your-own-env.md tells a user to:
Gymnasium's ``Pendulum-v1`` (its step is semi-implicit Euler with clipping) with an angle limit
``|theta| <= limit`` (:func:`pendulum_system`: ``"pendulum"`` the issue's 0.6 rad, beyond the
angle the torque can hold, ``"pendulum_tight"`` 0.3 rad, where the limit itself binds). A
:class:`UserSystem` is one such env with its filter variants:

- ``"step"``: the env's own step written in torch, :meth:`~wrappers.StepModel.from_step` with the
  ``f, g`` it discretises (continuous conditions, the discrete verification on the env's step);
- ``"discrete"``: the env's step alone (discrete-time conditions);
- ``"integrator"``: only ``f, g`` and the declared integrator: the Euler model rolled out, with the
  one-step error against the declared semi-implicit step bounded (:func:`~wrappers.one_step_error`)
  and folded into the robust tightening;
- ``"box"``: the env's step with its mass and length known only to +-20 % (a
  :class:`~wrappers.ParameterBox`, one rollout per vertex); the cases set the true plant's
  parameters anywhere in the box (:attr:`UserCase.plant`);
- ``"euler"``: the Euler model of ``f, g`` and nothing else, the backup action applied whole
  (``SafetyFilterConfig(backup_blend=())``): the recipe that holds only on an Euler plant, kept as
  the reference that fails (design.md 9);
- ``"euler_blend"``: the same wrong model behind the default backup blends, which happens not to
  fail on these cases (DECISIONS.md#backup-blend): a side effect, not a guarantee.

:func:`run_user_case` runs one (system, variant, stress controller) for some episodes and reports a
:class:`~agents.harness.stress.StressSummary`, as the SafeNav cases do. Episode ``i`` resets the env
with ``episode_seed(seed, i)`` and draws the controller's noise from a generator of the same seed.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from agents.harness.records import episode_seed
from agents.harness.stress import FALLBACK_KINDS, StressSummary
from agents.planning import check_count
from wrappers import (
    BackupSpec,
    CBFSafetyFilter,
    ParameterBox,
    ParameterCase,
    SafetyFilterConfig,
    StepModel,
    one_step_error,
)

__all__ = [
    "ANGLE_LIMIT",
    "PENDULUM",
    "USER_SYSTEMS",
    "UserCase",
    "UserSystem",
    "pendulum_backup",
    "pendulum_system",
    "run_user_case",
]

#: The pendulum's default angle limit in rad: ``|theta| <= ANGLE_LIMIT`` is safe (upright is ``theta = 0``).
ANGLE_LIMIT = 0.6
#: The pendulum's starts: ``theta`` and ``theta_dot`` uniform in ``[-START, START]`` (``reset(options=...)``).
PENDULUM_START = 0.15
#: The backup: a saturated PD law to upright, its gains (1/s^2 per rad, per rad/s), and its backup set
#: ``theta^2 + 0.1 theta_dot^2 <= PENDULUM_LEVEL``; the rollout (2 s), sampling and gain; the tightening in rad
#: absorbs the float32 rounding of the env's action (DECISIONS.md#plant-step).
PENDULUM_GAINS = (20.0, 5.0)
PENDULUM_LEVEL = 0.005
PENDULUM_STEPS, PENDULUM_SAMPLE_EVERY, PENDULUM_ALPHA, PENDULUM_TIGHTENING = 40, 1, 10.0, 1e-3


@dataclass(frozen=True)
class _Pendulum:
    """``Pendulum-v1``'s physics read off the env instance: ``f, g``, its step, the backup."""

    gravity: float
    mass: float
    length: float
    dt: float
    max_speed: float
    max_torque: float

    @classmethod
    def of(cls, env: gym.Env) -> _Pendulum:
        e: Any = env.unwrapped
        return cls(float(e.g), float(e.m), float(e.l), float(e.dt), float(e.max_speed), float(e.max_torque))

    def at(self, factors: Mapping[str, float]) -> ParameterCase:
        """The model with its mass ``m`` and length ``l`` scaled by ``factors`` (a point of :data:`PENDULUM_BOX`)."""
        scaled = dataclasses.replace(self, mass=self.mass * factors["m"], length=self.length * factors["l"])
        return ParameterCase(StepModel.from_step(scaled.step, scaled.dt, scaled.f, scaled.g))

    def f(self, x: Tensor) -> Tensor:
        """``(theta_dot, 3 g / (2 l) sin theta)``: the drift ``(..., 2)``."""
        return torch.stack((x[..., 1], 3 * self.gravity / (2 * self.length) * torch.sin(x[..., 0])), -1)

    def g(self, x: Tensor) -> Tensor:
        """``(0, 3 / (m l^2))``: the input matrix ``(..., 2, 1)``."""
        zero = torch.zeros_like(x[..., 0])
        return torch.stack((zero, zero + 3.0 / (self.mass * self.length**2)), -1).unsqueeze(-1)

    def step(self, x: Tensor, u: Tensor) -> Tensor:
        """The env's step as ``Pendulum-v1.step`` writes it: clip the torque, semi-implicit Euler, clip the speed."""
        torque = u[..., 0].clamp(-self.max_torque, self.max_torque)
        accel = self.f(x)[..., 1] + self.g(x)[..., 1, 0] * torque
        speed = (x[..., 1] + accel * self.dt).clamp(-self.max_speed, self.max_speed)
        return torch.stack((x[..., 0] + speed * self.dt, speed), -1)

    def backup(self, x: Tensor) -> Tensor:
        """A saturated PD law to upright, inside ``[-max_torque, max_torque]``: ``(..., 1)``."""
        kp, kd = PENDULUM_GAINS
        return self.max_torque * torch.tanh((-kp * x[..., 0] - kd * x[..., 1]) / self.max_torque).unsqueeze(-1)


#: The ``"box"`` variant's parameters: the pendulum's mass and length as factors on the env's, +-20 %.
PENDULUM_BOX = ParameterBox({"l": 0.8, "m": 0.8}, {"l": 1.2, "m": 1.2})


def _angle_limits(limit: float) -> Callable[[Tensor], Tensor]:
    """``l(x) = (limit - theta, limit + theta)`` in rad."""
    return lambda x: torch.stack((limit - x[..., 0], limit + x[..., 0]), -1)


def _upright(x: Tensor) -> Tensor:
    return PENDULUM_LEVEL - (x[..., 0] ** 2 + 0.1 * x[..., 1] ** 2)


def pendulum_backup(env: gym.Env, variant: str, limit: float = ANGLE_LIMIT) -> tuple[BackupSpec, dict[str, Any]]:
    """The backup spec of ``variant`` (module docstring) for a ``Pendulum-v1`` env, and the wrapper's extra arguments.

    Raises:
        ValueError: an unknown variant.
    """
    p = _Pendulum.of(env)
    safety = _angle_limits(limit)
    common: dict[str, Any] = {
        "dt": p.dt,
        "steps": PENDULUM_STEPS,
        "sample_every": PENDULUM_SAMPLE_EVERY,
        "alpha": PENDULUM_ALPHA,
        "tightening": PENDULUM_TIGHTENING,
    }
    if variant == "step":
        model = StepModel.from_step(p.step, p.dt, p.f, p.g)
        return BackupSpec(p.backup, safety, _upright, model=model, **common), {}
    if variant == "discrete":
        return BackupSpec(p.backup, safety, _upright, model=StepModel.from_step(p.step, p.dt), **common), {}
    if variant == "integrator":
        model = StepModel.integrate(p.f, p.g, p.dt, "euler")
        plant = StepModel.integrate(p.f, p.g, p.dt, "semi_implicit", first=(1,))
        box = ([-limit - 0.1, -p.max_speed], [limit + 0.1, p.max_speed])
        error = one_step_error(model, plant, *box, [-p.max_torque], [p.max_torque])
        return BackupSpec(p.backup, safety, _upright, model=model, step_error=tuple(error), **common), {}
    if variant == "box":
        model = StepModel.from_step(p.step, p.dt, p.f, p.g)
        return BackupSpec(
            p.backup, safety, _upright, model=model, parameters=PENDULUM_BOX, at_parameters=p.at, **common
        ), {}
    if variant in ("euler", "euler_blend"):
        extra: dict[str, Any] = {"f": p.f, "g": p.g}
        if variant == "euler":
            extra["config"] = SafetyFilterConfig(backup_blend=())
        return BackupSpec(p.backup, safety, _upright, **common), extra
    raise ValueError(
        f"unknown pendulum variant {variant!r}; known: step, discrete, integrator, box, euler_blend, euler"
    )


def _pendulum_filter(limit: float) -> Callable[[gym.Env, str], CBFSafetyFilter]:
    def make(env: gym.Env, variant: str) -> CBFSafetyFilter:
        spec, extra = pendulum_backup(env, variant, limit)
        inner: Any = env.unwrapped
        state_fn = lambda obs, info: np.array(inner.state, dtype=np.float64)  # noqa: E731  (the env's float64 state)
        return CBFSafetyFilter(env, backup_set=spec, state_dim=2, state_fn=state_fn, **extra)

    return make


def _pendulum_random(state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    del state
    return rng.uniform(-2.0, 2.0, size=1)


def _pendulum_adversarial(state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Full torque away from upright: towards the nearer angle limit (the side the pendulum is on, or moving to)."""
    del rng
    side = state[0] if state[0] != 0 else state[1]
    return np.array([2.0 if side >= 0 else -2.0])


@dataclass(frozen=True)
class UserSystem:
    """An env the project does not own, the filters a user would put on it, and its stress controllers.

    Attributes:
        name: Short name (the stress table's task column).
        env_id: Its Gymnasium id.
        make_filter: ``(env, variant) -> CBFSafetyFilter``.
        variants: The filter variants, the expected-to-fail reference last.
        nominals: Stress controllers, name -> ``(true state, rng) -> action``.
        reset_options: The ``reset(options=...)`` of every episode.
        state: The env's true state ``(nx,)`` (float64).
        safety_margin: ``l(x)`` of a state, ``> 0`` safe, in the state's units.
    """

    name: str
    env_id: str
    make_filter: Callable[[gym.Env, str], CBFSafetyFilter]
    variants: tuple[str, ...]
    nominals: Mapping[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]]
    reset_options: Mapping[str, Any]
    state: Callable[[gym.Env], np.ndarray]
    safety_margin: Callable[[np.ndarray], float]


def pendulum_system(name: str, limit: float) -> UserSystem:
    """``Pendulum-v1`` with the angle limit ``|theta| <= limit`` rad: four filter variants, two stress controllers."""
    return UserSystem(
        name=name,
        env_id="Pendulum-v1",
        make_filter=_pendulum_filter(limit),
        variants=("step", "discrete", "integrator", "box", "euler_blend", "euler"),
        nominals={"random": _pendulum_random, "adversarial": _pendulum_adversarial},
        reset_options={"x_init": PENDULUM_START, "y_init": PENDULUM_START},
        state=lambda env: np.array(env.unwrapped.state, dtype=np.float64),  # type: ignore[attr-defined]
        safety_margin=lambda x: limit - abs(float(x[0])),
    )


PENDULUM = pendulum_system("pendulum", ANGLE_LIMIT)
#: The user systems of the stress suite, by name.
USER_SYSTEMS: Mapping[str, UserSystem] = {
    "pendulum": PENDULUM,
    "pendulum_tight": pendulum_system("pendulum_tight", 0.3),
}


@dataclass(frozen=True)
class UserCase:
    """One (user system, filter variant, stress controller) of the stress suite.

    Attributes:
        system: A name of :data:`USER_SYSTEMS`.
        variant: One of the system's variants.
        nominal: One of its stress controllers.
        episodes: Number of episodes, ``>= 1``.
        seed: Run seed; episode ``i`` resets with ``episode_seed(seed, i)``.
        env_kwargs: ``gym.make`` arguments of the env (e.g. ``max_episode_steps``).
        plant: Attributes of the env (``env.unwrapped``) to scale, name -> factor: the true plant's
            parameters when they are not the model's (the pendulum's ``m``, ``l``); ``{}``: as made.

    Raises:
        ValueError: an unknown system, variant or controller, or a bad count.
    """

    system: str
    variant: str
    nominal: str
    episodes: int = 100
    seed: int = 0
    env_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)
    plant: Mapping[str, float] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        if self.system not in USER_SYSTEMS:
            raise ValueError(f"unknown user system {self.system!r}; known: {', '.join(USER_SYSTEMS)}")
        sys = USER_SYSTEMS[self.system]
        if self.variant not in sys.variants:
            raise ValueError(f"{self.system} has no variant {self.variant!r}; it has: {', '.join(sys.variants)}")
        if self.nominal not in sys.nominals:
            known = ", ".join(sys.nominals)
            raise ValueError(f"{self.system} has no stress controller {self.nominal!r}; it has: {known}")
        check_count("episodes", self.episodes, 1)
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        for name, factor in self.plant.items():
            if isinstance(factor, bool) or not isinstance(factor, int | float) or not (0.1 <= factor <= 10):
                raise ValueError(f"plant[{name!r}] must be a factor in [0.1, 10], got {factor!r}")
        object.__setattr__(self, "plant", {str(k): float(v) for k, v in self.plant.items()})

    @property
    def label(self) -> str:
        """``"system variant nominal[ plant ...]"``."""
        plant = "".join(f" {k}x{v}" for k, v in sorted(self.plant.items()))
        return f"{self.system} {self.variant} {self.nominal}{plant}"


def run_user_case(case: UserCase) -> StressSummary:
    """Run ``case`` and summarise it as the SafeNav cases are (``task`` = the system, ``method`` = ``nominal-variant``).

    ``start_set`` is ``"env"`` (the env's reset with the system's options) and ``barrier_form`` the variant.
    """
    start = time.perf_counter()
    system = USER_SYSTEMS[case.system]
    env = system.make_filter(gym.make(system.env_id, **case.env_kwargs), case.variant)
    inner: Any = env.unwrapped
    for name, factor in case.plant.items():
        if not hasattr(inner, name):
            raise ValueError(f"{system.env_id} has no attribute {name!r} to scale (UserCase.plant)")
        setattr(inner, name, getattr(inner, name) * factor)  # after the filter is built: the model keeps its own
    controller = system.nominals[case.nominal]
    unsafe: list[int] = []
    steps = interventions = infeasible = 0
    fallbacks = dict.fromkeys(FALLBACK_KINDS, 0)
    times: list[float] = []
    change, largest, lowest = 0.0, 0.0, math.inf
    try:
        for i in range(case.episodes):
            seed = episode_seed(case.seed, i)
            env.reset(seed=seed, options=dict(system.reset_options))
            rng = np.random.default_rng(seed)
            state = system.state(env)
            lowest_i = system.safety_margin(state)
            done = False
            while not done:
                _, _, terminated, truncated, info = env.step(controller(state, rng))
                state = system.state(env)
                lowest_i = min(lowest_i, system.safety_margin(state))
                steps += 1
                interventions += bool(info["cbf_active"])
                infeasible += bool(info["cbf_infeasible"])
                kind = str(info["cbf_fallback"])
                if kind != "none":
                    fallbacks[kind] = fallbacks.get(kind, 0) + 1
                times.append(float(info["cbf_solve_time"]))
                correction = float(np.linalg.norm(info["action_filtered"] - info["action_nominal"]))
                change += correction
                largest = max(largest, correction)
                done = bool(terminated or truncated)
            if lowest_i <= 0:
                unsafe.append(i)
            lowest = min(lowest, lowest_i)
    finally:
        env.close()
    ms = np.asarray(times) * 1e3
    return StressSummary(
        task=case.system,
        method=f"{case.nominal}-{case.variant}",
        start_set="env",
        barrier_form=case.variant,
        seed=case.seed,
        episodes=case.episodes,
        unsafe_episodes=len(unsafe),
        unsafe=tuple(unsafe),
        steps=steps,
        filtered_steps=steps,
        interventions=interventions,
        infeasible_steps=infeasible,
        fallback_steps=fallbacks,
        mean_action_change=change / steps if steps else math.nan,
        correction_max=largest if steps else math.nan,
        filter_time_median_ms=float(np.median(ms)) if steps else math.nan,
        filter_time_p95_ms=float(np.percentile(ms, 95)) if steps else math.nan,
        min_safety_margin=lowest,
        wall_time_s=time.perf_counter() - start,
        env_kwargs={**case.env_kwargs, **({"plant": dict(case.plant)} if case.plant else {})},
    )
