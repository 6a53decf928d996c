"""Plans of learned scene skills (`hsmm.scenes.SceneModel`) for MJX episodes, their execution and evaluation.

The sequencing of "Fast Learning and Sequencing of Object-centric Manipulation Skills" (Rozo,
Guo et al.) in the scenes of `envs`, batched over episodes:

1. The reset states (`initial_conditions`): the frames, the arm's joints, the block's pose and
   the grasp mode the task asks for (`info["grasp_mode"]`: 0 top, 1 side; the mode psi names and
   the expert follows) of each episode.
2. Planning (`plan_batch`, one jit(vmap) over the episodes). "plan": `hsmm.cascade` (KL
   transitions, pair normalisation), the modified Viterbi (`hsmm.plan`) from the robot's start
   xi_0 = (p_home, 0, 0) to a goal with the gripper open and the wrist turned (g = 0, s = 1, last
   state an end state of release) at the episode's object / target poses, over the states of the
   task's grasp mode only (`allowed`: `hsmm.scenes.mode_states` of `SceneModel.mode_visits`,
   the states the mode's demonstrations often enter or the other mode's seldom do).
   "independent" (the baseline): each skill's forward-variable reproduction from where the
   previous one ended (`hsmm.independent`), each skill restricted
   to the same states (pi_k and a_jk of the others set to 0). Then LQT (`hsmm.lqt.track`, a
   double integrator) for a smooth path, the learned grasp orientation of the task's mode at
   the episode's object frame (R_g = A_obj R_rel, `SceneModel.grasp_rotation`), slerped from
   the home orientation R_0 by s, and IK (`envs.sawyer.ik_path`): joint targets + gripper
   commands per control step.
3. Execution (`replay`, with `envs.core.replay_policy`): an open-loop replay of those actions by step
   index, each episode reset with its own key, so that the plans made from its reset state are
   replayed in the same episode.
4. Replanning when the target moves (`hsmm.scene_replan`): the episodes run their reset plans,
   each one stops at the step its target moves (or, if that is before the grasp is done, at the
   reset plan's first transport step), the skills after the grasp are planned again from the
   state it is in at the new target frame, and it continues with the new plan.
5. Evaluation (`evaluate`): per-episode success and final distance of the block to its goal
   (the scene's "dist" metric; goal_1 once the target moved) for the plan, the independent skills or the
   scripted expert on the episodes of given reset keys, so that other methods can be run on the
   same episodes.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import expert, sawyer
from envs.core import MANIPULATION, replay_policy
from envs.run import Trajectory, run_episodes
from envs.stages import task_stages
from hsmm import lqt, sequence
from hsmm.scenes import D_DATA, SceneModel, check_scene, frames5, frames_by_name, mode_states
from lfd_common import geometry


def make_env(scene: str, batch: int, backend: str = "auto", goal_change_prob: float | None = 0.0,
             protocol: str = "random") -> envs.Env:
    """The scene's env for batches of up to `batch` episodes (`envs.make`, MJX backend `backend`).

    goal_change_prob: probability of a mid-episode target change; None keeps the protocol's
    (paper: every episode, once the block is lifted; random: the scene's default).
    """
    over = {} if goal_change_prob is None else {"goal_change_prob": float(goal_change_prob)}
    return envs.make(check_scene(scene), protocol=protocol, impl=backend, max_batch=int(batch), **over)


# --------------------------------------------------------------------------- planning


class ScenePlan(NamedTuple):
    """Plans for a batch of episodes (B episodes, H = env horizon).

    Fields:
      path: [B, T, 5] the LQT task-space path (position, gripper, rotation progress), T the plan horizon.
      states: [B, T] super-states (indices of the five-skill cascade) of the plan.
      skill: [B, T] skill index of each step.
      mode: [B] int32 grasp mode planned for: the task's (0 above, 1 side).
      actions: [B, H, 8] joint targets (IK) + gripper command per control step (the plan's last
        row repeated after its end); for a replan (`replan_batch`), those of the steps from the
        replan step on.
      ik_pos: [B, H, 3] FK of the joint targets (where the replayed targets put the end-effector).
      start: [B, 5] the task-space point the plan starts from (its path's row 0).
    """

    path: jax.Array
    states: jax.Array
    skill: jax.Array
    mode: jax.Array
    actions: jax.Array
    ik_pos: jax.Array
    start: jax.Array


def plan_horizon(model: SceneModel, first: int = 0) -> int:
    """T = the summed mean demonstration lengths (steps) of the skills from index `first` on."""
    return int(round(sum(float(s.mean_length) for s in model.skills[first:])))


def _task_frames(frame_names, frames_A, frames_b, rg):
    """The task frames over xi (`frames5`) of one episode by name (`hsmm.scenes.frames_by_name`, R_g = rg)."""
    return {n: tuple(frames5(A, b)) for n, (A, b) in frames_by_name(frame_names, frames_A, frames_b, rg).items()}


def _restricted(skill, ok):
    """The skill with pi_k and a_jk of the states outside `ok` set to 0 (rows not renormalised)."""
    return skill.replace(log_init=jnp.where(ok, skill.log_init, -jnp.inf),
                         log_trans=jnp.where(ok[None, :], skill.log_trans, -jnp.inf))


def _sequence(method, casc, allowed, tf, start, mode, *, horizon, horizons, log_init=None):
    """The state sequence of `method` over `casc`'s skills from `start`, in the states of grasp mode `mode`."""
    ok = allowed[mode]
    if method == "plan":
        if log_init is not None:
            casc = casc.replace(params=casc.params._replace(log_init=log_init))
        goal = start.at[3:5].set(jnp.array([0.0, 1.0], start.dtype))  # gripper open, wrist turned
        return sequence.plan(casc, tf, start, goal, horizon, goal_dims=(3, 4), end_in_final=True, allowed=ok)
    skills = [_restricted(s, ok[lo:hi]) for s, lo, hi in zip(casc.skills, casc.offsets[:-1], casc.offsets[1:])]
    return sequence.independent(skills, tf, start, list(horizons))


def _track(pl, x0, rot0, rg, q_init, *, first_row, env_horizon, lqt_r, dt):
    """LQT path of `pl` from x0 [10] (point, velocity), its rows from `first_row` on per control
    step (the last row held), through IK warm-started at q_init: (path, actions [H, 8], ik_pos [H, 3])."""
    kin = sawyer.default_kinematics()
    y = lqt.track(pl.means, pl.covs, x0, order=2, dt=dt, r=lqt_r).y
    yh = y[jnp.minimum(jnp.arange(env_horizon) + first_row, y.shape[0] - 1)]
    rots = jax.vmap(lambda a: geometry.slerp(rot0, rg, a))(jnp.clip(yh[:, 4], 0.0, 1.0))
    q = sawyer.ik_path(kin, yh[:, :3], rots, q_init)
    grip = jnp.clip(yh[:, 3], 0.0, 1.0)
    actions = jnp.concatenate([q, grip[:, None]], axis=1).astype(jnp.float32)
    ik_pos = jax.vmap(lambda x: sawyer.fk(kin, x)[0])(q)
    return y, actions, ik_pos


def grasp_orientation(grasp_rot, frames_A, mode):
    """R_g = A_obj R_rel[mode]: the learned grasp rotation of `mode` at the object frame (frames_A[1])."""
    return frames_A[1] @ grasp_rot[mode]


def _plan_one(casc, allowed, grasp_rot, frames_A, frames_b, q0, mode, *, method, horizon, horizons, frame_names,
              **track):
    kin = sawyer.default_kinematics()
    ee0, rot0 = sawyer.fk(kin, q0)
    start = jnp.concatenate([ee0, jnp.zeros(2, ee0.dtype)])
    rg = grasp_orientation(grasp_rot, frames_A, mode)
    tf = _task_frames(frame_names, frames_A, frames_b, rg)
    pl = _sequence(method, casc, allowed, tf, start, mode, horizon=horizon, horizons=horizons)
    x0 = jnp.concatenate([start, jnp.zeros(D_DATA, start.dtype)])
    y, actions, ik_pos = _track(pl, x0, rot0, rg, q0, first_row=0, **track)
    return ScenePlan(y, pl.states, pl.skill, mode.astype(jnp.int32), actions, ik_pos, start)


_STATIC = ("method", "horizon", "horizons", "frame_names", "env_horizon", "lqt_r", "dt")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _plan_kernel(casc, allowed, grasp_rot, *per_episode, **static):
    return jax.vmap(functools.partial(_plan_one, casc, allowed, grasp_rot, **static))(*per_episode)


def _planner_args(model: SceneModel, env: envs.Env, method: str, alpha: float, lqt_r: float, first: int):
    """(cascade of the skills from index `first` on, [2, K] the states each grasp mode may use
    (`mode_states`, the failure state open to both), the grasp rotations, static args)."""
    if method not in ("plan", "independent"):
        raise ValueError(f"method: expected 'plan' or 'independent', got {method!r}")
    skills = model.skills[first:]
    casc = sequence.cascade(skills, alpha)
    allowed = np.concatenate([*map(mode_states, model.mode_visits[first:]), np.ones((2, 1), bool)],
                             axis=1)[:, :casc.params.log_init.shape[0]]
    static = dict(method=method, horizon=plan_horizon(model, first),
                  horizons=tuple(int(round(float(s.mean_length))) for s in skills),
                  frame_names=tuple(model.frame_names), env_horizon=int(env.config.horizon), lqt_r=float(lqt_r),
                  dt=float(env.config.ctrl_dt))
    return casc, jnp.asarray(allowed), jnp.asarray(model.grasp_rotation, jnp.float32), static


def plan_batch(model: SceneModel, env: envs.Env, init: dict, method: str = "plan", *, alpha: float = 1.0,
               lqt_r: float = 1e-2) -> ScenePlan:
    """Plans for a batch of reset states (`initial_conditions`), under one jit(vmap), each for the
    grasp mode its task asks for (init["grasp_mode"]).

    method "plan": cascade (KL transitions, `alpha`) + modified Viterbi to the goal;
    "independent": each skill's forward-variable reproduction, skill after skill.
    """
    casc, allowed, rot, static = _planner_args(model, env, method, alpha, lqt_r, 0)
    return _plan_kernel(casc, allowed, rot, init["frames_A"], init["frames_b"], init["qpos"],
                        jnp.asarray(init["grasp_mode"], jnp.int32), **static)


@functools.lru_cache(maxsize=8)
def _compiled_reset(env):
    def one(key):
        s = env.reset(key)
        return {"frames_A": s.info["frames_A"], "frames_b": s.info["frames_b"], "qpos": s.obs["qpos"],
                "block_pos": s.info["block_pos0"], "block_yaw": s.info["block_yaw0"], "phi": s.obs["phi"],
                "ee_pos": s.obs["ee_pos"], "grasp_mode": s.info["grasp_mode"]}

    return jax.jit(jax.vmap(one))


def initial_conditions(env: envs.Env, reset_keys: jax.Array) -> dict:
    """What the planner sees at reset, per episode: frames_A [B, P, 3, 3], frames_b [B, P, 3],
    qpos [B, 7], block_pos [B, 3], block_yaw [B], phi [B, 8], ee_pos [B, 3], grasp_mode [B] (the task's)."""
    return _compiled_reset(env)(reset_keys)


# --------------------------------------------------------------------------- execution


class Episodes(NamedTuple):
    """Outcome of a batch of episodes (B episodes, H steps).

    Fields:
      success: [B] bool, the scene's success test after the last step.
      final_dist: [B] ||block - goal|| after the last step (m); the goal is the current target
        (pick_place) or the top of the base block, one block height above its centre (stack).
      action: [B, H, 8] the actions applied.
      ee_pos: [B, H, 3] the end-effector position after each step.
      phi: [B, H + 1, F] the task input obs["phi"] at reset and after each step (block, target or
        bottom block, block yaw: what `envs.stages.task_stages` reads).
      opening: [B] the final finger opening (obs["gripper"]).
    """

    success: jax.Array
    final_dist: jax.Array
    action: jax.Array
    ee_pos: jax.Array
    phi: jax.Array
    opening: jax.Array


def episodes_of(env: envs.Env, traj: Trajectory) -> Episodes:
    """The Episodes of a Trajectory [B, H] of `env` (ee_pos after step t: the observation before step t + 1)."""
    ee = jnp.concatenate([traj.obs["ee_pos"][:, 1:], traj.final_obs["ee_pos"][:, None]], axis=1)
    phi = jnp.concatenate([traj.obs["phi"], traj.final_obs["phi"][:, None]], axis=1)
    return Episodes(traj.success[:, -1], traj.final_metrics["dist"], traj.action, ee, phi, traj.final_obs["gripper"][:, 0])


def replay(env: envs.Env, actions: jax.Array, reset_keys: jax.Array) -> Episodes:
    """Replay actions [B, H, 8] open loop by step index (`envs.core.replay_policy`) in the episodes
    `env.reset(reset_keys[i])` (`envs.run.run_episodes` with exact_reset), so that plans made from
    `initial_conditions(env, reset_keys)` are replayed in the same episodes."""
    traj = run_episodes(env, replay_policy(), {"actions": actions}, reset_keys, params_axis="episode",
                        exact_reset=True, max_batch=int(reset_keys.shape[0]))
    return episodes_of(env, traj)


def expert_actions(env: envs.Env, reset_keys: jax.Array, key: jax.Array) -> jax.Array:
    """The scripted expert's joint targets + gripper [B, H, 8] for the episodes of `reset_keys`.

    With the "lift" trigger the expert's plan is first executed to find the change step, then
    made again with it (`envs.expert.demonstrate`); the replay reaches the same change step.
    """
    c = expert.ExpertConfig()

    def one(k_reset, k_mode):
        state = env.reset(k_reset)
        plan, _ = expert.plan_for(env, state, k_mode, c)
        if env.config.goal_change_trigger == "lift":
            first, _ = expert.execute(env, state, expert.plan_actions(env, state, plan)[0])
            state = state.replace(info=dict(state.info, change_step=first.info["change_step"]))
            plan, _ = expert.plan_for(env, state, k_mode, c)
        q = sawyer.ik_path(env.kin, plan.pos, plan.rot, state.obs["qpos"])
        return jnp.concatenate([q, plan.grip[:, None]], axis=1).astype(jnp.float32)

    return jax.jit(jax.vmap(one))(reset_keys, jax.random.split(key, reset_keys.shape[0]))


# --------------------------------------------------------------------------- evaluation


class Evaluation(NamedTuple):
    """Per-episode results of `evaluate` (n episodes).

    Fields:
      success: [n] bool.  final_dist: [n] block-to-goal distance (m).  mode: [n] planned grasp mode
      (the task's; -1 for the expert).  ee_pos: [n_keep, H, 3] end-effector paths of the first
      episodes.  path: [n_keep, T, 5] their planned task-space paths (empty for the expert).
      replanned: [n] bool, the plan was replaced after the target moved.  replan_step: [n] the
      first step of the new plan (-1 where none).  stages: how far each episode got,
      `envs.stages.task_stages` ({stage: [n] bool, "xy_err": [n] m, ...}).
    """

    success: np.ndarray
    final_dist: np.ndarray
    mode: np.ndarray
    ee_pos: np.ndarray
    path: np.ndarray
    replanned: np.ndarray | None = None
    replan_step: np.ndarray | None = None
    stages: dict | None = None


def evaluate(env: envs.Env, model: SceneModel | None, reset_keys: jax.Array, method: str = "plan", *,
             batch: int = 64, alpha: float = 1.0, lqt_r: float = 1e-2, n_keep: int = 4, progress=None,
             replan: bool | None = None) -> Evaluation:
    """Plan and execute `method` ("plan", "independent" or "expert") in the episodes of `reset_keys`.

    For each chunk of `batch` keys: read the reset states (`initial_conditions`), plan
    (`plan_batch`, or the expert's plan), then replay the joint targets open loop
    (`replay`) or, with `replan`, execute them replacing the plan of
    every episode whose target moves (`hsmm.scene_replan.run_replanned`). The episode i is
    `env.reset(reset_keys[i])`, so another method given the same keys (e.g.
    `jax.random.split(jax.random.key(seed), n)`) sees the same object and target poses.

    Args:
      env: a pick_place or stack env made with max_batch >= batch (Warp contact buffer).
      model: the learned skills (unused for "expert").
      reset_keys: [n] PRNG keys.
      progress: optional callable(done_episodes) after each chunk.
      replan: replace the plans when the target moves; None: when the env's target can move
        (goal_change_prob > 0). The expert always reacts (its own schedule).
    Returns:
      Evaluation with per-episode success and final distance.
    """
    if method not in ("plan", "independent", "expert"):
        raise ValueError(f"method: expected 'plan', 'independent' or 'expert', got {method!r}")
    if env.name not in MANIPULATION:
        raise ValueError(f"env: expected a {MANIPULATION} scene, got {env.name!r}")
    n = int(reset_keys.shape[0])
    if n < 1:
        raise ValueError(f"reset_keys: expected >= 1 keys, got {n}")
    if model is None and method != "expert":
        raise ValueError(f"model: method {method!r} needs the learned skills, got None")
    if n_keep < 0:
        raise ValueError(f"n_keep: expected >= 0 episodes to keep, got {n_keep}")
    replan = env.config.goal_change_prob > 0 if replan is None else bool(replan)
    succ, dist, modes, ees, paths, replanned, steps, stages = [], [], [], [], [], [], [], []
    for lo in range(0, n, batch):
        keys = reset_keys[lo:lo + batch]
        m = keys.shape[0]
        if m < batch and n > batch:  # pad the last chunk to the compiled batch size (repeat keys, drop results)
            keys = jnp.concatenate([keys, reset_keys[:batch - m]])
        k = keys.shape[0]
        rp, rstep = np.zeros(k, bool), np.full(k, -1)
        if method == "expert":
            acts = expert_actions(env, keys, jax.random.fold_in(jax.random.key(12345), lo))
            ep = replay(env, jax.block_until_ready(acts), keys)
            mode, path = np.full(k, -1), np.zeros((0,))
        else:
            init = jax.block_until_ready(initial_conditions(env, keys))
            pl = jax.block_until_ready(plan_batch(model, env, init, method, alpha=alpha, lqt_r=lqt_r))
            mode, path = np.asarray(pl.mode), np.asarray(pl.path)
            if replan:
                from hsmm import scene_replan  # here: a module-top import would be a cycle (it imports this module)

                r = scene_replan.run_replanned(env, model, pl, init, keys, method, alpha=alpha, lqt_r=lqt_r)
                ep, rp, rstep = r.episodes, np.asarray(r.replanned), np.asarray(r.replan_step)
            else:
                ep = replay(env, pl.actions, keys)
        ep = jax.block_until_ready(ep)
        succ.append(np.asarray(ep.success)[:m])
        stages.append(task_stages(env.name, np.asarray(ep.phi)[:m], np.asarray(ep.opening)[:m], succ[-1]))
        dist.append(np.asarray(ep.final_dist)[:m])
        modes.append(mode[:m])
        replanned.append(rp[:m])
        steps.append(rstep[:m])
        if not ees or sum(len(e) for e in ees) < n_keep:
            ees.append(np.asarray(ep.ee_pos[:n_keep]))
            if path.size:
                paths.append(path[:n_keep])
        if progress is not None:
            progress(min(lo + batch, n))
    ee = np.concatenate(ees)[:n_keep]
    return Evaluation(np.concatenate(succ), np.concatenate(dist), np.concatenate(modes), ee,
                      np.concatenate(paths)[:n_keep] if paths else np.zeros((0,)), np.concatenate(replanned),
                      np.concatenate(steps), {k: np.concatenate([st[k] for st in stages]) for k in stages[0]})
