"""Demonstration datasets: the on-disk format, save / load with validation, expert generation.

Format (schema_version 2): one `.npz` file (numpy's zip of arrays, read with
`allow_pickle=False`, so a file is data, never code) with N demonstrations padded to T steps:

  "schema_version" []        int    SCHEMA_VERSION
  "task"           []        str    "reach" | "pick_place" | "stack"
  "lengths"        [N]       int32  valid steps of each demonstration (1..T)
  "qpos"           [N, T, 7] float  arm joint angles observed at step t (before action t)
  "qvel"           [N, T, 7] float  arm joint velocities
  "action"         [N, T, 8] float  joint-position targets + gripper command applied at step t
  "gripper"        [N, T]    float  gripper command (= action[..., 7]; 0 open, 1 closed)
  "ee_pos"         [N, T, 3] float  end-effector site position (world)
  "phi"            [N, T, F] float  task-specific input (the scene's obs["phi"], goal changes included)
  "psi"            [N, 5]    float  task description: one-hot over (reach, pick_place, stack), then
                                    one-hot grasp mode (top, side; zeros for reach)
  "protocol"       []        str    the scene's protocol ("random" or "paper", `envs.make`)
  "phase"          [N, T]    int32  skill phase 0..4 (names in "phase_names")
  "phase_names"    [5]       str    reach, grasp, transport, place, release
  "grasp_mode"     [N]       int32  0 from above, 1 from the side, -1 for reach
  "frames_A"       [N, P, 3, 3] float  task frames at the end of the demonstration ("world" first)
  "frames_b"       [N, P, 3] float
  "frame_names"    [P]       str
  "success"        [N]       bool   the scene's success test at the end of the episode

Past `lengths[i]`, every per-step array repeats row `lengths[i] - 1`. `save` writes to a
temporary name and renames, so a crash never leaves a partial file under the final name.
"""

from __future__ import annotations

import os
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

import envs
from envs import expert
from envs.core import GRASP_MODES, PROTOCOLS, TASKS
from envs.expert import PHASE_NAMES
from lfd_common.io import savez_atomic
from lfd_common.validate import check_array, check_keys

SCHEMA_VERSION = 2
N_PHI = {"reach": 3, "pick_place": 8, "stack": 8}
N_PSI = len(TASKS) + len(GRASP_MODES)
PER_STEP = ("qpos", "qvel", "action", "gripper", "ee_pos", "phi", "phase")


class Demos(NamedTuple):
    """A demonstration dataset (field meanings and shapes: the module docstring)."""

    schema_version: np.ndarray
    task: np.ndarray
    protocol: np.ndarray
    lengths: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    action: np.ndarray
    gripper: np.ndarray
    ee_pos: np.ndarray
    phi: np.ndarray
    psi: np.ndarray
    phase: np.ndarray
    phase_names: np.ndarray
    grasp_mode: np.ndarray
    frames_A: np.ndarray
    frames_b: np.ndarray
    frame_names: np.ndarray
    success: np.ndarray


def pad_repeat_last(x: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Rows t >= lengths[i] of x[i] replaced by row lengths[i] - 1 (x: [N, T, ...])."""
    t = np.arange(x.shape[1])
    idx = np.minimum(t[None, :], lengths[:, None] - 1)
    return np.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)


def from_expert(task: str, demo, protocol: str = "random") -> Demos:
    """Build a dataset from batched `envs.expert.Demo` arrays (leading axis N) made under `protocol`."""
    d = expert.to_numpy(demo)
    lengths = d["length"].astype(np.int32)
    per = {k: pad_repeat_last(d[k], lengths) for k in ("qpos", "qvel", "action", "ee_pos", "phi", "phase")}
    return Demos(
        schema_version=np.asarray(SCHEMA_VERSION, np.int64),
        task=np.asarray(task),
        protocol=np.asarray(protocol),
        lengths=lengths,
        qpos=per["qpos"].astype(np.float32),
        qvel=per["qvel"].astype(np.float32),
        action=per["action"].astype(np.float32),
        gripper=per["action"][..., 7].astype(np.float32),
        ee_pos=per["ee_pos"].astype(np.float32),
        phi=per["phi"].astype(np.float32),
        psi=d["psi"].astype(np.float32),
        phase=per["phase"].astype(np.int32),
        phase_names=np.asarray(PHASE_NAMES),
        grasp_mode=d["grasp_mode"].astype(np.int32),
        frames_A=d["frames_A"].astype(np.float32),
        frames_b=d["frames_b"].astype(np.float32),
        frame_names=np.asarray(expert.frame_names(task)),
        success=d["success"].astype(bool),
    )


def validate(demos: Demos, source: str = "demos") -> Demos:
    """Check every field's presence, dtype, shape, finiteness, ranges and the padding rule.

    Raises:
      ValueError: naming `source`, the field and what was wrong.
    """
    fields = dict(demos._asdict()) if isinstance(demos, Demos) else dict(demos)
    check_keys(source, fields, ("schema_version",))
    version = np.asarray(fields["schema_version"])
    if version.shape != () or version.dtype.kind not in "iu" or int(version) != SCHEMA_VERSION:
        raise ValueError(f"{source}: schema_version: expected {SCHEMA_VERSION}, got {version!r} (a dataset of "
                         "another version of this library: make it again with `python -m experiments demos`)")
    check_keys(source, fields, Demos._fields)
    task = np.asarray(fields["task"])
    if task.shape != () or task.dtype.kind != "U" or str(task) not in TASKS:
        raise ValueError(f"{source}: task: expected one of {TASKS}, got {task!r}")
    task = str(task)
    protocol = np.asarray(fields["protocol"])
    if protocol.shape != () or protocol.dtype.kind != "U" or str(protocol) not in PROTOCOLS:
        raise ValueError(f"{source}: protocol: expected one of {PROTOCOLS}, got {protocol!r}")
    dims: dict[str, int] = {"F": N_PHI[task]}
    n = lambda k: f"{source}: {k}"
    check_array(n("lengths"), fields["lengths"], ("N",), dtype="int", dims=dims, min_value=1)
    check_array(n("qpos"), fields["qpos"], ("N", "T", 7), dims=dims)
    check_array(n("lengths"), fields["lengths"], ("N",), dtype="int", dims=dims, max_value=dims["T"])
    check_array(n("qvel"), fields["qvel"], ("N", "T", 7), dims=dims)
    check_array(n("action"), fields["action"], ("N", "T", 8), dims=dims)
    check_array(n("gripper"), fields["gripper"], ("N", "T"), dims=dims, min_value=0.0, max_value=1.0)
    check_array(n("ee_pos"), fields["ee_pos"], ("N", "T", 3), dims=dims)
    check_array(n("phi"), fields["phi"], ("N", "T", "F"), dims=dims)
    check_array(n("psi"), fields["psi"], ("N", N_PSI), dims=dims, min_value=0.0, max_value=1.0)
    check_array(n("phase"), fields["phase"], ("N", "T"), dtype="int", dims=dims, min_value=0,
                max_value=len(PHASE_NAMES) - 1)
    check_array(n("phase_names"), fields["phase_names"], (len(PHASE_NAMES),), dtype=None)
    check_array(n("grasp_mode"), fields["grasp_mode"], ("N",), dtype="int", dims=dims, min_value=-1, max_value=1)
    check_array(n("frames_A"), fields["frames_A"], ("N", "P", 3, 3), dims=dims)
    check_array(n("frames_b"), fields["frames_b"], ("N", "P", 3), dims=dims)
    check_array(n("frame_names"), fields["frame_names"], ("P",), dtype=None, dims=dims)
    check_array(n("success"), fields["success"], ("N",), dtype="bool", dims=dims)
    if np.asarray(fields["frame_names"])[0] != "world":
        raise ValueError(f"{source}: frame_names: expected 'world' first, got {fields['frame_names']!r}")
    lengths = np.asarray(fields["lengths"])
    for k in PER_STEP:
        x = np.asarray(fields[k])
        if not np.array_equal(pad_repeat_last(x, lengths), x):
            i = int(np.nonzero(np.any((pad_repeat_last(x, lengths) != x).reshape(x.shape[0], -1), axis=1))[0][0])
            raise ValueError(f"{source}: {k}: demonstration {i} changes after its length {lengths[i]} "
                             "(padding must repeat the last valid row)")
    return Demos(**{k: np.asarray(fields[k]) for k in Demos._fields})


def generate(task: str, n: int, *, protocol: str = "random", seed: int = 0, backend: str = "auto", batch: int = 64,
             goal_change_prob: float = -1.0, only_success: bool = False, n_first: int = 1,
             progress: Callable[[int, int], None] | None = None) -> tuple[Demos, dict]:
    """`n` scripted-expert demonstrations of scene `task` under `protocol`, `batch` episodes at a time.

    goal_change_prob < 0 keeps the scene's default; `only_success` runs batches until `n`
    successful ones are collected; `progress(kept, tried)` is called after every batch.
    Returns (Demos, summary): success rate, grasp modes, timing, and under "_first" the paths of
    the first `n_first` episodes (ee_pos, goal, sim_qpos, length) for plots.
    """
    overrides = {"impl": backend, "max_batch": batch}
    if goal_change_prob >= 0:
        overrides["goal_change_prob"] = goal_change_prob
    env = envs.make(task, protocol=protocol, **overrides)
    key = jax.random.key(seed)
    chunks, kept, tried, t0 = [], 0, 0, time.perf_counter()
    while kept < n:
        if tried >= 4 * n + batch:
            raise RuntimeError(f"only {kept} successful demonstrations after {tried} episodes")
        key, sub = jax.random.split(key)
        demo = expert.to_numpy(expert.demonstrations(env, sub, batch))
        tried += batch
        if only_success:
            demo = {k: v[demo["success"]] for k, v in demo.items()}
        chunks.append(demo)
        kept += len(demo["success"])
        if progress is not None:
            progress(min(kept, n), tried)
    cat = {k: np.concatenate([c[k] for c in chunks])[:n] for k in chunks[0]}
    all_success = np.concatenate([c["success"] for c in chunks]) if not only_success else None
    demos = from_expert(task, expert.Demo(**cat), protocol=protocol)
    summary = {
        "task": task, "protocol": protocol, "n": n, "episodes_run": tried, "backend": env.impl,
        "success_rate": float(np.mean(all_success)) if all_success is not None else kept / tried,
        "grasp_mode_counts": {str(m): int(c) for m, c in zip(*np.unique(cat["grasp_mode"], return_counts=True))},
        "mean_length": float(np.mean(cat["length"])), "max_ik_error_m": float(np.max(cat["ik_error"])),
        "seconds": time.perf_counter() - t0, "jax_backend": jax.default_backend(),
        "_first": {k: cat[k][:n_first] for k in ("ee_pos", "goal", "sim_qpos", "length")},
    }
    return demos, summary


_SHARED_FIELDS = ("schema_version", "task", "protocol", "phase_names", "frame_names")


def select(demos: Demos, index) -> Demos:
    """The demonstrations `index` picks (a slice or integer indices) of `demos`, the dataset's
    shared fields (schema, task, protocol, phase and frame names) kept as they are.

    Raises:
      ValueError: the selection is empty.
    """
    picked = Demos(*(x if k in _SHARED_FIELDS else np.asarray(x)[index] for k, x in demos._asdict().items()))
    if len(picked.lengths) == 0:
        raise ValueError(f"index: selects no demonstration of the {len(demos.lengths)}")
    return picked


def save(path: str | os.PathLike, demos: Demos) -> Path:
    """Validate and write `demos` to `path` (.npz) atomically (temporary file + rename)."""
    demos = validate(demos)
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path: expected a .npz file name, got {str(path)!r}")
    return savez_atomic(path, demos._asdict())


def load(path: str | os.PathLike) -> Demos:
    """Read and validate a dataset written by `save`.

    Raises:
      ValueError: the file is missing, not an npz (e.g. truncated), or any field is invalid.
    """
    return validate(load_npz(path, "dataset"), source=str(path))


def load_npz(path: str | os.PathLike, what: str) -> dict[str, np.ndarray]:
    """Every array of the .npz at `path`, no pickles allowed.

    Raises:
      ValueError: no such file, or not a readable .npz (truncated or foreign), naming `what`.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: no such {what} file {str(path)!r}")
    try:
        f = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable {what} file (a truncated or foreign .npz?): {e}") from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not a {what} file: it holds a single .npy array, not an .npz archive")
    try:
        with f:
            return {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable {what} file (a truncated or foreign .npz?): {e}") from None
