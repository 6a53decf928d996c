"""Closed-loop evaluation of trained armdn seeds in the MJX scenes, and how far episodes got.

`evaluate` rolls each seed's policy out closed loop in fresh episodes of the scene's protocol
(`envs.make(..., protocol=...)`: "paper" presets or "random" scenes; goal or target changes
mid-episode, horizons longer than every demonstration) and returns per-episode success, final
distance (the scene's "dist" metric) and, for the manipulation scenes, the task stages reached
(`envs.stages.task_stages`) and what each episode asked for (`envs.stages.episode_conditions`);
rates and intervals: `lfd_common.stats.success_summary`.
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
from envs.core import MANIPULATION
from envs.run import episode_chunks
from envs.stages import episode_conditions, task_stages
from lfd_common.sharding import sweep_mesh

# evaluation horizons (control steps), each longer than every demonstration of the scene
EVAL_HORIZON = {"reach": 160, "pick_place": 360, "stack": 360}


class EvalResult(NamedTuple):
    """Closed-loop evaluation of S seeds on E episodes (the same episodes for every seed).

    Fields:
      success: [S, E] bool, the scene's success test at the last step.
      final_dist: [S, E] metres, end effector to goal (reach) or block to target / to the
        top of the bottom block (pick_place, stack) at the last step.
      horizon: control steps per episode.
      stages: {stage: [S, E] bool} and "xy_err" [S, E] m (`envs.stages.task_stages`); empty for reach.
      conditions: {condition: [S, E] int} what each episode asked for and when its target moved
        (`envs.stages.episode_conditions`; break success down with `envs.stages.success_by`);
        empty for reach.
    """

    success: np.ndarray
    final_dist: np.ndarray
    horizon: int
    stages: dict[str, np.ndarray] = {}
    conditions: dict[str, np.ndarray] = {}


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
             how: str = "mean", reset_keys: jax.Array | None = None,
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
    if reset_keys is not None and reset_keys.shape != (n_episodes,):
        raise ValueError(f"reset_keys: expected [{n_episodes}] keys, got shape {reset_keys.shape}")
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
    if reset_keys is None:
        keys = jnp.concatenate([jax.random.split(jax.random.fold_in(jax.random.key(seed), c), batch)
                                for c in range(n_chunks)])
    else:  # the last chunk padded with the first keys (their results are cut)
        keys = jnp.concatenate([reset_keys, reset_keys[:n_chunks * batch - n_episodes]])
    exact = reset_keys is not None
    if together:
        chunks = episode_chunks(env, policy, all_params, keys, params_axis="seed", max_batch=batch, exact_reset=exact)
    else:
        per_seed = [episode_chunks(env, policy, jax.tree.map(lambda x: jnp.asarray(x[s]), all_params), keys,
                                   max_batch=batch, mesh=mesh, exact_reset=exact) for s in range(n_seeds)]
        chunks = ((parts[0][0], parts[0][1], jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                                                          *(t for _, _, t in parts)))
                  for parts in zip(*per_seed))
    succ = np.zeros((n_seeds, n_chunks * batch), bool)
    dist = np.zeros((n_seeds, n_chunks * batch))
    kept: dict[str, Any] = {}
    stages: dict[str, np.ndarray] = {}
    conditions: dict[str, np.ndarray] = {}
    for lo, hi, trajs in chunks:
        sl = slice(lo, hi)
        for s in range(n_seeds):
            traj = jax.tree.map(lambda x: np.asarray(x[s]), trajs)
            succ[s, sl] = traj.success[:, -1]
            dist[s, sl] = traj.final_metrics["dist"]
            if scene in MANIPULATION:
                phi = np.concatenate([traj.obs["phi"], traj.final_obs["phi"][:, None]], 1)
                for per_episode, part in ((stages, task_stages(scene, phi, traj.final_obs["gripper"][:, 0], succ[s, sl])),
                                          (conditions, episode_conditions(scene, phi, traj.obs["psi"]))):
                    for k, v in part.items():
                        per_episode.setdefault(k, np.zeros((n_seeds, n_chunks * batch), v.dtype))[s, sl] = v
        if lo == 0 and keep:
            kept = {"ee_pos": trajs.obs["ee_pos"][:, :keep], "goal": trajs.goal[:, :keep],
                    "phi": trajs.obs["phi"][:, :keep], "qpos": trajs.obs["qpos"][:, :keep],
                    "gripper": trajs.action[:, :keep, :, 7]}
            kept = {k: np.asarray(v) for k, v in kept.items()}
        if progress is not None:
            progress(batch * n_seeds)
    def cut(per_episode: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: v[:, :n_episodes] for k, v in per_episode.items()}

    return EvalResult(succ[:, :n_episodes], dist[:, :n_episodes], env.config.horizon, cut(stages), cut(conditions)), kept
