"""The adaptation plot's palette PNG against matplotlib's own RGBA render of the same figure."""

import io

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from PIL import Image  # noqa: E402

from experiments.plot import plot_adaptation  # noqa: E402
from lfd_common.io import save_palette_png  # noqa: E402


def _line_figure():
    fig, ax = plt.subplots(figsize=(3, 2))
    t = np.linspace(0, 1, 50)
    for c in ("tab:green", "tab:red", "tab:blue", "0.4"):
        ax.plot(t, np.sin(6 * t + len(c)), color=c)
    return fig


def test_palette_png_keeps_the_render(tmp_path):
    fig = _line_figure()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    buf.seek(0)
    reference = np.asarray(Image.open(buf).convert("RGB"), dtype=float)
    path = save_palette_png(fig, tmp_path / "f.png", dpi=80)
    plt.close(fig)
    written = Image.open(path)
    assert written.mode == "P" and len(written.getcolors(maxcolors=1 << 16)) <= 256
    got = np.asarray(written.convert("RGB"), dtype=float)
    assert got.shape == reference.shape
    assert np.abs(got - reference).mean() < 2.0  # of 255: the antialiased edges move a little
    # the lines' own colours survive exactly
    for c in ("tab:green", "tab:red"):
        rgb = np.round(255 * np.array(matplotlib.colors.to_rgb(c)))
        assert (np.abs(reference - rgb).sum(-1) == 0).any() and (np.abs(got - rgb).sum(-1) == 0).any()
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind


LONG_TITLE = ("stack, random protocol, auto-conditioned LSTM-MDN (200 demos, 3x64 LSTM, 2000 steps, "
              "lr 0.001, cosine, held to 360 steps, feedback sample, MAXIMUM WIDTH WORDS): gripper path ") * 3


def test_adaptation_plot_keeps_a_long_title_inside_the_figure(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    ee = rng.normal(size=(3, 4, 20, 3))  # seeds, episodes as in the committed plots
    goal = np.repeat(ee[:, :, :1], 20, axis=2)
    goal[:, :, 10:] += 0.1
    closed = []
    monkeypatch.setattr(plt, "close", closed.append)
    path = plot_adaptation(ee, goal, tmp_path / "a.png", title=LONG_TITLE,
                           gripper=rng.uniform(size=(3, 4, 20)))
    assert Image.open(path).mode == "P"
    fig = closed[0]
    box = fig._suptitle.get_window_extent(fig.canvas.get_renderer())
    assert "\n" in fig._suptitle.get_text() and 0 <= box.x0 and box.x1 <= fig.bbox.x1
    renderer = fig.canvas.get_renderer()
    below = max(ax.title.get_window_extent(renderer).y1 for ax in fig.axes)
    assert box.y0 >= below and box.y1 <= fig.bbox.y1  # clear of the panels' titles, inside the top
    with pytest.raises(ValueError, match="gripper"):
        plot_adaptation(ee, goal, tmp_path / "b.png", gripper=np.zeros((3, 4)))
