"""Run folders: every subcommand writes its config, metrics and plots under one directory."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any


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


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    """Write JSON to a temporary name beside `path`, then rename: a crash leaves no partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=1, default=_to_jsonable)
    os.replace(tmp, path)
    return path


def _to_jsonable(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
