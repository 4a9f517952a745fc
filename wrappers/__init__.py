"""Gymnasium wrappers and the CBF safety filter; independent of ``safe_nav_envs`` and ``agents``."""

from wrappers.barrier import Barrier, ClassK, Dynamics, affine_condition, psi_sequence

__all__ = ["Barrier", "ClassK", "Dynamics", "affine_condition", "psi_sequence"]
