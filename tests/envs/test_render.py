"""Offscreen frames (skipped where no GL), mp4/PNG writing, and the end-effector path plot."""

from __future__ import annotations

import numpy as np
import pytest

from envs import render, sawyer

GL_OK, GL_WHY = render.gl_available()


@pytest.mark.skipif(not GL_OK, reason=f"no offscreen OpenGL: {GL_WHY}")
def test_frames_show_the_arm_moving(tmp_path):
    m = sawyer.load_model("pick_place")
    T = 4
    qpos = np.tile(m.key_qpos[0], (T, 1))
    qpos[:, 0] = np.linspace(-0.8, 0.8, T)  # swing the base joint
    frames = render.render_frames(m, qpos, np.tile([0.6, 0.2, 0.03], (T, 1)), width=160, height=120)
    assert frames.shape == (T, 120, 160, 3) and frames.dtype == np.uint8
    assert frames.std() > 5  # not blank
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 1  # the arm moved
    strip = render.save_strip(frames, tmp_path / "strip.png", n=3)
    import imageio.v2 as imageio
    assert imageio.imread(strip).shape == (120, 3 * 160, 3)
    mp4 = render.save_mp4(frames, tmp_path / "ep.mp4", fps=10)
    assert mp4.stat().st_size > 1000


def test_render_rejects_wrong_qpos():
    with pytest.raises(ValueError, match="qpos"):
        render.render_frames("reach", np.zeros((3, 5)))


def test_path_plot_png(tmp_path):
    t = np.linspace(0, 1, 50)[:, None]
    ee = np.array([0.45, 0.16, 0.13]) + t * np.array([0.2, -0.3, 0.05])
    goal = np.where(t < 0.5, [0.6, 0.0, 0.2], [0.7, -0.2, 0.15])
    path = render.plot_ee_path(ee, goal, tmp_path / "p.png", title="test")
    import imageio.v2 as imageio
    img = imageio.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.std() > 5
    with pytest.raises(ValueError, match="ee_pos"):
        render.plot_ee_path(ee, goal[:10], tmp_path / "q.png")
