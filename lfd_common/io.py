"""Atomic file writes: a temporary file beside the target, then a rename.

A failed or interrupted write leaves any earlier file at the target path as it was.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 (hex) of a file's bytes, read in blocks of 1 MiB."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_atomic(path: str | os.PathLike, write: Callable[[IO], None], *, binary: bool = True) -> Path:
    """Call `write(f)` on a temporary file beside `path`, then rename it to `path` (mode 0644).

    Creates the parent folder; on any exception the temporary file is removed and `path` is
    untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


def save_palette_png(fig, path: str | os.PathLike, *, dpi: int, **savefig_kwargs) -> Path:
    """Write the matplotlib figure `fig` as a PNG of at most 256 colours (Pillow's median-cut
    palette), atomically: line plots keep their look at about 40% of matplotlib's RGBA file size.
    `savefig_kwargs` go to `fig.savefig` (e.g. bbox_inches="tight")."""
    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, **savefig_kwargs)
    buf.seek(0)
    image = Image.open(buf).convert("RGB").quantize(colors=256)
    return write_atomic(path, lambda f: image.save(f, format="png", optimize=True))


def savez_atomic(path: str | os.PathLike, arrays: dict) -> Path:
    """np.savez_compressed(`path`, **arrays), atomically (demonstration sets shrink to about 60%)."""
    return write_atomic(path, lambda f: np.savez_compressed(f, **arrays))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    """JSON of `obj` (a dataclass instance is written as its dict; arrays as lists) at `path`, atomically."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    return write_atomic(path, lambda f: json.dump(obj, f, indent=1, default=to_jsonable), binary=False)


def to_jsonable(x: Any) -> Any:
    """`json.dump`'s fallback: arrays and numpy scalars as (lists of) Python numbers, paths as str."""
    if hasattr(x, "tolist"):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
