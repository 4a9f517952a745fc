"""Gymnasium wrappers and the CBF safety filter; independent of ``safe_nav_envs`` and ``agents``."""

from wrappers.barrier import Barrier, ClassK, Dynamics, affine_condition, psi_sequence
from wrappers.rl import (
    EpisodeSuccess,
    NormalizeAction,
    ObservationShaping,
    ShapedObservation,
    denormalize_action,
    normalize_action,
)

__all__ = ["Barrier", "ClassK", "Dynamics", "affine_condition", "psi_sequence"]
__all__ += [
    "EpisodeSuccess",
    "NormalizeAction",
    "ObservationShaping",
    "ShapedObservation",
    "denormalize_action",
    "normalize_action",
]
