"""Run folders: every subcommand writes its config, metrics and plots under one directory."""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from armdn import scenes


def make_run_dir(root: str | os.PathLike, name: str) -> Path:
    """Create a new folder `<root>/<name>-<YYYYmmdd-HHMMSS>[-<i>]`: `mkdir` itself claims the first
    free name, so runs started in the same second (by other processes too) never share one and
    nothing is overwritten."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    Path(root).mkdir(parents=True, exist_ok=True)
    for i in itertools.count():
        path = Path(root) / (f"{name}-{stamp}" if i == 0 else f"{name}-{stamp}-{i}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path


def train_metrics(cell: dict[str, Any], demos, hyper: dict[str, Any], train_s: float, loss) -> dict[str, Any]:
    """metrics.json of a trained run folder: the cell (scene, protocol, variant, n_demos), the
    `armdn.scenes.dataset_hash` of its demonstrations, its hyperparameters, the longest
    demonstration, the training time and the mean loss of the first and last 50 steps per seed
    (`loss`: [seeds, n_steps])."""
    loss = np.asarray(loss)
    return {**cell, "dataset_hash": scenes.dataset_hash(demos), "hyper": hyper,
            "longest_demo": int(np.asarray(demos.lengths).max()), "train_s": train_s,
            "loss_first": loss[:, :50].mean(axis=1).tolist(), "loss_last": loss[:, -50:].mean(axis=1).tolist()}
