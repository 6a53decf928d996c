"""`python -m experiments plot --run DIR`: (re)draw the plots of a sweep or eval run folder.

- success.png: success per scene and variant with 95% Wilson intervals (sweep folders).
- adaptation_<scene>_<variant>.png: Fig. 3 for each seed: the gripper path generated closed loop,
  the goal (or target) before and after the mid-episode change, and the path planned directly
  for the new goal from where the gripper was when the goal changed (the expert's minimum-jerk
  straight segment), in a top view (x, y) and a side view (x, z), and the gripper command over
  time, for a few episodes (the same episodes for every seed).
"""

from __future__ import annotations

import dataclasses
import json
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from experiments import sweep
from lfd_common.io import save_palette_png


@dataclasses.dataclass(frozen=True)
class Config:
    run: str = dataclasses.field(default="", metadata={"help": "a run folder written by sweep or eval"})

    def __post_init__(self):
        if not self.run or not Path(self.run).is_dir():
            raise ValueError(f"run: expected an existing run folder, got {self.run!r}")


def change_step(goal: np.ndarray) -> int:
    """First step at which the goal [T, 3] differs from its initial value (T if it never does)."""
    moved = np.any(np.abs(goal - goal[:1]) > 1e-6, axis=-1)
    return int(np.argmax(moved)) if moved.any() else len(goal)


def plot_adaptation(ee_pos: np.ndarray, goal: np.ndarray, path: str | Path, *, title: str = "",
                    longest_demo: int | None = None, gripper: np.ndarray | None = None) -> Path:
    """ee_pos, goal: [E, T, 3] (a few episodes) or [S, E, T, 3] (the same episodes for S seeds:
    a block of rows per seed); gripper: the gripper command [E, T] / [S, E, T], drawn over time
    in a third row when given. Writes the Fig. 3-style plot described above."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ee_pos, goal = np.asarray(ee_pos), np.asarray(goal)
    if ee_pos.ndim not in (3, 4) or ee_pos.shape != goal.shape or ee_pos.shape[-1] != 3:
        raise ValueError(f"ee_pos, goal: expected equal shapes [E, T, 3] or [S, E, T, 3], got {ee_pos.shape}, "
                         f"{goal.shape}")
    if ee_pos.ndim == 3:
        ee_pos, goal = ee_pos[None], goal[None]
        gripper = None if gripper is None else np.asarray(gripper)[None]
    if gripper is not None:
        gripper = np.asarray(gripper)
        if gripper.shape != ee_pos.shape[:-1]:
            raise ValueError(f"gripper: expected shape {ee_pos.shape[:-1]}, got {gripper.shape}")
    S, E = ee_pos.shape[:2]
    views = ((0, 1, "y"), (0, 2, "z"))
    per_seed = len(views) + (gripper is not None)
    fig, axes = plt.subplots(S * per_seed, E, figsize=(3.0 * E, 2.8 * S * per_seed), squeeze=False)
    for s in range(S):
        for e in range(E):
            t_c = change_step(goal[s, e])
            p = ee_pos[s, e]
            for row, (i, j, lab) in enumerate(views):
                ax = axes[s * per_seed + row, e]
                ax.plot(p[:t_c + 1, i], p[:t_c + 1, j], color="0.4", lw=1.2, label="before the change")
                ax.plot(p[t_c:, i], p[t_c:, j], color="tab:green", lw=1.6, label="adapted (armdn)")
                ax.plot(*goal[s, e, 0, [i, j]], "o", color="tab:blue", ms=7, label="old goal")
                if t_c < len(p):
                    g1 = goal[s, e, -1]
                    ax.plot(*g1[[i, j]], "o", color="tab:red", ms=7, label="new goal")
                    ax.plot([p[t_c, i], g1[i]], [p[t_c, j], g1[j]], "--", color="tab:blue", lw=1,
                            label="planned directly for the new goal")
                ax.plot(*p[0, [i, j]], "k^", ms=5)
                ax.set_xlabel("x (m)")
                ax.set_ylabel(f"{lab} (m)")
                ax.set_aspect("equal", adjustable="datalim")
                if row == 0:
                    who = f"seed {s}, " if S > 1 else ""
                    ax.set_title(f"{who}episode {e}: change at step {t_c}, {len(p)} steps", fontsize=8)
            if gripper is not None:
                ax = axes[s * per_seed + len(views), e]
                ax.plot(gripper[s, e], color="tab:purple", lw=1.2)
                if t_c < len(p):
                    ax.axvline(t_c, color="tab:red", lw=0.8, ls=":")
                if longest_demo:
                    ax.axvline(longest_demo, color="0.5", lw=0.8, ls="--")
                ax.set_ylim(-0.05, 1.05)
                ax.set_xlabel("step")
                ax.set_ylabel("gripper command (1: closed)")
    axes[0, 0].legend(fontsize=6, loc="best")
    extra = f" (longest demonstration: {longest_demo} steps)" if longest_demo else ""
    # about 12 characters of 9 pt text to an inch; the axes leave room for the title's lines
    suptitle = textwrap.fill((title or "adaptation after a goal change") + extra, width=int(12 * fig.get_figwidth()))
    fig.suptitle(suptitle, fontsize=9)
    title_height = (suptitle.count("\n") + 1.6) * 9 * 1.25 / 72 / fig.get_figheight()
    fig.tight_layout(rect=(0, 0, 1, 1 - title_height))
    save_palette_png(fig, path, dpi=100 if S > 1 else 120)
    plt.close(fig)
    return Path(path)


def run(config: Config) -> dict[str, Any]:
    run_dir = Path(config.run)
    written = []
    results = json.loads((run_dir / "results.json").read_text()) if (run_dir / "results.json").exists() else None
    if results is not None and results.get("cells"):
        written.append(sweep.plot_success(results, run_dir / "success.png"))
    for ex in sorted(run_dir.glob("examples*.npz")):
        with np.load(ex) as f:
            if "ee_pos" not in f:
                continue
            name = ex.stem.replace("examples", "adaptation")
            cell, longest = ex.stem.removeprefix("examples_") if ex.stem != "examples" else "", None
            if results is not None:
                match = next((c for c in results["cells"] if ex.stem == f"examples_{sweep.examples_name(c)}"), None)
                if match is not None:
                    cell, longest = sweep.row_label(match).replace("(", f"on {match['scene']} ("), match["longest_demo"]
            written.append(plot_adaptation(f["ee_pos"], f["goal"], run_dir / f"{name}.png",
                                           title=f"{cell}: gripper path, goal changed mid-episode", longest_demo=longest,
                                           gripper=f["gripper"] if "gripper" in f else None))
    if not written:
        raise ValueError(f"{run_dir}: no results.json or examples*.npz to plot")
    for p in written:
        print(f"wrote {p}")
    return {"plots": [str(p) for p in written]}
