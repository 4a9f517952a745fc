"""Gymnasium wrappers and the CBF safety filter; independent of ``safe_nav_envs`` and ``agents``."""

from wrappers.barrier import (
    Barrier,
    BarrierConditions,
    ClassK,
    Dynamics,
    affine_condition,
    affine_conditions,
    psi_sequence,
)
from wrappers.cbf import CBFSafetyFilter, StateFn
from wrappers.filter import FilterResult, SafetyFilter, SafetyFilterConfig
from wrappers.rl import (
    EpisodeSuccess,
    GoalProgressReward,
    NormalizeAction,
    ObservationShaping,
    ShapedObservation,
    denormalize_action,
    normalize_action,
)

__all__ = [
    "Barrier",
    "BarrierConditions",
    "CBFSafetyFilter",
    "ClassK",
    "Dynamics",
    "EpisodeSuccess",
    "FilterResult",
    "GoalProgressReward",
    "NormalizeAction",
    "ObservationShaping",
    "SafetyFilter",
    "SafetyFilterConfig",
    "ShapedObservation",
    "StateFn",
    "affine_condition",
    "affine_conditions",
    "denormalize_action",
    "normalize_action",
    "psi_sequence",
]
