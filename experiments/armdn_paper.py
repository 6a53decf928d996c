"""The armdn paper experiment (Zhang et al. 2019) in the MJX Sawyer scenes: the pieces.

The four variants of the paper's comparison differ in the head and the training schedule:

    variant        head   schedule
    lstm           mse    teacher forcing (v = 0)
    ac_lstm        mse    auto-conditioning (u ground-truth steps, v self-fed steps)
    lstm_mdn       mdn    teacher forcing
    ac_lstm_mdn    mdn    auto-conditioning (the paper's model)

`train_seeds` trains one variant on one scene's demonstrations for several seeds as one
`jax.jit(jax.vmap(train))`, sharded over the local devices (`experiments.sharding.run_sweep`).
`evaluate` rolls each seed's policy out closed loop in fresh episodes of the scene's protocol
(`envs.make(..., protocol=...)`: "paper" presets or "random" scenes; goal or target changes
mid-episode, horizons longer than every demonstration) and returns per-episode success and
final distance; `success_summary` gives rates with 95% Wilson intervals (episodes pooled) and
a bootstrap interval over seeds and episodes.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from armdn import model as M
from armdn import train as T
from armdn.policy import make_policy, policy_params
from armdn.unroll import UnrollConfig
from envs import sawyer
from envs.core import episode
from envs.data import PER_STEP

VARIANTS: dict[str, tuple[str, bool]] = {  # name -> (head, auto-conditioned)
    "lstm": ("mse", False),
    "ac_lstm": ("mse", True),
    "lstm_mdn": ("mdn", False),
    "ac_lstm_mdn": ("mdn", True),
}
SCENES = ("reach", "pick_place", "stack")
MAX_DEMOS = 500  # the largest demonstration budget of the experiments (the paper used a few)
# the dataset fields with one entry per demonstration (the first n of a dataset are its first n demos)
PER_DEMO = PER_STEP + ("lengths", "psi", "grasp_mode", "frames_A", "frames_b", "success")
# evaluation horizons (control steps), each longer than every demonstration of the scene
EVAL_HORIZON = {"reach": 160, "pick_place": 360, "stack": 360}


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
    min_scale: float = dataclasses.field(default=0.1, metadata={
        "help": "lower bound on the MDN sigmas (normalised units; caps the NLL's precision weight 1/sigma^2)"})
    feedback: str = dataclasses.field(default="mean", metadata={
        "help": "auto-conditioning: the prediction fed back (mixture mean, a sample, or the mode)",
        "choices": ("mean", "sample", "mode")})
    stop_gradient: bool = dataclasses.field(default=True, metadata={
        "help": "auto-conditioning: fed-back predictions are constants for the gradient (False: backpropagate through them)"})
    hold_steps: int = dataclasses.field(default=0, metadata={
        "help": "training sequences held at their final state for this many steps past the demonstration's end "
                "(armdn.train.hold_at_end)"})


def hyper_of(config: Any) -> Hyper:
    """The Hyper of a command's config: its fields of the same names, the defaults elsewhere."""
    return Hyper(**{f.name: getattr(config, f.name) for f in dataclasses.fields(Hyper) if hasattr(config, f.name)})


def train_config(variant: str, scene: str, hyper: Hyper = Hyper()) -> T.TrainConfig:
    """The TrainConfig of one variant (module docstring) for a scene's observations (`envs.state_dims`)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {sorted(VARIANTS)}, got {variant!r}")
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {SCENES}, got {scene!r}")
    head, ac = VARIANTS[variant]
    model = M.ModelConfig(**envs.state_dims(scene), hidden=hyper.hidden, n_components=hyper.n_components, head=head,
                          min_scale=hyper.min_scale)
    unroll = UnrollConfig(u=hyper.u, v=hyper.v if ac else 0, feedback=hyper.feedback, stop_gradient=hyper.stop_gradient)
    return T.TrainConfig(model=model, unroll=unroll,
                         batch_size=hyper.batch_size, n_steps=hyper.n_steps, learning_rate=hyper.learning_rate,
                         nll_beta=hyper.nll_beta, hold_steps=hyper.hold_steps,
                         lr_schedule=hyper.lr_schedule)


def load_demos(scene: str, path: str = "", n_demos: int = 50, *, protocol: str = "random", backend: str = "auto"):
    """(Demos, n): the first n_demos of the dataset at `path` (envs.data format; it must be of
    `scene` and `protocol`), or fresh successful expert demonstrations of the protocol when
    `path` is empty (goal / target changes always on, except in stack, which has none)."""
    from envs import data

    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {SCENES}, got {scene!r}")
    if protocol not in envs.PROTOCOLS:
        raise ValueError(f"protocol: expected one of {envs.PROTOCOLS}, got {protocol!r}")
    if path:
        demos = data.load(path)
        if str(demos.task) != scene:
            raise ValueError(f"{path}: holds demonstrations of {str(demos.task)!r}, not {scene!r}")
        if str(demos.protocol) != protocol:
            raise ValueError(f"{path}: holds demonstrations of the {str(demos.protocol)!r} protocol, not {protocol!r}")
    else:
        from experiments import demos as D

        cfg = D.Config(task=scene, protocol=protocol, n=n_demos, seed=0, backend=backend, plot=0, only_success=True,
                       goal_change_prob=1.0 if scene != "stack" else -1.0, out="unused.npz")
        demos, _ = D.generate(cfg)
    n = min(n_demos, len(np.asarray(demos.lengths)))
    return demos._replace(**{k: np.asarray(getattr(demos, k))[:n] for k in PER_DEMO}), n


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


def train_seeds(config: T.TrainConfig, data: T.TrainData, seeds: Sequence[int]) -> T.TrainResult:
    """Train `config` once per seed as one vmapped, jitted program sharded over the devices.

    Returns the TrainResult with a leading seed axis on every leaf (numpy)."""
    from experiments.sharding import run_sweep

    if len(seeds) < 1:
        raise ValueError("seeds: expected at least one seed")
    return run_sweep(T.make_train(config), seed_keys(seeds), data, in_axes=(0, None))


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


def group_config(group: Sequence[str], scene: str, hyper: Hyper = Hyper()) -> T.TrainConfig:
    """The TrainConfig one program of `group` trains with: an auto-conditioned variant's if the
    group has one (its teacher-forced points switch self-feeding off), else the group's own."""
    ac = [v for v in group if VARIANTS[v][1]]
    return train_config(ac[0] if ac else group[0], scene, hyper)


def train_group(group: Sequence[str], scene: str, data: T.TrainData, seeds: Sequence[int],
                lr_scales: Sequence[float] = (1.0,), hyper: Hyper = Hyper(), mesh=None) -> tuple[list[Point], T.TrainResult]:
    """Train every (variant, lr scale, seed) point of a head group as one jit(vmap(train)),
    sharded over the devices (`experiments.sharding.run_sweep`).

    Points run variant by variant, then lr scale, then seed; each trains as `train_config(variant)`
    would alone (the same init and minibatches for a seed). Returns (points, TrainResult with a
    leading point axis, numpy)."""
    from experiments.sharding import run_sweep

    if len(seeds) < 1 or len(lr_scales) < 1 or len(group) < 1:
        raise ValueError("group, seeds, lr_scales: expected at least one each")
    if len({VARIANTS[v][0] for v in group}) != 1:
        raise ValueError(f"group: expected variants of one head, got {tuple(group)}")
    points = [Point(v, float(lr), int(s)) for v in group for lr in lr_scales for s in seeds]
    keys = seed_keys([p.seed for p in points])
    scales = np.array([p.lr_scale for p in points], np.float32)
    self_fed = np.array([VARIANTS[p.variant][1] for p in points])
    res = run_sweep(T.make_train(group_config(group, scene, hyper)), keys, data, scales, self_fed,
                    in_axes=(0, None, 0, 0), mesh=mesh)
    return points, res


def seed_state(states: T.TrainState, i: int) -> T.TrainState:
    """The i-th seed's TrainState from a seed-stacked one."""
    return jax.tree.map(lambda x: jnp.asarray(x[i]), states)


class EvalResult(NamedTuple):
    """Closed-loop evaluation of S seeds on E episodes (the same episodes for every seed).

    Fields:
      success: [S, E] bool, the scene's success test at the last step.
      final_dist: [S, E] metres, end effector to goal (reach) or block to target / to the
        top of the bottom block (pick_place, stack) at the last step.
      horizon: control steps per episode.
      stages: {stage: [S, E] bool} and "xy_err" [S, E] m (`task_stages`); empty for reach.
    """

    success: np.ndarray
    final_dist: np.ndarray
    horizon: int
    stages: dict[str, np.ndarray] = {}


def final_distance(scene: str, final_obs: dict, goal: np.ndarray) -> np.ndarray:
    """[E] metres at the end of the episode (EvalResult.final_dist)."""
    if scene == "reach":
        return np.linalg.norm(np.asarray(final_obs["ee_pos"]) - goal, axis=-1)
    phi = np.asarray(final_obs["phi"])  # block xyz + target xyz (pick_place) / bottom block xyz (stack)
    target = phi[:, 3:6] + (np.array([0.0, 0.0, BLOCK_HEIGHT]) if scene == "stack" else 0.0)
    return np.linalg.norm(phi[:, :3] - target, axis=-1)


STAGES = ("grasped", "carried", "placed", "released", "success")
MANIPULATION = ("pick_place", "stack")  # the scenes with task stages
BLOCK_HEIGHT = 2 * sawyer.BLOCK_HALF  # (m)


def place_tolerance(scene: str) -> float:
    """The scene's success tolerance (m): pick_place's `success_radius` (3D), stack's
    `xy_tolerance`, from the scene's default config."""
    config = envs.default_config(scene)
    return float(config.success_radius if scene == "pick_place" else config.xy_tolerance)


def task_stages(scene: str, phi: np.ndarray, opening: np.ndarray, success: np.ndarray) -> dict[str, np.ndarray]:
    """Where each manipulation episode got to: {stage: [E] bool}, each stage implying the ones before.

    phi [E, T, F] (block xyz, target xyz (pick_place) / bottom block xyz (stack), then the
    block's yaw; the last step included), opening [E] the final finger opening, success [E] the scene's test. With b the
    block, g the goal (the target, or the bottom block raised one block height) and tol the
    scene's tolerance (3 cm, 3D / 1.5 cm, xy):
      grasped:  max_t b_z(t) - b_z(0) > the lift trigger's `lift_height` (2 cm);
      carried:  grasped and some step has the lifted block (> 1 cm up) within tol of g in xy;
      placed:   carried and the final block within tol of g (pick_place: 3D; stack: xy, and
                |b_z - g_z| < 1 cm);
      released: placed and the final opening > the scene's `release_opening` (0.7);
      success:  released and the scene's success test (which also asks for rest).
    Also "xy_err" [E] (m): the final xy distance of block to goal, and "closest_xy" [E] (m): the
    least xy distance of the lifted block to the goal (inf when it was never lifted 1 cm).
    """
    if scene not in MANIPULATION:
        raise ValueError(f"scene: task stages are defined for {MANIPULATION}, got {scene!r}")
    phi = np.asarray(phi, np.float64)
    if phi.ndim != 3 or phi.shape[-1] < 6 or phi.shape[1] < 1:
        raise ValueError(f"phi: expected [E, T, >= 6] with T >= 1, got shape {phi.shape}")
    tol = place_tolerance(scene)
    block = phi[..., :3]
    goal = phi[..., 3:6] + (np.array([0.0, 0.0, BLOCK_HEIGHT]) if scene == "stack" else 0.0)
    rise = block[..., 2] - block[:, :1, 2]
    xy = np.linalg.norm(block[..., :2] - goal[..., :2], axis=-1)
    grasped = rise.max(axis=1) > envs.default_config(scene).lift_height
    closest = np.where(rise > 0.01, xy, np.inf).min(axis=1)
    carried = grasped & (closest < tol)
    if scene == "stack":
        at_goal = (xy[:, -1] < tol) & (np.abs(block[:, -1, 2] - goal[:, -1, 2]) < 0.01)
    else:
        at_goal = np.linalg.norm(block[:, -1] - goal[:, -1], axis=-1) < tol
    placed = carried & at_goal
    released = placed & (np.asarray(opening) > envs.default_config(scene).release_opening)
    return {"grasped": grasped, "carried": carried, "placed": placed, "released": released,
            "success": released & np.asarray(success, bool), "xy_err": xy[:, -1], "closest_xy": closest}


def make_env(scene: str, *, protocol: str = "random", backend: str = "auto", batch: int = 256,
             horizon: int | None = None):
    """The evaluation env of the protocol, goal changes always on (reach: the goal mid-way;
    pick_place: the target, after the grasp under "paper", at 2.7-3.7 s under "random")."""
    if scene not in SCENES:
        raise ValueError(f"scene: expected one of {SCENES}, got {scene!r}")
    horizon = EVAL_HORIZON[scene] if horizon is None else horizon
    over = {"goal_change_prob": 1.0} if scene in ("reach", "pick_place") else {}
    return envs.make(scene, protocol=protocol, impl=backend, horizon=horizon, max_batch=batch, **over)


def evaluate(config: T.TrainConfig, states: T.TrainState, scene: str, n_episodes: int, *, seed: int = 1000,
             protocol: str = "random", backend: str = "auto", batch: int = 256, horizon: int | None = None,
             how: str = "mean",
             progress: Callable[[int], None] | None = None, keep: int = 0, mesh=None) -> tuple[EvalResult, dict]:
    """Roll every seed's policy out on the same `n_episodes` episodes, in chunks of `batch`.

    On one device every chunk runs all S seeds in one program (`rollout_seeds`: S x batch
    episodes side by side). With several devices (or a given `mesh` with a 'sweep' axis) each
    chunk's episodes are sharded over the devices (`rollout_chunk`), one seed at a time; the
    episodes and results are the same either way.

    Episodes are `envs.rollout` episodes of key(seed) chunk by chunk (chunk c uses
    fold_in(key(seed), c)), so every seed and method sees the same resets and schedules.
    `keep` > 0 returns the first `keep` trajectories of every seed (for plots; leading axes
    [S, keep]) in the second output.
    """
    if n_episodes < 1 or batch < 1:
        raise ValueError(f"n_episodes, batch: expected >= 1, got {n_episodes}, {batch}")
    n_seeds = int(jax.tree.leaves(states.step)[0].shape[0])
    batch = min(batch, n_episodes)
    mesh = None if mesh is None and jax.device_count() == 1 else mesh
    if mesh is None and jax.device_count() > 1:
        from experiments.sharding import sweep_mesh

        mesh = sweep_mesh()
    together = mesh is None
    env = make_env(scene, protocol=protocol, backend=backend, batch=batch * (n_seeds if together else 1),
                   horizon=horizon)
    policy = make_policy(config.model, how=how)
    all_params = policy_params(states.params, states.norm)
    n_chunks = math.ceil(n_episodes / batch)
    succ = np.zeros((n_seeds, n_chunks * batch), bool)
    dist = np.zeros((n_seeds, n_chunks * batch))
    kept: dict[str, Any] = {}
    stages: dict[str, np.ndarray] = {}
    for c in range(n_chunks):
        key = jax.random.fold_in(jax.random.key(seed), c)
        if together:
            trajs = rollout_seeds(env, policy, all_params, key, batch)
        else:
            per_seed = [rollout_chunk(env, policy, jax.tree.map(lambda x: jnp.asarray(x[s]), all_params), key,
                                      batch, mesh) for s in range(n_seeds)]
            trajs = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *per_seed)
        sl = slice(c * batch, (c + 1) * batch)
        for s in range(n_seeds):
            traj = jax.tree.map(lambda x: np.asarray(x[s]), trajs)
            succ[s, sl] = traj.success[:, -1]
            dist[s, sl] = final_distance(scene, traj.final_obs, traj.goal[:, -1])
            if scene in MANIPULATION:
                phi = np.concatenate([traj.obs["phi"], traj.final_obs["phi"][:, None]], 1)
                for k, v in task_stages(scene, phi, traj.final_obs["gripper"][:, 0], succ[s, sl]).items():
                    stages.setdefault(k, np.zeros((n_seeds, n_chunks * batch), v.dtype))[s, sl] = v
        if c == 0 and keep:
            kept = {"ee_pos": trajs.obs["ee_pos"][:, :keep], "goal": trajs.goal[:, :keep],
                    "phi": trajs.obs["phi"][:, :keep], "qpos": trajs.obs["qpos"][:, :keep],
                    "gripper": trajs.action[:, :keep, :, 7]}
            kept = {k: np.asarray(v) for k, v in kept.items()}
        if progress is not None:
            progress(batch * n_seeds)
    return EvalResult(succ[:, :n_episodes], dist[:, :n_episodes], env.config.horizon,
                      {k: v[:, :n_episodes] for k, v in stages.items()}), kept


def stage_summary(stages: dict[str, np.ndarray]) -> dict[str, Any]:
    """{stage: fraction of episodes that got that far} plus the median final xy error (cm) of
    the grasped episodes (None without stages, or when none was grasped)."""
    if not stages:
        return {}
    out: dict[str, Any] = {k: float(np.mean(stages[k])) for k in STAGES}
    g = np.asarray(stages["grasped"], bool)
    out["xy_err_cm_median_grasped"] = float(100 * np.median(stages["xy_err"][g])) if g.any() else None
    return out


def stage_line(summary: dict[str, Any]) -> str:
    """'grasped 80% > carried 40% > ...; grasped blocks end 2.1 cm (median) from the goal'."""
    if not summary:
        return ""
    line = " > ".join(f"{k} {100 * summary[k]:.1f}%" for k in STAGES)
    err = summary["xy_err_cm_median_grasped"]
    return line + ("" if err is None else f"; grasped blocks end {err:.1f} cm (median, xy) from the goal")


@functools.lru_cache(maxsize=8)
def _seeds_rollout(env, policy, n: int):
    horizon = env.config.horizon

    def run(params, key):
        keys = jax.random.split(key, n)
        return jax.vmap(lambda p: jax.vmap(lambda k: episode(env, policy, p, k, horizon))(keys))(params)

    return jax.jit(run)


def rollout_seeds(env, policy, params, key: jax.Array, n: int):
    """The `n` episodes of `envs.rollout(env, policy, params_s, key, n)` for every seed s of
    `params` (leaves with a leading seed axis S) in one jit(vmap(vmap(episode))): a Trajectory
    with leading axes [S, n] (numpy). Episode i starts from split(key, n)[i] for every seed.
    The env must hold S * n worlds (`max_batch`, for the Warp backend's contact buffer)."""
    n_seeds = int(jax.tree.leaves(params)[0].shape[0])
    if env.impl == "warp" and n_seeds * n * env.contacts_per_env > env.naconmax:
        raise ValueError(f"n: {n_seeds} seeds x {n} episodes need naconmax >= "
                         f"{n_seeds * n * env.contacts_per_env}, the env has {env.naconmax}")
    return jax.tree.map(np.asarray, _seeds_rollout(env, policy, int(n))(params, key))


def rollout_chunk(env, policy, params, key: jax.Array, n: int, mesh=None):
    """The `n` episodes of `envs.rollout(env, policy, params, key, n)` (episode i starts from
    split(key, n)[i]); with a mesh, the episodes are sharded over its 'sweep' axis
    (`experiments.sharding.run_sweep`, params replicated) and gathered as numpy arrays."""
    if mesh is None:
        return envs.rollout(env, policy, params, key, n, env.config.horizon)[0]
    from experiments.sharding import run_sweep

    horizon = env.config.horizon
    return run_sweep(lambda p, k: episode(env, policy, p, k, horizon), params, jax.random.split(key, n),
                     in_axes=(None, 0), mesh=mesh)


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion k / n."""
    if n < 1:
        raise ValueError("n: expected >= 1 trials")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(success: np.ndarray, n_boot: int = 4000, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval of the pooled rate under a two-level bootstrap of success [S, E]:
    draw S seeds with replacement, then E episodes with replacement within each drawn seed, so
    the spread between training seeds widens the interval (with one seed it is the episodes' alone)."""
    success = np.asarray(success, np.float64)
    if success.ndim != 2 or success.size == 0:
        raise ValueError(f"success: expected [S, E] with S, E >= 1, got shape {success.shape}")
    S, E = success.shape
    rng = np.random.default_rng(seed)
    rates = np.empty(n_boot)
    for b in range(0, n_boot, 500):
        m = min(500, n_boot - b)
        seeds = rng.integers(0, S, size=(m, S, 1))
        eps = rng.integers(0, E, size=(m, S, E))
        rates[b:b + m] = success[seeds, eps].mean(axis=(1, 2))
    a = (1 - level) / 2
    return float(np.quantile(rates, a)), float(np.quantile(rates, 1 - a))


def success_summary(success: np.ndarray) -> dict[str, Any]:
    """Pooled success rate over seeds and episodes with its 95% Wilson interval (episodes
    pooled), the 95% bootstrap interval over seeds and episodes (`bootstrap_interval`), and
    the rate per seed."""
    success = np.asarray(success, bool)
    if success.ndim == 1:
        success = success[None]
    k, n = int(success.sum()), int(success.size)
    lo, hi = wilson_interval(k, n)
    return {"rate": k / n, "ci95": [lo, hi], "ci95_seeds": list(bootstrap_interval(success)), "n_episodes": n,
            "per_seed": success.mean(axis=1).tolist()}
