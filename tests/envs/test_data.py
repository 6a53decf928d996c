"""Dataset format: round trip, padding, and clear errors on bad files."""

from __future__ import annotations

import numpy as np
import pytest

from envs import data, expert


def _synthetic(task="pick_place", n=3, t=9, seed=0) -> data.Demos:
    """A small valid dataset built from random expert-like arrays (no simulation)."""
    rng = np.random.default_rng(seed)
    f = data.N_PHI[task]
    P = len(expert.frame_names(task))
    lengths = np.array([t, t - 3, 1][:n] + [t] * max(0, n - 3), np.int32)
    raw = expert.Demo(
        qpos=rng.normal(size=(n, t, 7)).astype(np.float32), qvel=rng.normal(size=(n, t, 7)).astype(np.float32),
        action=np.concatenate([rng.normal(size=(n, t, 7)), rng.uniform(size=(n, t, 1))], -1).astype(np.float32),
        ee_pos=rng.normal(size=(n, t, 3)).astype(np.float32), phi=rng.normal(size=(n, t, f)).astype(np.float32),
        psi=np.tile(np.eye(data.N_PSI)[data.TASKS.index(task)], (n, 1)).astype(np.float32),
        phase=np.sort(rng.integers(0, 5, size=(n, t)), axis=1).astype(np.int32),
        grasp_mode=rng.integers(0, 2, size=n).astype(np.int32),
        frames_A=rng.normal(size=(n, P, 3, 3)).astype(np.float32), frames_b=rng.normal(size=(n, P, 3)).astype(np.float32),
        success=rng.uniform(size=n) > 0.5, length=lengths, gripper_obs=rng.uniform(size=(n, t)).astype(np.float32),
        ik_error=np.zeros(n, np.float32), sim_qpos=np.zeros((n, t, 16), np.float32),
        goal=rng.normal(size=(n, t, 3)).astype(np.float32))
    return data.from_expert(task, raw), raw


def test_round_trip(tmp_path):
    demos, raw = _synthetic()
    path = data.save(tmp_path / "d.npz", demos)
    back = data.load(path)
    for k in data.Demos._fields:
        np.testing.assert_array_equal(getattr(back, k), getattr(demos, k), err_msg=k)
    assert str(back.task) == "pick_place" and list(back.frame_names) == ["world", "block", "target"]
    # valid rows are the raw ones; padding repeats the last valid row
    i, L = 1, int(demos.lengths[1])
    np.testing.assert_array_equal(back.qpos[i, :L], raw.qpos[i, :L])
    np.testing.assert_array_equal(back.qpos[i, L:], np.broadcast_to(raw.qpos[i, L - 1], back.qpos[i, L:].shape))
    np.testing.assert_array_equal(back.gripper, back.action[..., 7])
    # the file holds no pickled objects
    with np.load(path, allow_pickle=False) as f:
        assert all(f[k].dtype != object for k in f.files)


def test_select_takes_whole_demonstrations_and_keeps_the_shared_fields(tmp_path):
    demos, _ = _synthetic(n=5, seed=3)
    picked = data.select(demos, np.array([4, 1]))
    for k in ("lengths", "qpos", "action", "phi", "psi", "phase", "grasp_mode", "frames_A", "success"):
        np.testing.assert_array_equal(getattr(picked, k), getattr(demos, k)[[4, 1]], err_msg=k)
    for k in ("schema_version", "task", "protocol", "phase_names", "frame_names"):
        np.testing.assert_array_equal(getattr(picked, k), getattr(demos, k), err_msg=k)
    assert len(data.load(data.save(tmp_path / "p.npz", picked)).lengths) == 2  # still a valid dataset
    assert len(data.select(demos, slice(3, 9)).lengths) == 2
    with pytest.raises(ValueError, match="no demonstration"):
        data.select(demos, slice(5, 9))


def _write_fields(path, fields):
    with open(path, "wb") as fh:
        np.savez(fh, **fields)
    return path


@pytest.mark.parametrize("edit, match", [
    (lambda f: f.pop("phase"), "missing 'phase'"),
    (lambda f: f.__setitem__("qpos", f["qpos"][:, :, :6]), "qpos: expected shape"),
    (lambda f: f.__setitem__("phi", f["phi"][:, :-1]), "phi: axis 1"),
    (lambda f: f["qvel"].__setitem__((0, 2, 1), np.nan), "qvel: expected finite"),
    (lambda f: f.__setitem__("lengths", f["lengths"] + 5), "lengths: expected values <="),
    (lambda f: f.__setitem__("lengths", f["lengths"] * 0), "lengths: expected values >="),
    (lambda f: f.__setitem__("schema_version", np.asarray(99)), "schema_version"),
    (lambda f: f.__setitem__("task", np.asarray("juggle")), "task"),
    (lambda f: f["ee_pos"].__setitem__((1, -1, 0), 7.0), "padding must repeat"),
    (lambda f: f["phase"].__setitem__((0, 0), 7), "phase: expected values <="),
])
def test_bad_files_raise_clear_errors(tmp_path, edit, match):
    demos, _ = _synthetic()
    fields = {k: np.array(v) for k, v in demos._asdict().items()}
    edit(fields)
    path = _write_fields(tmp_path / "bad.npz", fields)
    with pytest.raises(ValueError, match=match):
        data.load(path)


def test_truncated_and_foreign_files(tmp_path):
    demos, _ = _synthetic()
    path = data.save(tmp_path / "d.npz", demos)
    raw = path.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated or foreign"):
        data.load(tmp_path / "trunc.npz")
    (tmp_path / "text.npz").write_text("not a dataset")
    with pytest.raises(ValueError, match="truncated or foreign"):
        data.load(tmp_path / "text.npz")
    with pytest.raises(ValueError, match="no such dataset"):
        data.load(tmp_path / "missing.npz")


def test_save_refuses_invalid_and_keeps_old_file(tmp_path):
    demos, _ = _synthetic()
    path = data.save(tmp_path / "d.npz", demos)
    before = path.read_bytes()
    bad = demos._replace(qpos=np.full_like(demos.qpos, np.nan))
    with pytest.raises(ValueError, match="qpos"):
        data.save(path, bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]  # no temporary left
    with pytest.raises(ValueError, match="npz"):
        data.save(tmp_path / "d.txt", demos)
