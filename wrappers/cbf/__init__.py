"""The gym-free CBF math: barriers and their higher-order conditions, their compiled evaluation, the QP filter.

Nothing here imports Gymnasium, ``safe_nav_envs`` or ``agents``: any
differentiable control-affine system given as torch functions ``f``, ``g`` works.

- :mod:`wrappers.cbf.barrier`: :class:`Barrier` and the HOCBF construction by autograd;
- :mod:`wrappers.cbf.conditions`: :class:`BarrierConditions`, the same conditions derived once
  with SymPy and compiled to straight-line code (the torch functions translated by
  :mod:`wrappers.cbf.symbolic`);
- :mod:`wrappers.cbf.qp`: the small box QP and its least-violation fallback;
- :mod:`wrappers.cbf.config`: :class:`SafetyFilterConfig`, the filter's settings;
- :mod:`wrappers.cbf.filter`: :class:`SafetyFilter`, the CBF-QP;
- :mod:`wrappers.cbf.robust`: :class:`Disturbance`, the additive disturbance ``D d`` and the robust /
  input-to-state-safe tightening of every condition (``SafetyFilterConfig.disturbance_bound``,
  ``iss_epsilon``);
- :mod:`wrappers.cbf.batch`: :class:`BatchSafetyFilter`, the same filter for ``N`` states per call
  (vector envs);
- :mod:`wrappers.cbf.model`: :class:`StepModel`, the one-step map a backup filter rolls out and
  verifies (the plant's own step, or an integrator of ``f, g``), and :func:`one_step_error`;
- :mod:`wrappers.cbf.backup`: :class:`BackupConditions`, the one certifier of a backup-set
  (implicit) CBF: conditions from a rollout of a backup controller, usable as
  ``SafetyFilter(..., conditions=BackupConditions(...))``, the certificate and the verification;
  its specification :class:`BackupSpec` (with :class:`ParameterBox`) lives in
  :mod:`wrappers.cbf.backup_spec`, one model's rollout in :mod:`wrappers.cbf.rollout`, the C source
  in :mod:`wrappers.cbf.native_source`, the drift of the disturbed backup trajectory in
  :mod:`wrappers.cbf.backup_drift`;
- :mod:`wrappers.cbf.backup_choice`: :class:`MultiBackupConditions`, several backups as one
  certifier (the union of their certified sets; the chosen backup's conditions, with hysteresis);
- :mod:`wrappers.cbf.compiler`: compiles the C kernels (the backup rollout, the exact QP) into a
  private per-user cache and loads a cached library only if its recorded sha256 matches.
"""

from typing import Any

from wrappers.cbf.backup import BackupConditions, deprecated_alias
from wrappers.cbf.backup_choice import MultiBackupConditions
from wrappers.cbf.backup_spec import BackupSpec, ParameterBox, ParameterCase
from wrappers.cbf.barrier import (
    Barrier,
    ClassK,
    Dynamics,
    affine_condition,
    affine_conditions,
    control_affine_rate,
    psi_sequence,
)
from wrappers.cbf.batch import BatchFilterResult, BatchSafetyFilter
from wrappers.cbf.conditions import Backend, BarrierConditions
from wrappers.cbf.filter import (
    ConditionEvaluator,
    FilterResult,
    NonFiniteConditionError,
    SafetyFilter,
    SafetyFilterConfig,
)
from wrappers.cbf.model import StepModel, one_step_error
from wrappers.cbf.robust import Disturbance

__all__ = [
    "Backend",
    "BackupConditions",
    "BackupSpec",
    "Barrier",
    "BarrierConditions",
    "BatchFilterResult",
    "BatchSafetyFilter",
    "ClassK",
    "ConditionEvaluator",
    "Disturbance",
    "Dynamics",
    "FilterResult",
    "MultiBackupConditions",
    "NonFiniteConditionError",
    "ParameterBox",
    "ParameterCase",
    "SafetyFilter",
    "SafetyFilterConfig",
    "StepModel",
    "affine_condition",
    "affine_conditions",
    "control_affine_rate",
    "one_step_error",
    "psi_sequence",
]


def __getattr__(name: str) -> Any:
    """Deprecated names (``BackupSpec``), with a ``DeprecationWarning``."""
    return deprecated_alias(__name__, name)
