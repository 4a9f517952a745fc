"""The envs' perturbation options: disturbance, model mismatch, action and observation noise.

One home for what every SafeNav env (and, through it, the vector env) offers as
constructor options, all off by default:

- ``disturbance`` (``"none"`` | ``"uniform"`` | ``"gust"``) with ``disturbance_bound`` and
  ``gust_steps``: an additive disturbance on the state derivative,
  ``x_dot = f(x) + g(x) u + D d`` with ``D = task.disturbance_matrix()``, applied in the
  Euler step as ``x' = step(x, u) + dt D d``, ``||d||_2 <= disturbance_bound`` in the units
  of the disturbed state rates (``task.disturbance_dims``). ``"uniform"`` draws ``d``
  uniformly in that ball at every step; ``"gust"`` draws a direction uniform on the sphere
  and holds ``d`` of magnitude exactly ``disturbance_bound`` in it for ``gust_steps`` steps,
  then draws a new direction (the first gust at the first step of an episode). The gust is
  at the bound because the bound is what a robust filter is told: a persistent push at it
  is the largest disturbance such a filter's guarantee covers and, held, it builds up a
  velocity or position error that a zero-mean per-step draw averages out
  (DECISIONS.md#env-perturbations).
- ``model_mismatch``: relative factors on the task's physical parameters (those its
  ``MISMATCH_PARAMETERS`` lists). The env steps a plant ``task.mismatched(factors)``, the
  true model, while ``env.unwrapped.task`` stays the nominal model that planners and the
  filter are given. Fixed for the env's lifetime (not redrawn per episode).
- ``action_noise``: the applied input is ``clip(clip(u) + n)`` in the input box, with ``n``
  Gaussian per input, standard deviation ``action_noise`` times that input's half-range
  ``(u_high - u_low) / 2``, drawn per step.
- ``observation_noise``: Gaussian noise (one standard deviation for every state coordinate,
  or one per coordinate, in state units) on the observation and on ``info["state"]``; angles
  wrapped, the noisy state clipped into the observation box. The true state is in
  ``info["true_state"]``.

Ranges (:mod:`safe_nav_envs.ranges`, where each is argued): every mismatch factor in
``[0.1, 10]``, ``disturbance_bound`` in ``[0, 10]``, ``action_noise`` in ``[0, 1]``, each
``observation_noise`` std at most the observation box's half-width of its coordinate;
anything else raises ``ValueError`` naming the option, its range and the value.

Randomness: the draws never come from the env's ``np_random``, so the starts are those of
the unperturbed env (paired comparisons across scenarios see the same starts), except that
with a disturbance the start distribution keeps only the starts certified robustly at its
bound (``TaskModel.start_certified``; a start both keep is the same start). At every
reset, :meth:`NoiseStreams.restart` spawns a child generator of ``np_random``
(``Generator.spawn``: from its seed sequence, without advancing its stream) and draws the
episode's noise from it in blocks that always hold every source, so the sequence of one
source does not depend on whether the others are on. The same seed gives the same
sequences; each later reset without a seed spawns the next child.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal, NamedTuple, Union, get_args

import numpy as np

from safe_nav_envs.ranges import ACTION_NOISE_RANGE, DISTURBANCE_BOUND_RANGE, check_in_range, check_nonnegative
from safe_nav_envs.tasks.base import TaskModel

__all__ = [
    "PERTURBATION_OPTIONS",
    "DisturbanceKind",
    "NoiseStreams",
    "Perturbations",
    "PerturbationsArg",
    "StepDraws",
    "first_row",
    "merge_renamed_perturbations",
    "with_env_option",
]

#: The option names of :class:`Perturbations`: the keys of an env's ``perturbations`` mapping.
PERTURBATION_OPTIONS: tuple[str, ...] = (
    "disturbance",
    "disturbance_bound",
    "gust_steps",
    "model_mismatch",
    "action_noise",
    "observation_noise",
)

DisturbanceKind = Literal["none", "uniform", "gust"]
_KINDS: tuple[str, ...] = get_args(DisturbanceKind)


class StepDraws(NamedTuple):
    """One step's perturbation draws of one env (``(dim,)``) or a batch (``(N, dim)``); ``None`` where off.

    Attributes:
        action: Additive input noise ``(..., nu)``, in input units (already scaled).
        disturbance: The disturbance ``d`` ``(..., nd)``, in the units of the disturbed rates.
        observation: Additive observation noise ``(..., nx)``, in state units.
    """

    action: np.ndarray | None
    disturbance: np.ndarray | None
    observation: np.ndarray | None


def first_row(draws: StepDraws) -> StepDraws:
    """The draws of a batch of one env, unbatched (``(dim,)``), as the single env uses them."""
    return StepDraws(*(None if v is None else v[0] for v in draws))


#: What an env's ``perturbations`` argument may be: none, a mapping of option -> value, a :class:`Perturbations`.
PerturbationsArg = Union["Perturbations", Mapping[str, Any], None]


def with_env_option(env_kwargs: Mapping[str, Any], name: str, value: Any) -> dict[str, Any]:
    """``env_kwargs`` (``gym.make`` arguments) with the option ``name`` set to ``value``.

    A perturbation option (:data:`PERTURBATION_OPTIONS`) goes into the ``perturbations`` mapping
    (merged with the one ``env_kwargs`` holds); any other name is a keyword of its own. A sweep
    over an env option (``safe-nav sweep --param disturbance_bound``) sets it this way.
    """
    out = dict(env_kwargs)
    if name not in PERTURBATION_OPTIONS:
        out[name] = value
        return out
    given = out.get("perturbations")
    if isinstance(given, Perturbations):
        given = given.options()
    out["perturbations"] = {**dict(given or {}), name: value}
    return out


def nested_perturbations(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """``env_kwargs`` with every perturbation option given on its own moved into ``perturbations``.

    The migration of ``gym.make`` arguments written before the one ``perturbations`` argument:
    ``nested_perturbations({"speed": 1.2, "disturbance": "gust", "disturbance_bound": 0.1})`` is
    ``{"speed": 1.2, "perturbations": {"disturbance": "gust", "disturbance_bound": 0.1}}``.
    """
    out = {k: v for k, v in env_kwargs.items() if k not in PERTURBATION_OPTIONS}
    for name in PERTURBATION_OPTIONS:
        if name in env_kwargs:
            out = with_env_option(out, name, env_kwargs[name])
    return out


def merge_renamed_perturbations(perturbations: PerturbationsArg, renamed: Mapping[str, Any]) -> PerturbationsArg:
    """``perturbations`` with the options given as separate keywords (the env arguments before one release).

    An env took the six options as its own keyword arguments before ``perturbations``; each such
    keyword still works one release, with a ``DeprecationWarning`` naming the new form.

    Raises:
        TypeError: a keyword that is no perturbation option (as an unknown argument would).
        ValueError: an option given both ways.
    """
    if not renamed:
        return perturbations
    unknown = sorted(set(renamed) - set(PERTURBATION_OPTIONS))
    if unknown:
        raise TypeError(f"unexpected keyword argument(s) {unknown}")
    warnings.warn(
        f"passing {', '.join(sorted(renamed))} as separate env arguments is deprecated: "
        f"pass perturbations={dict(renamed)!r}",
        DeprecationWarning,
        stacklevel=4,
    )
    if perturbations is None:
        return dict(renamed)
    given = dict(perturbations) if isinstance(perturbations, Mapping) else perturbations.options()
    twice = sorted(set(given) & set(renamed))
    if twice:
        raise ValueError(f"{', '.join(twice)} given both in perturbations and as a separate argument")
    return {**given, **renamed}


def _observation_std(value: Any, task: TaskModel, high: Sequence[float] | None) -> tuple[float, ...]:
    """``observation_noise`` as one std per state coordinate; ``()`` when every std is zero (off).

    ``high``: the observation box's half-widths ``(nx,)``, each coordinate's largest std
    (:mod:`safe_nav_envs.ranges`); ``None``: no upper bound.
    """
    if isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool):
        one = check_nonnegative("observation_noise", value)
        stds = (one,) * task.nx
        names = ["observation_noise"] * task.nx
    else:
        arr = np.asarray(value, dtype=object)
        if arr.shape != (task.nx,):
            raise ValueError(
                f"observation_noise must be a float >= 0 or one per state coordinate {task.state_names} "
                f"(shape ({task.nx},)), got {value!r}"
            )
        names = [f"observation_noise[{i}]" for i in range(task.nx)]
        stds = tuple(check_nonnegative(n, v) for n, v in zip(names, arr.tolist(), strict=True))
    if high is not None:
        for name, std, coordinate, bound in zip(names, stds, task.state_names, high, strict=True):
            check_in_range(name, std, (0.0, float(bound)), f"the observation box's half-width of {coordinate!r}")
    return stds if any(s > 0 for s in stds) else ()


@dataclass(frozen=True)
class Perturbations:
    """The validated perturbation options of one env (see the module docstring); all off by default.

    Build it with :meth:`validated`, which raises ``ValueError`` naming every bad value.

    Attributes:
        disturbance: ``"none"``, ``"uniform"`` or ``"gust"``.
        disturbance_bound: The bound on ``||d||_2`` (``0.0`` when ``"none"``).
        gust_steps: Steps a gust is held (used by ``"gust"`` only).
        model_mismatch: Parameter name -> factor (empty: none).
        action_noise: Std of the input noise as a fraction of each input's half-range.
        observation_noise: Std per state coordinate, ``()`` when off.
    """

    disturbance: DisturbanceKind = "none"
    disturbance_bound: float = 0.0
    gust_steps: int = 10
    model_mismatch: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    action_noise: float = 0.0
    observation_noise: tuple[float, ...] = ()

    @classmethod
    def validated(
        cls,
        task: TaskModel,
        disturbance: str = "none",
        disturbance_bound: float = 0.0,
        gust_steps: int = 10,
        model_mismatch: Mapping[str, float] | None = None,
        action_noise: float = 0.0,
        observation_noise: float | Sequence[float] = 0.0,
        *,
        observation_high: Sequence[float] | None = None,
    ) -> Perturbations:
        """The options checked against ``task`` and the documented ranges (:mod:`safe_nav_envs.ranges`).

        Args:
            task: The nominal task model.
            disturbance: See the class attributes (and the module docstring) for these.
            disturbance_bound: In ``DISTURBANCE_BOUND_RANGE``.
            gust_steps: An int ``>= 1``.
            model_mismatch: Factors in ``MISMATCH_FACTOR_RANGE``.
            action_noise: In ``ACTION_NOISE_RANGE``.
            observation_noise: One std, or one per state coordinate.
            observation_high: The observation box's half-widths ``(nx,)``: each coordinate's
                largest ``observation_noise`` std (the env passes its box); ``None``: unbounded.

        Raises:
            ValueError: an unknown ``disturbance``; a negative or non-finite bound or noise, or
                one outside its documented range; a bound without a disturbance;
                ``gust_steps`` not an int >= 1; a disturbance on a task without
                ``disturbance_dims``; a mismatch the task refuses
                (:meth:`~safe_nav_envs.tasks.base.TaskModel.validate_mismatch`); an
                ``observation_noise`` of the wrong length.
        """
        if disturbance not in _KINDS:
            raise ValueError(f"disturbance must be one of {', '.join(map(repr, _KINDS))}, got {disturbance!r}")
        bound = check_in_range(
            "disturbance_bound",
            check_nonnegative("disturbance_bound", disturbance_bound),
            DISTURBANCE_BOUND_RANGE,
            "in the units of the disturbed state rates",
        )
        if disturbance == "none" and bound > 0:
            raise ValueError(
                f"disturbance_bound={disturbance_bound!r} has no effect with disturbance='none'; "
                "choose disturbance='uniform' or 'gust'"
            )
        if disturbance != "none" and not task.disturbance_dims:
            raise ValueError(f"{type(task).__name__} declares no disturbance_dims: it cannot take a disturbance")
        if isinstance(gust_steps, bool) or not isinstance(gust_steps, int | np.integer) or gust_steps < 1:
            raise ValueError(f"gust_steps must be an int >= 1, got {gust_steps!r}")
        factors = {} if model_mismatch is None else task.validate_mismatch(model_mismatch)
        return cls(
            disturbance=disturbance,  # type: ignore[arg-type]
            disturbance_bound=bound,
            gust_steps=int(gust_steps),
            model_mismatch=MappingProxyType(factors),
            action_noise=check_in_range(
                "action_noise",
                check_nonnegative("action_noise", action_noise),
                ACTION_NOISE_RANGE,
                "the std as a fraction of each input's half-range",
            ),
            observation_noise=_observation_std(observation_noise, task, observation_high),
        )

    @classmethod
    def of(
        cls,
        task: TaskModel,
        perturbations: PerturbationsArg = None,
        *,
        observation_high: Sequence[float] | None = None,
    ) -> Perturbations:
        """An env's ``perturbations`` argument, validated against ``task`` (:meth:`validated`).

        Args:
            task: The nominal task model.
            perturbations: ``None`` (none), a mapping of option name to value (the keys of
                :data:`PERTURBATION_OPTIONS`; what ``gym.make(..., perturbations={...})`` and the
                experiments' scenarios pass, JSON-friendly) or a :class:`Perturbations` (checked
                again against ``task``).
            observation_high: As in :meth:`validated`.

        Raises:
            ValueError: a key that is no option (the options named), a value :meth:`validated`
                refuses, or an argument that is none of the three.
        """
        if perturbations is None:
            options: dict[str, Any] = {}
        elif isinstance(perturbations, Perturbations):
            options = perturbations.options()
        elif isinstance(perturbations, Mapping):
            options = dict(perturbations)
            unknown = sorted(map(str, set(options) - set(PERTURBATION_OPTIONS)))
            if unknown:
                raise ValueError(
                    f"perturbations: unknown option(s) {unknown}; the options are {', '.join(PERTURBATION_OPTIONS)}"
                )
        else:
            raise ValueError(
                f"perturbations must be None, a mapping of {', '.join(PERTURBATION_OPTIONS)} or a Perturbations, "
                f"got {perturbations!r}"
            )
        return cls.validated(task, **options, observation_high=observation_high)

    def options(self) -> dict[str, Any]:
        """These options as the mapping :meth:`of` takes (every option; JSON-friendly values)."""
        out = {name: getattr(self, name) for name in PERTURBATION_OPTIONS}
        out["model_mismatch"] = dict(self.model_mismatch) or None
        out["observation_noise"] = self.observation_noise or 0.0
        return out

    @property
    def active(self) -> bool:
        """Whether any option is on (then the info carries ``true_state``, ``applied_action``, ``disturbance``)."""
        return self.random or bool(self.model_mismatch)

    @property
    def random(self) -> bool:
        """Whether any option draws random numbers (a disturbance, action or observation noise)."""
        return self.disturbance != "none" or self.action_noise > 0 or bool(self.observation_noise)

    def plant(self, task: TaskModel) -> TaskModel:
        """The model the env steps: ``task`` itself, or its mismatched copy."""
        return task.mismatched(self.model_mismatch) if self.model_mismatch else task


class NoiseStreams:
    """The perturbation draws of ``n`` envs, each from its own generator, spawned at each of its resets.

    At a reset of env ``i``, :meth:`restart` spawns one child of the env's ``np_random``
    (``Generator.spawn``: from its seed sequence, without advancing its stream, so the starts
    do not move) and draws from it, in this order: the reset observation's noise ``(nx,)``,
    then blocks of :attr:`BLOCK` steps, each ``(directions (BLOCK, nd), radii (BLOCK,),
    input noise (BLOCK, nu), observation noise (BLOCK, nx))``, standard normal but the radii
    (uniform in ``[0, 1)``); the next block when the episode's steps reach it. Every block
    holds every source whether it is on or not, so one source's sequence does not depend on
    which others are on (the uniform and the gust disturbance share the directions). Step
    ``k`` of an episode uses row ``k`` of the blocks: the uniform disturbance is
    ``direction_k * bound * radius_k^(1/nd)``, a gust starting at step ``k`` is
    ``direction_k * bound``. The values depend on the env's generator and the step alone, so
    the vector env (``n = N``, one batched gather per step) and the single env (``n = 1``)
    draw exactly alike.

    Args:
        perturbations: The envs' options (``perturbations.random``: else nothing needs drawing).
        task: The nominal task (input box, ``nx``, ``disturbance_dims``).
        n: Number of envs.
    """

    #: Steps per block of draws: one generator call per source and env every ``BLOCK`` steps.
    BLOCK: int = 64

    def __init__(self, perturbations: Perturbations, task: TaskModel, n: int) -> None:
        p = self.perturbations = perturbations
        self._action_std = p.action_noise * (task.u_high.numpy() - task.u_low.numpy()) / 2
        self._observation_std = np.asarray(p.observation_noise, dtype=np.float64)
        nx, nu, nd, b = task.nx, task.nu, len(task.disturbance_dims), self.BLOCK
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._started = np.zeros(n, dtype=bool)
        self._steps = np.zeros(n, dtype=np.int64)  # steps drawn in each env's episode
        self._directions = np.zeros((n, b, nd))
        self._radii = np.zeros((n, b))
        self._actions = np.zeros((n, b, nu))
        self._observations = np.zeros((n, b, nx))
        self._gust = np.zeros((n, nd))
        self._shapes = ((b, nd), (b, nu), (b, nx))
        self._nx, self._nd = nx, nd

    def unstarted(self, rows: np.ndarray) -> np.ndarray:
        """The envs of ``rows`` never restarted (stepped before any reset), as an int array."""
        return rows[~self._started[rows]]

    def restart(self, envs: Sequence[int], rngs: Sequence[np.random.Generator]) -> np.ndarray | None:
        """Start a new episode's draws for each env of ``envs`` from its ``np_random`` in ``rngs``.

        Returns:
            The reset observations' noise ``(len(envs), nx)``, or ``None`` when off.
        """
        first = np.zeros((len(envs), self._nx))
        for row, (i, rng) in enumerate(zip(envs, rngs, strict=True)):
            child = rng.spawn(1)[0]
            self._rngs[i] = child
            first[row] = child.standard_normal(self._nx)
            self._fill(i)
        self._steps[list(envs)] = 0
        self._started[list(envs)] = True
        return first * self._observation_std if self._observation_std.size else None

    def draw(self, rows: np.ndarray) -> StepDraws:
        """This step's draws of the envs ``rows`` (distinct, started), ``(len(rows), dim)`` each."""
        p = self.perturbations
        steps = self._steps[rows]
        at = steps % self.BLOCK
        for i in rows[(at == 0) & (steps > 0)]:
            self._fill(int(i))
        self._steps[rows] += 1
        action = self._actions[rows, at] * self._action_std if p.action_noise else None
        observation = self._observations[rows, at] * self._observation_std if self._observation_std.size else None
        disturbance = None
        if p.disturbance == "uniform":
            scale = p.disturbance_bound * self._radii[rows, at] ** (1.0 / self._nd)
            disturbance = _unit(self._directions[rows, at]) * scale[:, None]
        elif p.disturbance == "gust":
            starts = steps % p.gust_steps == 0
            self._gust[rows[starts]] = _unit(self._directions[rows[starts], at[starts]]) * p.disturbance_bound
            disturbance = self._gust[rows].copy()
        return StepDraws(action, disturbance, observation)

    def _fill(self, i: int) -> None:
        """Env ``i``'s next block of draws, from its episode's generator, in the documented order."""
        rng = self._rngs[i]
        assert rng is not None
        self._directions[i] = rng.standard_normal(self._shapes[0])  # normalised where used
        self._radii[i] = rng.random(self.BLOCK)
        self._actions[i] = rng.standard_normal(self._shapes[1])
        self._observations[i] = rng.standard_normal(self._shapes[2])


def _unit(normals: np.ndarray) -> np.ndarray:
    """Standard normal rows ``(m, nd)`` scaled to unit length: directions uniform on the sphere."""
    norms = np.sqrt(np.einsum("ij,ij->i", normals, normals))[:, None]
    return normals / np.maximum(norms, 1e-300)
