"""lfd_common.io: atomic writes replace the file whole or leave it as it was."""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile

import numpy as np
import pytest

from lfd_common.io import savez_atomic, write_atomic, write_json_atomic


def test_write_json_atomic_round_trip(tmp_path):
    @dataclasses.dataclass
    class Cfg:
        n: int
        x: np.ndarray

    path = write_json_atomic(tmp_path / "sub" / "a.json", {"a": np.float32(1.5), "b": np.arange(3), "p": tmp_path})
    assert json.loads(path.read_text()) == {"a": 1.5, "b": [0, 1, 2], "p": str(tmp_path)}
    write_json_atomic(path, Cfg(2, np.zeros(2)))
    assert json.loads(path.read_text()) == {"n": 2, "x": [0.0, 0.0]}
    assert oct(path.stat().st_mode & 0o777) == oct(0o644)


def test_savez_atomic_round_trip_compressed(tmp_path):
    a = np.tile(np.arange(4.0), 1000)
    path = savez_atomic(tmp_path / "d.npz", {"a": a})
    with np.load(path) as f:
        np.testing.assert_array_equal(f["a"], a)
    with zipfile.ZipFile(path) as z:
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in z.infolist())
    assert path.stat().st_size < a.nbytes / 10


def test_a_failed_write_leaves_the_old_file_intact(tmp_path):
    path = tmp_path / "a.json"
    write_json_atomic(path, {"old": 1})

    def failing(f):
        f.write("{partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomic(path, failing, binary=False)
    with pytest.raises(TypeError, match="not JSON serialisable"):
        write_json_atomic(path, {"new": object()})
    assert json.loads(path.read_text()) == {"old": 1}
    assert os.listdir(tmp_path) == ["a.json"]  # no temporary file left behind
