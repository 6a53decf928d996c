"""Closed-loop evaluation of trained armdn seeds in the MJX scenes, and how far episodes got.

`evaluate` rolls each seed's policy out closed loop in fresh episodes of the scene's protocol
(`envs.make(..., protocol=...)`: "paper" presets or "random" scenes; goal or target changes
mid-episode, horizons longer than every demonstration) and returns per-episode success, final
distance (the scene's "dist" metric) and, for the manipulation scenes, the task stages reached (`task_stages`); rates and
intervals: `lfd_common.stats.success_summary`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from armdn import train
from armdn.policy import make_policy, policy_params
from envs.core import MANIPULATION, block_goal
from envs.run import episode_chunks
from lfd_common.sharding import sweep_mesh

# evaluation horizons (control steps), each longer than every demonstration of the scene
EVAL_HORIZON = {"reach": 160, "pick_place": 360, "stack": 360}
STAGES = ("grasped", "carried", "placed", "released", "success")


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
    goal = block_goal(scene, phi)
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
    if scene not in envs.TASKS:
        raise ValueError(f"scene: expected one of {envs.TASKS}, got {scene!r}")
    horizon = EVAL_HORIZON[scene] if horizon is None else horizon
    over = {"goal_change_prob": 1.0} if scene in ("reach", "pick_place") else {}
    return envs.make(scene, protocol=protocol, impl=backend, horizon=horizon, max_batch=batch, **over)


def evaluate(config: train.TrainConfig, states: train.TrainState, scene: str, n_episodes: int, *, seed: int = 1000,
             protocol: str = "random", backend: str = "auto", batch: int = 256, horizon: int | None = None,
             how: str = "mean",
             progress: Callable[[int], None] | None = None, keep: int = 0, mesh=None) -> tuple[EvalResult, dict]:
    """Roll every seed's policy out on the same `n_episodes` episodes, in chunks of `batch`.

    On one device every chunk runs all S seeds in one program (`envs.run.episode_chunks` with
    params_axis "seed": S x batch episodes side by side). With several devices (or a given `mesh`
    with a 'sweep' axis) each chunk's episodes are sharded over the devices, one seed at a time;
    the episodes and results are the same either way.

    Chunk c holds the `envs.rollout` episodes of fold_in(key(seed), c) (episode keys
    split(fold_in(key(seed), c), batch)), so every seed and method sees the same resets and schedules.
    `keep` > 0 returns the first `keep` trajectories of every seed (for plots; leading axes
    [S, keep]) in the second output.
    """
    if n_episodes < 1 or batch < 1:
        raise ValueError(f"n_episodes, batch: expected >= 1, got {n_episodes}, {batch}")
    n_seeds = int(jax.tree.leaves(states.step)[0].shape[0])
    batch = min(batch, n_episodes)
    mesh = None if mesh is None and jax.device_count() == 1 else mesh
    if mesh is None and jax.device_count() > 1:
        mesh = sweep_mesh()
    together = mesh is None
    env = make_env(scene, protocol=protocol, backend=backend, batch=batch * (n_seeds if together else 1),
                   horizon=horizon)
    policy = make_policy(config.model, how=how)
    all_params = policy_params(states.params, states.norm)
    n_chunks = math.ceil(n_episodes / batch)
    keys = jnp.concatenate([jax.random.split(jax.random.fold_in(jax.random.key(seed), c), batch)
                            for c in range(n_chunks)])
    if together:
        chunks = episode_chunks(env, policy, all_params, keys, params_axis="seed", max_batch=batch)
    else:
        per_seed = [episode_chunks(env, policy, jax.tree.map(lambda x: jnp.asarray(x[s]), all_params), keys,
                                   max_batch=batch, mesh=mesh) for s in range(n_seeds)]
        chunks = ((parts[0][0], parts[0][1], jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                                                          *(t for _, _, t in parts)))
                  for parts in zip(*per_seed))
    succ = np.zeros((n_seeds, n_chunks * batch), bool)
    dist = np.zeros((n_seeds, n_chunks * batch))
    kept: dict[str, Any] = {}
    stages: dict[str, np.ndarray] = {}
    for lo, hi, trajs in chunks:
        sl = slice(lo, hi)
        for s in range(n_seeds):
            traj = jax.tree.map(lambda x: np.asarray(x[s]), trajs)
            succ[s, sl] = traj.success[:, -1]
            dist[s, sl] = traj.final_metrics["dist"]
            if scene in MANIPULATION:
                phi = np.concatenate([traj.obs["phi"], traj.final_obs["phi"][:, None]], 1)
                for k, v in task_stages(scene, phi, traj.final_obs["gripper"][:, 0], succ[s, sl]).items():
                    stages.setdefault(k, np.zeros((n_seeds, n_chunks * batch), v.dtype))[s, sl] = v
        if lo == 0 and keep:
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
