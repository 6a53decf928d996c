"""Rendering: offscreen frames of an episode (mujoco.Renderer), mp4 / PNG strip, path plots.

Offscreen GL needs EGL or OSMesa (`MUJOCO_GL=egl` or `MUJOCO_GL=osmesa`; on Debian
`apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6`). Where none works,
`gl_available()` is False and `render_frames` raises RuntimeError saying so.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from envs import sawyer
from lfd_common.io import save_palette_png

NO_GL_MESSAGE = ("offscreen rendering needs OpenGL through EGL or OSMesa: set MUJOCO_GL=egl (or osmesa) and "
                 "install libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6")


def _try_renderer(width: int, height: int) -> str:
    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>")
        r = mujoco.Renderer(m, height, width)
        r.close()
        return ""
    except Exception as e:  # no display, no EGL/OSMesa library, ...
        return f"{type(e).__name__}: {e}"


def gl_available(width: int = 64, height: int = 48) -> tuple[bool, str]:
    """(True, "") when an offscreen mujoco.Renderer can be made here, else (False, reason).

    Where mujoco was imported before MUJOCO_GL was set (so it chose GLFW) on a machine without a
    display, EGL is tried as a fallback.
    """
    if not os.environ.get("DISPLAY") and os.environ.get("MUJOCO_GL", "egl") == "egl":
        try:  # the GL backends import only where their native library exists, hence inside the try
            from mujoco.rendering.classic import gl_context

            if "glfw" in getattr(gl_context.GLContext, "__module__", ""):
                from mujoco.egl import GLContext

                gl_context.GLContext = GLContext
        except Exception:  # keep the default context; the attempt below reports the error
            pass
    err = _try_renderer(width, height)
    if err:
        return False, f"{NO_GL_MESSAGE} ({err}; MUJOCO_GL={os.environ.get('MUJOCO_GL')!r})"
    return True, ""


def render_frames(scene: str | mujoco.MjModel, qpos: np.ndarray, goal: np.ndarray | None = None, *,
                  width: int = 320, height: int = 240, camera: str = "front") -> np.ndarray:
    """RGB frames [T, H, W, 3] uint8 of the scene at the full qpos [T, nq] (goal marker [T, 3])."""
    m = sawyer.load_model(scene) if isinstance(scene, str) else scene
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != m.nq:
        raise ValueError(f"qpos: expected shape [T, {m.nq}], got {list(qpos.shape)}")
    ok, why = gl_available()
    if not ok:
        raise RuntimeError(why)
    d = mujoco.MjData(m)
    frames = []
    with mujoco.Renderer(m, height, width) as r:
        for t in range(qpos.shape[0]):
            d.qpos[:] = qpos[t]
            if goal is not None and m.nmocap:
                d.mocap_pos[0] = goal[t]
            mujoco.mj_forward(m, d)
            r.update_scene(d, camera=camera)
            frames.append(r.render().copy())
    return np.stack(frames)


def save_mp4(frames: np.ndarray, path: str | os.PathLike, fps: float = 20.0) -> Path:
    """Write frames [T, H, W, 3] as an mp4 (imageio + imageio-ffmpeg: the `render` extra)."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (ships its own ffmpeg binary)
    except ImportError:
        raise RuntimeError("writing mp4 needs imageio and imageio-ffmpeg: pip install -e '.[render]' "
                           "(or use save_strip for PNGs)") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
    return path


def save_strip(frames: np.ndarray, path: str | os.PathLike, n: int = 6) -> Path:
    """Write `n` evenly spaced frames side by side as one RGB PNG (imageio: the `render` extra)."""
    try:
        import imageio.v2 as imageio
    except ImportError:
        raise RuntimeError("writing a PNG strip needs imageio: pip install -e '.[render]'") from None

    idx = np.linspace(0, len(frames) - 1, min(n, len(frames))).round().astype(int)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, np.concatenate([frames[i] for i in idx], axis=1))
    return path


def plot_ee_path(ee_pos: np.ndarray, goal: np.ndarray, path: str | os.PathLike, *, dt: float = 0.025,
                 title: str = "end-effector path", length: int | None = None) -> Path:
    """Plot the end-effector path with the goal and its change (top view + x/y/z over time).

    Args:
      ee_pos: [T, 3] or [N, T, 3] end-effector positions.
      goal: the goals, same leading shape: the plot marks where each goal changes.
      length: plot only the first `length` steps.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ee = np.asarray(ee_pos)[None] if np.ndim(ee_pos) == 2 else np.asarray(ee_pos)
    gl = np.asarray(goal)[None] if np.ndim(goal) == 2 else np.asarray(goal)
    if ee.shape != gl.shape or ee.shape[-1] != 3:
        raise ValueError(f"ee_pos, goal: expected equal shapes [(N,) T, 3], got {list(ee.shape)}, {list(gl.shape)}")
    if length is not None:
        ee, gl = ee[:, :length], gl[:, :length]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.5))
    t = np.arange(ee.shape[1]) * dt
    for i in range(ee.shape[0]):
        c = f"C{i % 10}"
        ax0.plot(ee[i, :, 1], ee[i, :, 0], color=c, lw=1.5, label="end effector" if i == 0 else None)
        ax0.plot(ee[i, 0, 1], ee[i, 0, 0], "o", color=c, ms=4)
        change = np.nonzero(np.linalg.norm(np.diff(gl[i], axis=0), axis=1) > 1e-6)[0]
        ax0.plot(gl[i, 0, 1], gl[i, 0, 0], "x", color=c, ms=9, mew=2, label="first goal" if i == 0 else None)
        if change.size:
            k = change[0] + 1
            ax0.plot(gl[i, -1, 1], gl[i, -1, 0], "*", color=c, ms=12, label="new goal" if i == 0 else None)
            ax0.plot(ee[i, k, 1], ee[i, k, 0], "s", color=c, mfc="none", ms=7,
                     label="position at the change" if i == 0 else None)
        for j, lab in enumerate("xyz"):
            ax1.plot(t, ee[i, :, j], color=f"C{j}", lw=1.2, alpha=0.8, label=lab if i == 0 else None)
            ax1.plot(t, gl[i, :, j], color=f"C{j}", lw=0.8, ls="--", alpha=0.8,
                     label=f"goal {lab}" if i == 0 else None)
        if change.size:
            ax1.axvline((change[0] + 1) * dt, color="k", lw=0.6, ls=":")
    ax0.set_xlabel("y (m)")
    ax0.set_ylabel("x (m)")
    ax0.invert_xaxis()
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set_title("top view")
    ax0.legend(fontsize=8, loc="best")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel("position (m)")
    ax1.set_title("coordinates (dotted line: goal change)")
    ax1.legend(fontsize=7, ncol=2, loc="best")
    fig.suptitle(title)
    fig.tight_layout()
    path = save_palette_png(fig, path, dpi=110)  # makes the parent folder
    plt.close(fig)
    return path
