"""Plans of learned scene skills (`hsmm.scenes.SceneModel`) for MJX episodes, their execution and evaluation.

The sequencing of "Fast Learning and Sequencing of Object-centric Manipulation Skills" (Rozo,
Guo et al.) in the scenes of `envs`, batched over episodes:

1. The reset states (`initial_conditions`): the frames, the arm's joints and the block's pose of
   each episode.
2. Planning (`plan_batch`, one jit(vmap) over the episodes). "plan": `hsmm.cascade` (KL
   transitions, pair normalisation), the modified Viterbi (`hsmm.plan`) from the robot's start
   xi_0 = (p_home, 0, 0) to a goal with the gripper open and the wrist turned (g = 0, s = 1, last
   state an end state of release) at the episode's object / target poses, once per grasp mode
   over the states that mode's data explains (`allowed`; a state whose data is at least 25% of a
   mode belongs to it) and the more probable plan kept. "independent" (the baseline): each
   skill's forward-variable reproduction from where the previous one ended
   (`hsmm.independent`). Then LQT (`hsmm.lqt.track`) for a smooth path, the expert's grasp
   orientation for the plan's mode (`envs.expert.grasp_rotation`, slerped from R_0 by s) and IK
   (`envs.sawyer.ik_path`): joint targets + gripper commands per control step.
3. Execution (`run_episodes` with `replay_policy`): an open-loop replay of those actions by step
   index, each episode reset with its own key, so that the plans made from its reset state are
   replayed in the same episode. The plan is computed once, before the rollout, from the poses
   at reset (episodes without a mid-episode target change).
4. Evaluation (`evaluate`): per-episode success and final distance of the block to its goal
   (`block_distance`) for the plan, the independent skills or the scripted expert on the
   episodes of given reset keys, so that other methods can be run on the same episodes.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import expert, sawyer
from hsmm import lqt, sequence
from hsmm.scenes import D_DATA, MODE_SHARE, SCENES, SIDE, SceneModel, check_scene, frames5


def make_env(scene: str, batch: int, backend: str = "auto", goal_change_prob: float = 0.0) -> envs.Env:
    """The scene's env for batches of up to `batch` episodes (`envs.make`, MJX backend `backend`)."""
    return envs.make(check_scene(scene), impl=backend, max_batch=int(batch), goal_change_prob=goal_change_prob)


# --------------------------------------------------------------------------- planning


class ScenePlan(NamedTuple):
    """Plans for a batch of episodes (B episodes, H = env horizon).

    Fields:
      path: [B, T, 5] the LQT task-space path (position, gripper, rotation progress), T the plan horizon.
      states: [B, T] super-states (cascade indices) of the plan.
      skill: [B, T] skill index of each step.
      mode: [B] int32 grasp mode read off the plan (0 above, 1 side).
      actions: [B, H, 8] joint targets (IK) + gripper command per control step (the plan's last
        row repeated after its end).
      ik_pos: [B, H, 3] FK of the joint targets (where the replayed targets put the end-effector).
    """

    path: jax.Array
    states: jax.Array
    skill: jax.Array
    mode: jax.Array
    actions: jax.Array
    ik_pos: jax.Array


def plan_horizon(model: SceneModel) -> int:
    """T = sum of the skills' mean demonstration lengths (steps)."""
    return int(round(sum(float(s.mean_length) for s in model.skills)))


def _task_frames(frame_names, frames_A, frames_b):
    fr = frames5(frames_A, frames_b)
    return {n: (fr.A[p], fr.b[p]) for p, n in enumerate(frame_names)}


def _plan_one(skills, side_fraction, casc, frames_A, frames_b, q0, block_pos, block_yaw, *, method, horizon,
              env_horizon, lqt_r, dt, frame_names, horizons):
    kin = sawyer.default_kinematics()
    ee0, rot0 = sawyer.fk(kin, q0)
    start = jnp.concatenate([ee0, jnp.zeros(2, ee0.dtype)])
    tf = _task_frames(frame_names, frames_A, frames_b)
    # side-grasp share of each super-state (cascade indices; the failure state 0.5)
    frac = jnp.concatenate([*side_fraction, jnp.full((1,), 0.5, ee0.dtype)]).astype(ee0.dtype)
    if method == "plan":
        # one plan per grasp mode over the states that mode's data explains, the more probable kept:
        # a free plan may grasp from above and retreat sideways (or the reverse)
        goal = jnp.concatenate([ee0, jnp.array([0.0, 1.0], ee0.dtype)])
        above, side = (sequence.plan(casc, tf, start, goal, horizon, goal_dims=(3, 4), end_in_final=True,
                                     allowed=ok) for ok in (frac <= 1 - MODE_SHARE, frac >= MODE_SHARE))
        mode = (side.log_prob > above.log_prob).astype(jnp.int32)
        pl = jax.tree.map(lambda a, b: jnp.where(mode == SIDE, b, a), above, side)
    else:
        pl = sequence.independent(skills, tf, start, list(horizons))
        # grasp mode: the side-grasp share of the reproduced reach states
        score = jnp.sum(jnp.where(pl.skill == 0, frac[jnp.clip(pl.states, 0, frac.shape[0] - 1)] - 0.5, 0.0))
        mode = (score > 0).astype(jnp.int32)
    x0 = jnp.concatenate([start, jnp.zeros(D_DATA, start.dtype)])
    y = lqt.track(pl.means, pl.covs, x0, order=2, dt=dt, r=lqt_r).y
    # the executed path over the env horizon: the plan, then its last point held
    idx = jnp.minimum(jnp.arange(env_horizon), y.shape[0] - 1)
    yh = y[idx]
    rg = expert.grasp_rotation(mode, block_pos, block_yaw)
    rots = jax.vmap(lambda a: expert.slerp(rot0, rg, a))(jnp.clip(yh[:, 4], 0.0, 1.0))
    q = sawyer.ik_path(kin, yh[:, :3], rots, q0)
    grip = jnp.clip(yh[:, 3], 0.0, 1.0)
    actions = jnp.concatenate([q, grip[:, None]], axis=1).astype(jnp.float32)
    ik_pos = jax.vmap(lambda x: sawyer.fk(kin, x)[0])(q)
    return ScenePlan(y, pl.states, pl.skill, mode, actions, ik_pos)


@functools.partial(jax.jit, static_argnames=("method", "horizon", "env_horizon", "lqt_r", "dt", "frame_names",
                                             "horizons"))
def _plan_kernel(skills, side_fraction, casc, frames_A, frames_b, q0, block_pos, block_yaw, **static):
    one = functools.partial(_plan_one, skills, side_fraction, casc, **static)
    return jax.vmap(one)(frames_A, frames_b, q0, block_pos, block_yaw)


def plan_batch(model: SceneModel, env: envs.Env, init: dict, method: str = "plan", *, alpha: float = 1.0,
               lqt_r: float = 1e-2) -> ScenePlan:
    """Plans for a batch of reset states (`initial_conditions`), under one jit(vmap).

    method "plan": cascade (KL transitions, `alpha`) + modified Viterbi to the goal;
    "independent": each skill's forward-variable reproduction, skill after skill.
    """
    if method not in ("plan", "independent"):
        raise ValueError(f"method: expected 'plan' or 'independent', got {method!r}")
    casc = sequence.cascade(model.skills, alpha)
    side = tuple(jnp.asarray(f, jnp.float32) for f in model.side_fraction)
    return _plan_kernel(model.skills, side, casc, init["frames_A"], init["frames_b"], init["qpos"],
                        init["block_pos"], init["block_yaw"], method=method, horizon=plan_horizon(model),
                        env_horizon=int(env.config.horizon), lqt_r=float(lqt_r), dt=float(env.config.ctrl_dt),
                        frame_names=tuple(model.frame_names),
                        horizons=tuple(int(round(float(s.mean_length))) for s in model.skills))


@functools.lru_cache(maxsize=8)
def _compiled_reset(env):
    def one(key):
        s = env.reset(key)
        return {"frames_A": s.info["frames_A"], "frames_b": s.info["frames_b"], "qpos": s.obs["qpos"],
                "block_pos": s.info["block_pos0"], "block_yaw": s.info["block_yaw0"], "phi": s.obs["phi"],
                "ee_pos": s.obs["ee_pos"]}

    return jax.jit(jax.vmap(one))


def initial_conditions(env: envs.Env, reset_keys: jax.Array) -> dict:
    """What the planner sees at reset, per episode: frames_A [B, P, 3, 3], frames_b [B, P, 3],
    qpos [B, 7], block_pos [B, 3], block_yaw [B], phi [B, 6], ee_pos [B, 3]."""
    return _compiled_reset(env)(reset_keys)


# --------------------------------------------------------------------------- execution


def _replay_init(params, obs, key):
    return jnp.zeros((), jnp.int32)


def _replay_apply(params, obs, t, key):
    acts = params["actions"]
    return acts[jnp.minimum(t, acts.shape[0] - 1)], t + 1


def replay_policy() -> envs.Policy:
    """Policy replaying params["actions"] [H, 8] open loop: action_t = actions[min(t, H-1)]; carry = t.

    Equal calls give equal (hashable) Policies, so compiled rollouts are reused.
    """
    return envs.Policy(_replay_init, _replay_apply)


class Episodes(NamedTuple):
    """Outcome of a batch of episodes (B episodes, H steps).

    Fields:
      success: [B] bool, the scene's success test after the last step.
      final_dist: [B] ||block - goal|| after the last step (m); the goal is the target
        (pick_place) or the top of the base block, one block height above its centre (stack).
      action: [B, H, 8] the actions applied.
      ee_pos: [B, H, 3] the end-effector position after each step.
    """

    success: jax.Array
    final_dist: jax.Array
    action: jax.Array
    ee_pos: jax.Array


def block_distance(scene: str, phi: jax.Array) -> jax.Array:
    """Distance of the (moved) block to its goal from phi = (block [3], target or base [3])."""
    goal = phi[3:6] if scene == "pick_place" else phi[3:6] + jnp.array([0.0, 0.0, 2 * sawyer.BLOCK_HALF])
    return jnp.linalg.norm(phi[:3] - goal)


@functools.lru_cache(maxsize=8)
def _compiled_episodes(env, policy, horizon: int):
    def one(params, key):
        state = env.reset(key)
        carry = policy.init(params, state.obs, jax.random.fold_in(key, 1))

        def body(c, k):
            s, pc = c
            a, pc = policy.apply(params, s.obs, pc, k)
            a = jnp.asarray(a, jnp.float32)
            nxt = env.step(s, a)
            return (nxt, pc), (a, nxt.obs["ee_pos"])

        (final, _), (act, ee) = jax.lax.scan(body, (state, carry), jax.random.split(jax.random.fold_in(key, 2),
                                                                                    horizon))
        return Episodes(final.metrics["success"], block_distance(env.name, final.obs["phi"]), act, ee)

    return jax.jit(jax.vmap(one))


def run_episodes(env: envs.Env, policy: envs.Policy, params, reset_keys: jax.Array,
                 horizon: int | None = None) -> Episodes:
    """Execute a batch of episodes from explicit reset keys: jit(vmap(reset(key_i) + lax.scan(step))).

    Unlike `envs.rollout` (one params for the whole batch, reset keys derived from one key), each
    episode i resets with `reset_keys[i]` exactly and gets its own params (leading axis B), so that
    plans made from `initial_conditions(env, reset_keys)` are replayed in the same episodes.
    """
    horizon = int(env.config.horizon if horizon is None else horizon)
    n = int(reset_keys.shape[0])
    if n < 1 or horizon < 1:
        raise ValueError(f"reset_keys, horizon: expected >= 1 episodes and steps, got {n}, {horizon}")
    if env.impl == "warp" and n * env.contacts_per_env > env.naconmax:
        raise ValueError(f"reset_keys: {n} envs need naconmax >= {n * env.contacts_per_env}, the env has "
                         f"{env.naconmax} (make it with max_batch >= {n})")
    return _compiled_episodes(env, policy, horizon)(params, reset_keys)


def expert_actions(env: envs.Env, reset_keys: jax.Array, key: jax.Array) -> jax.Array:
    """The scripted expert's joint targets + gripper [B, H, 8] for the episodes of `reset_keys`."""
    c = expert.ExpertConfig()

    def one(k_reset, k_mode):
        state = env.reset(k_reset)
        plan, _ = expert.plan_for(env, state, k_mode, c)
        q = sawyer.ik_path(env.kin, plan.pos, plan.rot, state.obs["qpos"])
        return jnp.concatenate([q, plan.grip[:, None]], axis=1).astype(jnp.float32)

    return jax.jit(jax.vmap(one))(reset_keys, jax.random.split(key, reset_keys.shape[0]))


# --------------------------------------------------------------------------- evaluation


class Evaluation(NamedTuple):
    """Per-episode results of `evaluate` (n episodes).

    Fields:
      success: [n] bool.  final_dist: [n] block-to-goal distance (m).  mode: [n] planned grasp mode
      (-1 for the expert).  ee_pos: [n_keep, H, 3] end-effector paths of the first episodes.
      path: [n_keep, T, 5] their planned task-space paths (empty for the expert).
    """

    success: np.ndarray
    final_dist: np.ndarray
    mode: np.ndarray
    ee_pos: np.ndarray
    path: np.ndarray


def evaluate(env: envs.Env, model: SceneModel | None, reset_keys: jax.Array, method: str = "plan", *,
             batch: int = 64, alpha: float = 1.0, lqt_r: float = 1e-2, n_keep: int = 4, progress=None) -> Evaluation:
    """Plan and execute `method` ("plan", "independent" or "expert") in the episodes of `reset_keys`.

    For each chunk of `batch` keys: read the reset states (`initial_conditions`), plan
    (`plan_batch`, or the expert's plan), then replay the joint targets open loop
    (`run_episodes` with `replay_policy`). The episode i is `env.reset(reset_keys[i])`, so another
    method given the same keys (e.g. `jax.random.split(jax.random.key(seed), n)`) sees the same
    object and target poses.

    Args:
      env: a pick_place or stack env made with max_batch >= batch (Warp contact buffer).
      model: the learned skills (unused for "expert").
      reset_keys: [n] PRNG keys.
      progress: optional callable(done_episodes) after each chunk.
    Returns:
      Evaluation with per-episode success and final distance.
    """
    if method not in ("plan", "independent", "expert"):
        raise ValueError(f"method: expected 'plan', 'independent' or 'expert', got {method!r}")
    if env.name not in SCENES:
        raise ValueError(f"env: expected a {SCENES} scene, got {env.name!r}")
    n = int(reset_keys.shape[0])
    if n < 1:
        raise ValueError(f"reset_keys: expected >= 1 keys, got {n}")
    if model is None and method != "expert":
        raise ValueError(f"model: method {method!r} needs the learned skills, got None")
    succ, dist, modes, ees, paths = [], [], [], [], []
    for lo in range(0, n, batch):
        keys = reset_keys[lo:lo + batch]
        m = keys.shape[0]
        if m < batch and n > batch:  # pad the last chunk to the compiled batch size (repeat keys, drop results)
            keys = jnp.concatenate([keys, reset_keys[:batch - m]])
        if method == "expert":
            acts = expert_actions(env, keys, jax.random.fold_in(jax.random.key(12345), lo))
            mode = np.full(keys.shape[0], -1)
            path = np.zeros((0,))
        else:
            init = jax.block_until_ready(initial_conditions(env, keys))
            pl = jax.block_until_ready(plan_batch(model, env, init, method, alpha=alpha, lqt_r=lqt_r))
            acts, mode, path = pl.actions, np.asarray(pl.mode), np.asarray(pl.path)
        ep = jax.block_until_ready(run_episodes(env, replay_policy(), {"actions": jax.block_until_ready(acts)}, keys))
        succ.append(np.asarray(ep.success)[:m])
        dist.append(np.asarray(ep.final_dist)[:m])
        modes.append(mode[:m])
        if sum(len(e) for e in ees) < n_keep:
            ees.append(np.asarray(ep.ee_pos[:n_keep]))
            if path.size:
                paths.append(path[:n_keep])
        if progress is not None:
            progress(min(lo + batch, n))
    ee = np.concatenate(ees)[:n_keep]
    return Evaluation(np.concatenate(succ), np.concatenate(dist), np.concatenate(modes), ee,
                      np.concatenate(paths)[:n_keep] if paths else np.zeros((0,)))
