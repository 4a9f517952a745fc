"""Gymnasium wrappers and the CBF safety filter; independent of ``safe_nav_envs`` and ``agents``.

The gym-free CBF math lives in :mod:`wrappers.cbf`; the Gymnasium wrappers beside it are
:class:`CBFSafetyFilter` (:mod:`wrappers.safety_filter`), its batched twin for vector envs
:class:`VectorCBFSafetyFilter` (:mod:`wrappers.vector_safety_filter`), the RL shaping of
:mod:`wrappers.rl` and its vector-env forms (:mod:`wrappers.rl_vector`). :mod:`wrappers.sb3`
(SB3 on a Gymnasium vector env: ``SB3VecEnv``, ``VectorMonitor``) imports Stable-Baselines3, so
it is not imported here.
"""

from typing import Any

from wrappers.cbf import (
    BackupConditions,
    BackupSpec,
    Barrier,
    BarrierConditions,
    BatchFilterResult,
    BatchSafetyFilter,
    ClassK,
    Disturbance,
    Dynamics,
    FilterResult,
    MultiBackupConditions,
    NonFiniteConditionError,
    ParameterBox,
    ParameterCase,
    SafetyFilter,
    SafetyFilterConfig,
    StepModel,
    affine_condition,
    affine_conditions,
    one_step_error,
    psi_sequence,
)
from wrappers.cbf.backup import deprecated_alias
from wrappers.rl import (
    EpisodeSuccess,
    GoalProgressReward,
    NormalizeAction,
    ObservationShaping,
    ShapedObservation,
    denormalize_action,
    goal_progress,
    normalize_action,
    running_success,
)
from wrappers.rl_vector import (
    VectorEpisodeSuccess,
    VectorGoalProgressReward,
    VectorNormalizeAction,
    VectorShapedObservation,
)
from wrappers.safety_filter import CBFSafetyFilter, StateFn
from wrappers.vector_safety_filter import VectorCBFSafetyFilter, VectorStateFn

__all__ = [
    "BackupConditions",
    "BackupSpec",
    "Barrier",
    "BarrierConditions",
    "BatchFilterResult",
    "BatchSafetyFilter",
    "CBFSafetyFilter",
    "ClassK",
    "Disturbance",
    "Dynamics",
    "EpisodeSuccess",
    "FilterResult",
    "GoalProgressReward",
    "MultiBackupConditions",
    "NonFiniteConditionError",
    "NormalizeAction",
    "ObservationShaping",
    "ParameterBox",
    "ParameterCase",
    "SafetyFilter",
    "SafetyFilterConfig",
    "ShapedObservation",
    "StateFn",
    "StepModel",
    "VectorCBFSafetyFilter",
    "VectorEpisodeSuccess",
    "VectorGoalProgressReward",
    "VectorNormalizeAction",
    "VectorShapedObservation",
    "VectorStateFn",
    "affine_condition",
    "affine_conditions",
    "denormalize_action",
    "goal_progress",
    "normalize_action",
    "one_step_error",
    "psi_sequence",
    "running_success",
]


def __getattr__(name: str) -> Any:
    """Deprecated names (``BackupSpec``), with a ``DeprecationWarning``."""
    return deprecated_alias(__name__, name)
