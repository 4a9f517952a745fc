"""The animated episode: the frames it draws, and the GIF (slow tier: a whole episode drawn frame by frame)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from agents.harness.animation import animate_episode, rollout_frames


def test_the_frames_are_the_episode_and_mark_the_filters_interventions() -> None:
    plain = rollout_frames("random", "unicycle", seed=0, episode=3)
    filtered = rollout_frames("random-CBF", "unicycle", seed=0, episode=3)
    np.testing.assert_array_equal(plain.states[0], filtered.states[0])  # the same start
    assert plain.states.shape == (41, 3) and plain.intervened.shape == (40,) and not plain.intervened.any()
    assert plain.unsafe.any() and not filtered.unsafe.any()  # random input hits the obstacle, the filter holds
    assert filtered.intervened.any()


def test_a_filtered_method_or_a_bad_fps_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="give the unfiltered method"):
        animate_episode("SAC-CBF", "unicycle", tmp_path / "x.gif")
    with pytest.raises(ValueError, match="fps"):
        animate_episode("SAC", "unicycle", tmp_path / "x.gif", fps=0)


@pytest.mark.slow
def test_the_gif_has_one_frame_per_state(tmp_path: Path) -> None:
    path = animate_episode("random", "unicycle", tmp_path / "figures" / "episode.gif", episode=3)
    with Image.open(path) as gif:
        assert gif.n_frames == 41 and gif.size[0] > 300


def test_the_frames_are_the_evaluations_episode() -> None:
    """The animation runs the one episode loop: the evaluation's states, interventions and safety, to the bit."""
    from agents.harness.comparison import build
    from agents.harness.episodes import run_episode
    from agents.harness.methods import parse_method

    frames = rollout_frames("random-CBF", "unicycle", seed=0, episode=3)
    agent, env = build(parse_method("random-CBF"), "unicycle")
    record = run_episode(agent, env, 3, 0, record_trajectory=True)
    np.testing.assert_array_equal(frames.states, np.asarray(record.trajectory))
    assert int(frames.intervened.sum()) == record.interventions > 0
    assert bool(frames.unsafe.any()) == (not record.safe)
