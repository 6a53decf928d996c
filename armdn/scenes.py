"""armdn in the MJX scenes: the paper's variants, their train configs, datasets, training of seeds.

The four variants of the paper's comparison (Zhang et al. 2019) differ in the head and the
training schedule:

    variant        head   schedule
    lstm           mse    teacher forcing (v = 0)
    ac_lstm        mse    auto-conditioning (u ground-truth steps, v self-fed steps)
    lstm_mdn       mdn    teacher forcing
    ac_lstm_mdn    mdn    auto-conditioning (the paper's model)

`train_seeds` trains one variant on one scene's demonstrations for several seeds as one
`jax.jit(jax.vmap(train))`, sharded over the local devices (`lfd_common.sharding.run_sweep`);
`train_group` trains the variants of one head together, and `train_programs` several such
programs of one config and data shape (another scene, protocol) as one; `train_data` builds a scene's training
data for a config (with the Jacobian of phi, `phi_jacobian`, where the config feeds phi back).
Closed-loop evaluation in the scenes: `armdn.evaluation`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from armdn import model, train
from armdn.unroll import UnrollConfig
from envs import data, sawyer
from envs.data import PER_STEP
from lfd_common.io import savez_atomic
from lfd_common.sharding import run_sweep

VARIANTS: dict[str, tuple[str, bool]] = {  # name -> (head, auto-conditioned)
    "lstm": ("mse", False),
    "ac_lstm": ("mse", True),
    "lstm_mdn": ("mdn", False),
    "ac_lstm_mdn": ("mdn", True),
}
MAX_DEMOS = 500  # the largest demonstration budget of the experiments (the paper used a few)
# the dataset fields with one entry per demonstration (the first n of a dataset are its first n demos)
PER_DEMO = PER_STEP + ("lengths", "psi", "grasp_mode", "frames_A", "frames_b", "success")
GRASP_RADIUS = 0.05  # m: a phi point this close to the end effector while the gripper is closed is in the hand


@dataclasses.dataclass(frozen=True)
class Hyper:
    """Hyperparameters shared by the variants (the paper's comparison holds them fixed)."""

    hidden: int = dataclasses.field(default=64, metadata={"help": "LSTM hidden units per layer (3 layers)"})
    n_components: int = dataclasses.field(default=5, metadata={"help": "mixture components m (mdn heads)"})
    u: int = dataclasses.field(default=5, metadata={"help": "auto-conditioning: ground-truth steps per period"})
    v: int = dataclasses.field(default=10, metadata={"help": "auto-conditioning: self-fed steps per period"})
    n_steps: int = dataclasses.field(default=1500, metadata={"help": "optimiser steps"})
    batch_size: int = dataclasses.field(default=16, metadata={"help": "sequences per minibatch"})
    learning_rate: float = dataclasses.field(default=3e-3, metadata={"help": "Adam learning rate"})
    lr_schedule: str = dataclasses.field(default="constant", metadata={
        "help": "learning rate over the run: constant or cosine (to 0 at the last step)", "choices": ("constant", "cosine")})
    nll_beta: float = dataclasses.field(default=0.0, metadata={"help": "beta-NLL weight exponent (MDN heads; 0: plain NLL)"})
    weight_decay: float = dataclasses.field(default=0.0, metadata={
        "help": "decoupled weight decay of the weight matrices (AdamW; 0: Adam)"})
    min_scale: float = dataclasses.field(default=0.1, metadata={
        "help": "lower bound on the MDN sigmas (normalised units; caps the NLL's precision weight 1/sigma^2)"})
    feedback: str = dataclasses.field(default="mean", metadata={
        "help": "auto-conditioning: the prediction fed back (mixture mean, a sample, or the mode)",
        "choices": ("mean", "sample", "mode")})
    stop_gradient: bool = dataclasses.field(default=True, metadata={
        "help": "auto-conditioning: fed-back predictions are constants for the gradient (False: backpropagate through them)"})
    phi_input: str = dataclasses.field(default="data", metadata={
        "help": "auto-conditioning: phi on self-fed steps from the demonstration (data) or moved by the fed-back "
                "commands (fed: armdn.unroll)", "choices": ("data", "fed")})
    hold_steps: int = dataclasses.field(default=0, metadata={
        "help": "training sequences held at their final state for this many steps past the demonstration's end "
                "(armdn.train.hold_at_end)"})
    hold_to: int = dataclasses.field(default=0, metadata={
        "help": "if > 0, training sequences held at their final state to this many steps instead, whatever the "
                "demonstrations' lengths (armdn.train.hold_to_horizon): scenes held to one horizon train as one program"})


def hyper_of(config: Any) -> Hyper:
    """The Hyper of a command's config: its fields of the same names, the defaults elsewhere."""
    return Hyper(**{f.name: getattr(config, f.name) for f in dataclasses.fields(Hyper) if hasattr(config, f.name)})


def train_config(variant: str, scene: str, hyper: Hyper = Hyper()) -> train.TrainConfig:
    """The TrainConfig of one variant (module docstring) for a scene's observations (`envs.state_dims`)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {sorted(VARIANTS)}, got {variant!r}")
    if scene not in envs.TASKS:
        raise ValueError(f"scene: expected one of {envs.TASKS}, got {scene!r}")
    head, ac = VARIANTS[variant]
    model_config = model.ModelConfig(**envs.state_dims(scene), hidden=hyper.hidden, n_components=hyper.n_components,
                                     head=head, min_scale=hyper.min_scale)
    unroll = UnrollConfig(u=hyper.u, v=hyper.v if ac else 0, feedback=hyper.feedback, stop_gradient=hyper.stop_gradient,
                          phi_input=hyper.phi_input)
    return train.TrainConfig(model=model_config, unroll=unroll,
                             batch_size=hyper.batch_size, n_steps=hyper.n_steps, learning_rate=hyper.learning_rate,
                             nll_beta=hyper.nll_beta, hold_steps=hyper.hold_steps, hold_to=hyper.hold_to,
                             lr_schedule=hyper.lr_schedule, weight_decay=hyper.weight_decay)


def load_demos(scene: str, path: str = "", n_demos: int = 50, *, protocol: str = "random", backend: str = "auto"):
    """(Demos, n): the first n_demos of the dataset at `path` (envs.data format; it must be of
    `scene` and `protocol`), or fresh successful expert demonstrations of the protocol when
    `path` is empty (goal / target changes always on, except in stack, which has none)."""
    if scene not in envs.TASKS:
        raise ValueError(f"scene: expected one of {envs.TASKS}, got {scene!r}")
    if protocol not in envs.PROTOCOLS:
        raise ValueError(f"protocol: expected one of {envs.PROTOCOLS}, got {protocol!r}")
    if path:
        demos = data.load(path)
        if str(demos.task) != scene:
            raise ValueError(f"{path}: holds demonstrations of {str(demos.task)!r}, not {scene!r}")
        if str(demos.protocol) != protocol:
            raise ValueError(f"{path}: holds demonstrations of the {str(demos.protocol)!r} protocol, not {protocol!r}")
    else:
        demos, _ = data.generate(scene, n_demos, protocol=protocol, seed=0, backend=backend, only_success=True,
                                 goal_change_prob=1.0 if scene != "stack" else -1.0)
    n = min(n_demos, len(np.asarray(demos.lengths)))
    return first_demos(demos, n), n


def first_demos(demos, n: int):
    """The first n demonstrations of a dataset (every per-demonstration field cut to n)."""
    return demos._replace(**{k: np.asarray(getattr(demos, k))[:n] for k in PER_DEMO})


def phi_jacobian(demos, model_config: model.ModelConfig) -> np.ndarray:
    """d phi_t / d c [N, T, n_phi, n_dq] at every demonstration state, for the state layout of
    `model_config`: with `phi_frame="ee"`, each of phi's points p - x_ee moves by -J_ee(q_t) dc
    while p stays put in the world, and not at all while the hand carries it (the gripper
    command closed, > 0.5, and p within GRASP_RADIUS of the end effector); J_ee is the Jacobian
    of the Sawyer's end-effector site (`envs.sawyer.fk`) at the measured joints. The entries
    after the points (a block's yaw) and world-frame phi get 0. Padded steps repeat the last
    valid one, as the states do."""
    m = model_config
    qpos, phi = np.asarray(demos.qpos, np.float32), np.asarray(demos.phi, np.float32)
    N, T, J = qpos.shape
    jac = np.zeros((N, T, m.n_phi, J), np.float32)
    if m.phi_frame != "ee":
        return jac
    kin = sawyer.default_kinematics()
    j_ee = jax.jit(jax.vmap(jax.jacfwd(lambda q: sawyer.fk(kin, q)[0])))(jnp.asarray(qpos.reshape(-1, J)))
    j_ee = np.asarray(j_ee).reshape(N, T, 3, J)
    gripper = np.asarray(demos.gripper, np.float32).reshape(N, T, -1)[..., 0]
    ee = np.asarray(demos.ee_pos, np.float32)
    for k in range(m.phi_points):
        near = np.linalg.norm(phi[..., 3 * k:3 * k + 3] - ee, axis=-1) < GRASP_RADIUS
        fixed = ~((gripper > 0.5) & near)
        jac[..., 3 * k:3 * k + 3, :] = -j_ee * fixed[..., None, None]
    return jac


def train_data(demos, config: train.TrainConfig) -> train.TrainData:
    """The TrainData of a scene's demonstrations for `config`'s state layout, with
    `phi_jacobian` where the config feeds phi back (`UnrollConfig.phi_input="fed"`)."""
    jac = phi_jacobian(demos, config.model) if config.unroll.phi_input == "fed" and config.unroll.v > 0 else None
    return train.data_from_demos(demos, config.model, phi_jacobian=jac)


def dataset_hash(demos) -> str:
    """sha256 (hex, first 16 digits) of a dataset's arrays in field order: names the exact
    demonstrations a result was trained on."""
    h = hashlib.sha256()
    for k, v in demos._asdict().items():
        a = np.ascontiguousarray(np.asarray(v))
        h.update(k.encode())
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    """One training key per seed: key(seed)."""
    return jnp.stack([jax.random.key(int(s)) for s in seeds])


def train_seeds(config: train.TrainConfig, data: train.TrainData, seeds: Sequence[int]) -> train.TrainResult:
    """Train `config` once per seed as one vmapped, jitted program sharded over the devices.

    Returns the TrainResult with a leading seed axis on every leaf (numpy)."""
    if len(seeds) < 1:
        raise ValueError("seeds: expected at least one seed")
    return run_sweep(train.make_train(config), seed_keys(seeds), data, in_axes=(0, None))


def head_groups(variants: Sequence[str]) -> list[tuple[str, ...]]:
    """The variants grouped by head, in order of first appearance (('lstm', 'ac_lstm'),
    ('lstm_mdn', 'ac_lstm_mdn')): the variants of a group share one model and differ only in
    auto-conditioning, a traced switch of `armdn.train.make_train`, so a group trains as one program."""
    groups: dict[str, list[str]] = {}
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"variant: expected one of {sorted(VARIANTS)}, got {v!r}")
        groups.setdefault(VARIANTS[v][0], []).append(v)
    return [tuple(g) for g in groups.values()]


class Point(NamedTuple):
    """One trained model of a group: its variant, learning-rate scale and seed."""

    variant: str
    lr_scale: float
    seed: int


def group_config(group: Sequence[str], scene: str, hyper: Hyper = Hyper()) -> train.TrainConfig:
    """The TrainConfig one program of `group` trains with: an auto-conditioned variant's if the
    group has one (its teacher-forced points switch self-feeding off), else the group's own."""
    ac = [v for v in group if VARIANTS[v][1]]
    return train_config(ac[0] if ac else group[0], scene, hyper)


class GroupProgram(NamedTuple):
    """One head group's training: `jax.vmap(make_train(config), in_axes)(*args)` trains every point."""

    points: list[Point]
    config: train.TrainConfig
    args: tuple
    in_axes: tuple


def held_data(data: train.TrainData, config: train.TrainConfig) -> tuple[train.TrainData, train.TrainConfig]:
    """(data, config) that train as the given ones do, with the horizon in the config: with
    hold steps k, `hold_to` = the longest length L + k and the arrays padded or cut to it
    (`train.hold_to_horizon`); without, the arrays cut to L. Programs of one config then share
    data of one shape [N, horizon, S] whatever their demonstrations' lengths and hold steps."""
    lengths = np.asarray(data.lengths)
    if config.hold_to and config.hold_to < lengths.max():
        raise ValueError(f"hold_to: expected at least the longest demonstration ({lengths.max()} steps), got {config.hold_to}")
    horizon = config.hold_to or int(lengths.max()) + config.hold_steps
    if config.hold_steps:
        config = dataclasses.replace(config, hold_steps=0, hold_to=horizon)
    fit = lambda x: None if x is None else np.concatenate(
        [np.asarray(x), np.zeros((x.shape[0], max(horizon - x.shape[1], 0)) + x.shape[2:], x.dtype)], axis=1)[:, :horizon]
    return train.TrainData(fit(data.states), lengths.astype(np.int32), fit(data.phi_jacobian)), config


def group_program(group: Sequence[str], scene: str, data: train.TrainData, seeds: Sequence[int],
                  lr_scales: Sequence[float] = (1.0,), hyper: Hyper = Hyper()) -> GroupProgram:
    """Every (variant, lr scale, seed) point of a head group as one vmappable program: the
    training of `group_config(...)` on `held_data(data)`, swept over the points' keys, lr scales
    and auto-conditioning switches, with the data shared. Points run variant by variant, then lr
    scale, then seed; each trains as `train_config(variant)` would alone (the same init and
    minibatches for a seed)."""
    if len(seeds) < 1 or len(lr_scales) < 1 or len(group) < 1:
        raise ValueError("group, seeds, lr_scales: expected at least one each")
    if len({VARIANTS[v][0] for v in group}) != 1:
        raise ValueError(f"group: expected variants of one head, got {tuple(group)}")
    points = [Point(v, float(lr), int(s)) for v in group for lr in lr_scales for s in seeds]
    keys = seed_keys([p.seed for p in points])
    scales = np.array([p.lr_scale for p in points], np.float32)
    self_fed = np.array([VARIANTS[p.variant][1] for p in points])
    data, config = held_data(data, group_config(group, scene, hyper))
    return GroupProgram(points, config, (keys, data, scales, self_fed), (0, None, 0, 0))


def program_key(prog: GroupProgram) -> tuple:
    """Programs of equal keys (one config, data of one shape) train as one (`train_programs`)."""
    data = prog.args[1]
    return prog.config, tuple(None if x is None else (tuple(x.shape), str(x.dtype)) for x in data)


def merge_programs(progs: Sequence[GroupProgram]) -> list[list[int]]:
    """The indices of `progs` grouped by `program_key`, in order of first appearance: e.g. one
    head group on pick_place and on stacking, or on both protocols, of one width, demonstration
    count and horizon."""
    groups: dict[tuple, list[int]] = {}
    for i, p in enumerate(progs):
        groups.setdefault(program_key(p), []).append(i)
    return list(groups.values())


def train_programs(progs: Sequence[GroupProgram], mesh=None, *, chunk_steps: int = 0, resume_dir=None,
                   progress=None) -> list[train.TrainResult]:
    """Train programs of one `program_key` as one jit(vmap(train)) sharded over the devices
    (`lfd_common.sharding.run_sweep`), each point on its own program's data (one program alone:
    the data shared). Returns each program's TrainResult (leading point axis, numpy); each equals
    the program trained alone.

    With `chunk_steps` > 0 or a `resume_dir`, the steps run in chunks of `chunk_steps` (all of
    them in one without), and after each chunk the state, the metrics and the training seconds
    so far (`checkpoint_train_s`) are written to `resume_dir/program_<digest>.npz` (the digest of
    the config, points and data): a later call
    with the same programs continues from the last chunk written, and the result equals the
    uninterrupted run's up to float rounding (a scan of another length compiles apart).
    progress(done_steps, n_steps) is called after each chunk.
    """
    if not progs:
        raise ValueError("progs: expected at least one program")
    if len({program_key(p) for p in progs}) != 1:
        raise ValueError("progs: expected programs of one config and data shape (`merge_programs` groups them)")
    if chunk_steps < 0:
        raise ValueError(f"chunk_steps: expected >= 0, got {chunk_steps}")
    config, args, in_axes = _merged_args(progs)
    if chunk_steps == 0 and resume_dir is None:
        res = run_sweep(train.make_train(config), *args, in_axes=in_axes, mesh=mesh)
    else:
        path = None if resume_dir is None else _checkpoint_path(config, args, resume_dir)
        res = _train_in_chunks(config, args, in_axes, mesh, chunk_steps or config.n_steps, path, progress)
    if len(progs) == 1:
        return [res]
    bounds = np.cumsum([0] + [len(p.points) for p in progs])
    return [jax.tree.map(lambda x: x[a:b], res) for a, b in zip(bounds[:-1], bounds[1:])]


def checkpoint_train_s(progs: Sequence[GroupProgram], resume_dir) -> float | None:
    """Seconds of training that the checkpoint of `train_programs(progs, resume_dir=resume_dir)`
    records, summed over every call that trained a chunk of it (a sweep stopped and resumed
    reports its whole training time); None where there is no such file or it predates the count."""
    path = _checkpoint_path(*_merged_args(progs)[:2], resume_dir)
    saved = _read_checkpoint(path) if path.is_file() else {}
    return float(saved["train_s"]) if "train_s" in saved else None


def _read_checkpoint(path: Path) -> dict[str, np.ndarray]:
    """Every array of a `train_programs` checkpoint file; a ValueError naming it if unreadable."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise ValueError(f"{path}: not a readable training checkpoint of this program ({e}); "
                         "delete it to train from the start") from None


def _merged_args(progs: Sequence[GroupProgram]) -> tuple[train.TrainConfig, tuple, tuple]:
    """(config, arguments, in_axes) of the one jit(vmap(train)) that trains `progs` together."""
    config = progs[0].config
    if len(progs) == 1:
        return config, progs[0].args, progs[0].in_axes
    sizes = [len(p.points) for p in progs]
    per_point = [train.TrainData(*(None if x is None else np.broadcast_to(np.asarray(x), (n,) + x.shape)
                                   for x in p.args[1])) for p, n in zip(progs, sizes)]
    data = jax.tree.map(lambda *xs: np.concatenate(xs), *per_point)
    keys = jnp.concatenate([p.args[0] for p in progs])
    scales, self_fed = (np.concatenate([p.args[i] for p in progs]) for i in (2, 3))
    return config, (keys, data, scales, self_fed), (0, 0, 0, 0)


def _checkpoint_path(config: train.TrainConfig, args: tuple, resume_dir) -> Path:
    return Path(resume_dir) / f"program_{_program_digest(config, args)}.npz"


def _program_digest(config: train.TrainConfig, args: tuple) -> str:
    """16 hex digits naming one program: its config and every array of its arguments."""
    h = hashlib.sha256(repr(config).encode())
    for leaf in jax.tree.leaves(args):
        if jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        x = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{x.dtype}{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()[:16]


def _train_in_chunks(config, args, in_axes, mesh, chunk_steps, path, progress) -> train.TrainResult:
    t0 = time.perf_counter()
    state = run_sweep(train.make_init(config), *args, in_axes=in_axes, mesh=mesh)
    leaves, treedef = jax.tree.flatten(state)
    metrics: dict[str, list[np.ndarray]] = {}
    earlier_s = 0.0  # training seconds of the calls before this one
    if path is not None and path.is_file():
        arrays = _read_checkpoint(path)
        saved = [arrays.get(f"state_{i}") for i in range(len(leaves))]
        metrics = {k[len("metric_"):]: [v] for k, v in arrays.items() if k.startswith("metric_")}
        earlier_s = float(arrays.get("train_s", 0.0))
        if [np.shape(x) for x in saved] != [np.shape(x) for x in leaves] or any(x is None for x in saved):
            raise ValueError(f"{path}: holds a state of other shapes than this program's; delete it to train "
                             "from the start")
        state = jax.tree.unflatten(treedef, saved)
    done = int(np.asarray(state.step).reshape(-1)[0])
    while done < config.n_steps or not metrics:  # (n_steps = 0: one empty chunk gives the metrics' names)
        k = min(chunk_steps, config.n_steps - done)
        out = run_sweep(train.make_train_chunk(config, k), state, *args, in_axes=(0,) + tuple(in_axes), mesh=mesh)
        state, done = out.state, done + k
        for name, m in out.metrics.items():
            metrics.setdefault(name, []).append(np.asarray(m))
        if path is not None:
            arrays = {f"state_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
            arrays.update({f"metric_{n}": np.concatenate(v, axis=1) for n, v in metrics.items()})
            arrays["train_s"] = np.float64(earlier_s + time.perf_counter() - t0)
            path.parent.mkdir(parents=True, exist_ok=True)
            savez_atomic(path, arrays)
        if progress is not None:
            progress(done, config.n_steps)
    return train.TrainResult(state, {name: np.concatenate(v, axis=1) for name, v in metrics.items()})


def train_group(group: Sequence[str], scene: str, data: train.TrainData, seeds: Sequence[int],
                lr_scales: Sequence[float] = (1.0,), hyper: Hyper = Hyper(), mesh=None) -> tuple[list[Point], train.TrainResult]:
    """Train `group_program(...)` as one jit(vmap(train)), sharded over the devices
    (`lfd_common.sharding.run_sweep`). Returns (points, TrainResult with a leading point axis, numpy)."""
    prog = group_program(group, scene, data, seeds, lr_scales, hyper)
    return prog.points, train_programs([prog], mesh)[0]


def seed_state(states: train.TrainState, i: int) -> train.TrainState:
    """The i-th seed's TrainState from a seed-stacked one."""
    return jax.tree.map(lambda x: jnp.asarray(x[i]), states)
