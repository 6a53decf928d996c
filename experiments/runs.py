"""Run folders: every subcommand writes its config, metrics and plots under one directory."""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path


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
