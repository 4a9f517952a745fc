"""Records: what identifies a run for resuming."""

from __future__ import annotations

import gymnasium as gym

from agents.harness.records import describe
from wrappers import CBFSafetyFilter


def test_env_description_names_the_filter() -> None:
    """A resume must not mix records of two filters that differ only by a default argument."""
    default = describe(CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0")))
    paper = describe(CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0", barrier_form="paper")))
    assert "barrier_form=backup" in default and "filter_config=SafetyFilterConfig(" in default
    assert default != paper
