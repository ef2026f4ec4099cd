"""Pictures of trials (dqjax.rendering): frames that show the arm, move with it, draw the paths,
and files that hold them. Rendered with MuJoCo's offscreen renderer on this machine (EGL: Mesa's
software renderer on a CPU-only machine), at small sizes."""

from __future__ import annotations

import numpy as np
import pytest

import dqjax
from dqjax import rendering

CHAIN = dqjax.panda()
READY = np.array([0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.8])
SIZE = dict(width=128, height=96)


def _sweep_q(n: int = 3) -> np.ndarray:
    q = np.repeat(READY[None], n, axis=0)
    q[:, 0] = np.linspace(-0.8, 0.8, n)  # the whole arm turns about its base
    return q


@pytest.fixture(scope="module")
def moving_frames():
    try:
        return rendering.frames(CHAIN, _sweep_q(), paths=False, **SIZE)
    except rendering.RenderingUnavailable as exc:  # no OpenGL on this machine: say why
        pytest.skip(str(exc))


def test_frames_show_the_arm_and_it_moves(moving_frames):
    f = moving_frames
    assert f.shape == (3, 96, 128, 3) and f.dtype == np.uint8
    for image in f:  # not blank: floor, sky and arm
        assert image.std() > 10.0
    moved = np.abs(f[0].astype(int) - f[-1].astype(int)).mean(axis=-1)
    assert (moved > 30).mean() > 0.01  # a visible share of the pixels changed
    # the same configuration twice gives the same picture (the change is the arm's motion)
    still = rendering.frames(CHAIN, np.repeat(READY[None], 2, axis=0), paths=False, **SIZE)
    assert np.array_equal(still[0], still[1])


def test_paths_are_drawn_and_files_hold_the_frames(moving_frames, tmp_path):
    from PIL import Image

    q = _sweep_q(2)
    pose = np.asarray(dqjax.forward_kinematics(CHAIN, q[-1]))
    with_paths = rendering.frames(CHAIN, q, goal=pose, camera="front", **SIZE)
    without = rendering.frames(CHAIN, q, camera="front", paths=False, **SIZE)
    assert not np.array_equal(with_paths[-1], without[-1])
    paths = rendering.trial_paths(CHAIN, q, pose)
    assert set(paths) == {"flange", "screw", "line"}
    np.testing.assert_allclose(paths["screw"][[0, -1]], paths["flange"][[0, -1]], atol=1e-6)
    np.testing.assert_allclose(paths["line"][[0, -1]], paths["flange"][[0, -1]], atol=1e-6)
    gif = rendering.render(CHAIN, q, tmp_path / "t.gif", paths=False, **SIZE)
    with Image.open(gif) as im:
        assert im.n_frames == 2 and im.size == (128, 96)


def test_frames_follow_the_trial_clock():
    t = np.linspace(0.0, 2.0, 201)
    idx = rendering._frame_indices(201, t, fps=10, speed=1.0, max_frames=500)
    assert len(idx) == 21 and idx[0] == 0 and idx[-1] == 200
    assert len(rendering._frame_indices(201, t, fps=10, speed=2.0, max_frames=500)) == 11
    assert len(rendering._frame_indices(201, None, fps=10, speed=1.0, max_frames=50)) == 50


def test_bad_input_is_refused_by_name():
    with pytest.raises(ValueError, match="q must be a joint trajectory of shape"):
        rendering.frames(CHAIN, np.zeros((3, 6)))
    with pytest.raises(ValueError, match="NaN"):
        rendering.frames(CHAIN, np.full((2, 7), np.nan))
    with pytest.raises(ValueError, match="goal must have shape"):
        rendering.trial_paths(CHAIN, np.zeros((2, 7)), np.zeros(7))
    with pytest.raises(ValueError, match=".gif or .mp4"):
        rendering.render(CHAIN, np.zeros((2, 7)), "x.png")
    with pytest.raises(ValueError, match="t must have shape"):
        rendering.frames(CHAIN, np.zeros((2, 7)), t=np.zeros(3))
