"""The one backup specification of a backup-set CBF: :class:`BackupSpec`, with its :class:`ParameterBox`.

A :class:`BackupSpec` is everything :class:`~wrappers.cbf.backup.BackupConditions` (the one
certifier) needs besides the input box: the backup controller, the safety constraints, the backup
set, the model it rolls them out on (a :class:`~wrappers.cbf.model.StepModel`: the plant's own
step, or an integrator of ``f, g``), the horizon, the sampling, the conditions' form and gain, the
margins, a bound on how far the plant's step may be from the model's, and a box of parameters the
certificate must hold for (Gurriet et al. 2020; Chen, Jankovic, Santillo, Ames 2021; the
construction and its guarantees are in :mod:`wrappers.cbf.backup`).
"""

from __future__ import annotations

import functools
import itertools
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Literal, NamedTuple

import numpy as np
from torch import Tensor

from wrappers.cbf.checks import finite_number, finite_positive, positive_int
from wrappers.cbf.model import StepModel

__all__ = ["BackupSpec", "ConditionForm", "ParameterBox", "ParameterCase"]

#: The form of the conditions the QP imposes (the verification is discrete-time either way):
#: ``"continuous"``: ``dh/dx (f + g u) >= -alpha h`` (needs ``f, g``); ``"discrete"``:
#: ``h(F(x, u)) >= (1 - gamma) h(x)``, linearised in ``u`` at the nominal input (Agrawal and Sreenath,
#: RSS 2017); ``"auto"``: continuous when the model has ``f, g``, else discrete.
ConditionForm = Literal["auto", "continuous", "discrete"]


@dataclass(frozen=True)
class ParameterBox:
    """Model parameters known only to lie in a box, ``low[name] <= p[name] <= high[name]``.

    The certificate is evaluated at :meth:`points` (a grid of ``grid`` values per parameter, the
    box's vertices for ``grid = 2``) and holds where it holds at every one of them; what that
    guarantees between the points is said in :mod:`wrappers.cbf.backup` (DECISIONS.md#parameter-box).

    Attributes:
        low: Parameter name -> lower end (the units of the model's parameter, or a factor on it:
            whatever ``BackupSpec.at_parameters`` takes).
        high: The same names -> upper end, ``>= low``.
        grid: Values per parameter, ``>= 2`` (the ends, and ``grid - 2`` evenly spaced between).

    Raises:
        ValueError: no parameter, names that differ between ``low`` and ``high``, a non-finite
            end, an inverted box (``low > high``) or ``grid < 2``.
    """

    low: Mapping[str, float]
    high: Mapping[str, float]
    grid: int = 2

    def __post_init__(self) -> None:
        if not isinstance(self.low, Mapping) or not isinstance(self.high, Mapping):
            raise ValueError("ParameterBox low and high must be mappings parameter name -> value")
        if not self.low:
            raise ValueError("ParameterBox needs at least one parameter; use parameters=None for none")
        if set(self.low) != set(self.high):
            names = (sorted(map(str, self.low)), sorted(map(str, self.high)))
            raise ValueError(f"ParameterBox low and high must name the same parameters, got {names[0]} and {names[1]}")
        low = {str(k): finite_number(f"ParameterBox.low[{k!r}]", v) for k, v in self.low.items()}
        high = {k: finite_number(f"ParameterBox.high[{k!r}]", self.high[k]) for k in low}
        for k in low:
            if low[k] > high[k]:
                raise ValueError(f"ParameterBox is inverted for {k!r}: low {low[k]} > high {high[k]}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        if isinstance(self.grid, bool) or not isinstance(self.grid, int) or self.grid < 2:
            raise ValueError(f"ParameterBox.grid must be an int >= 2, got {self.grid!r}")

    @property
    def names(self) -> tuple[str, ...]:
        """The parameters, in ``low``'s order."""
        return tuple(self.low)

    def points(self) -> list[dict[str, float]]:
        """The grid's points (``grid ** k`` for ``k`` parameters; a degenerate axis gives one value), each a dict."""
        axes = []
        for name in self.names:
            lo, hi = self.low[name], self.high[name]
            axes.append([lo] if lo == hi else [float(v) for v in np.linspace(lo, hi, self.grid)])
        return [dict(zip(self.names, values, strict=True)) for values in itertools.product(*axes)]


class ParameterCase(NamedTuple):
    """What changes with the parameters: the model the backup is rolled out on and, optionally, the backup set.

    Attributes:
        model: The :class:`~wrappers.cbf.model.StepModel` at these parameters (same ``dt``).
        terminal: The backup set ``h_S`` at these parameters (it may move with them, e.g. the
            equilibrium of a hover), or ``None`` for the spec's ``terminal``.
    """

    model: StepModel
    terminal: Callable[[Tensor], Tensor] | None = None


#: :attr:`BackupSpec.tightening`'s default, in the units of ``l`` (why this value: its docstring).
_DEFAULT_TIGHTENING = 1e-9


@dataclass(frozen=True)
class BackupSpec:
    """A backup controller, its backup set, the safety constraints, the model, the horizon and the margins.

    Attributes:
        controller: Backup controller ``pi_b``, batch-first torch ``(..., nx) -> (..., nu)``; smooth
            (its derivative enters the sensitivity) and inside the input box (it is not clipped in
            the rollout: a clip would make the gradient vanish). The filter applies it as is, also
            when the model's parameters are uncertain.
        safety: Safety constraints ``l``, ``(..., nx) -> (..., nc)`` or ``(...)`` (one constraint);
            ``l(x) >= 0`` is safe, in the constraints' own units (m for a distance).
        terminal: The backup set ``S = {h_S >= 0}``, ``(..., nx) -> (...)`` or ``(..., nt)`` (all
            ``>= 0`` in ``S``); forward invariant under ``pi_b`` on the model and inside ``{l >= 0}``.
        dt: The model's step in s, ``> 0``; equal to ``model.dt`` when a model is given.
        steps: Rollout length; the horizon is ``T = steps * dt`` s. ``>= 1``.
        sample_every: Every ``sample_every``-th rollout step ``k`` gives one implicit barrier per
            constraint; ``1 <= sample_every <= steps``.
        alpha: Linear class-K gain in 1/s of the continuous conditions ``h_dot >= -alpha h``, ``> 0``.
        tightening: The backup tightening ``h - tightening`` of every implicit barrier and of the
            certificate, in the units of ``l`` and ``h_S``, ``>= 0``. The default ``1e-9`` absorbs the last
            bits by which the compiled step (SymPy rearranges the expressions) and the plant's own arithmetic
            differ: at an unstable point on the certified set's edge a one-ulp difference is never
            recovered. Raise it for what else the model misses (a float32 observation: ~1e-7 of the
            state's scale).
        model: The one-step map the backup is rolled out on and inputs are verified with
            (:class:`~wrappers.cbf.model.StepModel`): the plant's own step makes the guarantee the
            plant's. ``None``: the explicit Euler step of the ``f, g`` given beside the spec
            (:class:`~wrappers.cbf.backup.BackupConditions`).
        conditions: The QP's conditions (:data:`ConditionForm`); ``"continuous"`` needs ``f, g``.
        gamma: Gain of the discrete conditions, ``0 < gamma <= 1``; ``None``: ``min(1, alpha dt)``.
        step_error: A bound ``e (nx,)`` (state units) on ``|plant step - model step|`` per coordinate,
            e.g. from :func:`~wrappers.cbf.model.one_step_error` when only ``f, g`` are known and
            the plant integrates them otherwise; folded into the robust tightening as a
            disturbance of every step (:mod:`wrappers.cbf.robust`). ``None``: the model is the plant.
        parameters: A :class:`ParameterBox` the certificate must hold for; needs ``at_parameters``.
        at_parameters: ``point -> ParameterCase``: the model (and backup set) at a point of the box.
        margin: Deprecated keyword for ``tightening`` (kept one release, with a ``DeprecationWarning``;
            reading ``spec.margin`` warns too).

    Raises:
        ValueError: a non-callable function, a bad number, ``sample_every > steps``, ``dt`` different
            from ``model.dt``, an unknown ``conditions``, ``"continuous"`` with a model without
            ``f, g``, ``gamma`` outside ``(0, 1]``, a ``step_error`` with a negative or non-finite
            entry, or only one of ``parameters`` and ``at_parameters``.
    """

    controller: Callable[[Tensor], Tensor]
    safety: Callable[[Tensor], Tensor]
    terminal: Callable[[Tensor], Tensor]
    dt: float
    steps: int
    sample_every: int = 1
    alpha: float = 5.0
    tightening: float = _DEFAULT_TIGHTENING
    model: StepModel | None = None
    conditions: ConditionForm = "auto"
    gamma: float | None = None
    step_error: Sequence[float] | None = field(default=None)
    parameters: ParameterBox | None = None
    at_parameters: Callable[[Mapping[str, float]], ParameterCase] | None = None

    def __post_init__(self) -> None:
        for name in ("controller", "safety", "terminal"):
            if not callable(getattr(self, name)):
                raise ValueError(f"{name} must be a callable on torch states (..., nx), got {getattr(self, name)!r}")
        object.__setattr__(self, "dt", finite_positive("dt", self.dt))
        object.__setattr__(self, "steps", positive_int("steps", self.steps))
        object.__setattr__(self, "sample_every", positive_int("sample_every", self.sample_every))
        if self.sample_every > self.steps:
            raise ValueError(f"sample_every must be <= steps ({self.steps}), got {self.sample_every}")
        object.__setattr__(self, "alpha", finite_positive("alpha", self.alpha))
        object.__setattr__(self, "tightening", finite_positive("tightening", self.tightening, allow_zero=True))
        if self.model is not None:
            if not isinstance(self.model, StepModel):
                raise ValueError(f"model must be a StepModel, got {type(self.model).__name__}")
            if not math.isclose(self.model.dt, self.dt, rel_tol=0, abs_tol=1e-12):
                raise ValueError(f"dt ({self.dt}) must equal model.dt ({self.model.dt})")
        if self.conditions not in ("auto", "continuous", "discrete"):
            raise ValueError(f"conditions must be 'auto', 'continuous' or 'discrete', got {self.conditions!r}")
        if self.conditions == "continuous" and self.model is not None and not self.model.continuous:
            raise ValueError("conditions='continuous' needs a model with f and g (StepModel.from_step(..., f=, g=))")
        if self.gamma is not None:
            gamma = finite_positive("gamma", self.gamma)
            if gamma > 1:
                raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
            object.__setattr__(self, "gamma", gamma)
        if self.step_error is not None:
            err = np.asarray(self.step_error, dtype=np.float64).reshape(-1)
            if err.size == 0 or not np.all(np.isfinite(err)) or np.any(err < 0):
                raise ValueError(f"step_error must hold finite entries >= 0 (one per state), got {self.step_error!r}")
            object.__setattr__(self, "step_error", tuple(float(v) for v in err))
        if (self.parameters is None) != (self.at_parameters is None):
            raise ValueError("pass parameters (a ParameterBox) and at_parameters (point -> ParameterCase) together")
        if self.parameters is not None and not isinstance(self.parameters, ParameterBox):
            raise ValueError(f"parameters must be a ParameterBox, got {type(self.parameters).__name__}")
        if self.at_parameters is not None and not callable(self.at_parameters):
            raise ValueError(f"at_parameters must be a callable point -> ParameterCase, got {self.at_parameters!r}")

    @property
    def margin(self) -> float:
        """Deprecated: the old name of :attr:`tightening` (read with a ``DeprecationWarning``)."""
        warnings.warn("BackupSpec.margin is deprecated: read tightening", DeprecationWarning, stacklevel=2)
        return self.tightening

    @property
    def horizon(self) -> float:
        """``T = steps * dt`` in s."""
        return self.steps * self.dt

    @property
    def sample_steps(self) -> tuple[int, ...]:
        """The rollout steps ``k_j`` whose constraints become barriers."""
        return tuple(range(self.sample_every, self.steps + 1, self.sample_every))

    @property
    def discrete_gamma(self) -> float:
        """The discrete conditions' gain: ``gamma``, else ``min(1, alpha dt)``."""
        return self.gamma if self.gamma is not None else min(1.0, self.alpha * self.dt)

    def condition_form(self, continuous_known: bool) -> Literal["continuous", "discrete"]:
        """The form in use: ``conditions``, ``"auto"`` resolved by whether ``f, g`` are known.

        Raises:
            ValueError: ``"continuous"`` without ``f, g``.
        """
        if self.conditions == "continuous" and not continuous_known:
            raise ValueError("conditions='continuous' needs the continuous-time f and g")
        if self.conditions == "auto":
            return "continuous" if continuous_known else "discrete"
        return self.conditions

    def cases(self, model: StepModel) -> list[tuple[dict[str, float], ParameterCase]]:
        """``(point, case)`` of every point of :attr:`parameters` (one ``({}, (model, None))`` without a box).

        Raises:
            ValueError: ``at_parameters`` returns something other than a :class:`ParameterCase` of a
                model with the spec's ``dt`` (the message names the point).
        """
        if self.parameters is None or self.at_parameters is None:
            return [({}, ParameterCase(model, None))]
        out = []
        for point in self.parameters.points():
            case = self.at_parameters(dict(point))
            if not isinstance(case, ParameterCase) or not isinstance(case.model, StepModel):
                raise ValueError(f"at_parameters({point}) must return a ParameterCase(model, terminal), got {case!r}")
            if not math.isclose(case.model.dt, self.dt, rel_tol=0, abs_tol=1e-12):
                raise ValueError(f"at_parameters({point}): the model's dt {case.model.dt} differs from dt {self.dt}")
            if case.terminal is not None and not callable(case.terminal):
                raise ValueError(f"at_parameters({point}): terminal must be callable or None, got {case.terminal!r}")
            out.append((point, case))
        return out


_dataclass_init = BackupSpec.__init__


@functools.wraps(_dataclass_init)
def _init_with_old_names(self: BackupSpec, *args: Any, margin: float | None = None, **kwargs: Any) -> None:
    """The dataclass's ``__init__``, also taking ``margin`` (the old name of ``tightening``) with a warning."""
    if margin is not None:
        warnings.warn("BackupSpec(margin=...) is deprecated: pass tightening=", DeprecationWarning, stacklevel=2)
        if "tightening" in kwargs or len(args) > _TIGHTENING_POSITION:
            raise ValueError("pass tightening, not also its deprecated name margin")
        kwargs["tightening"] = margin
    _dataclass_init(self, *args, **kwargs)


#: ``tightening``'s position among ``BackupSpec``'s positional arguments.
_TIGHTENING_POSITION = [f.name for f in fields(BackupSpec)].index("tightening")
BackupSpec.__init__ = _init_with_old_names  # type: ignore[method-assign]
