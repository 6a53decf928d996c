"""Replanning of the scene skills when the target moves mid-episode, batched over episodes.

The plans of `hsmm.scene_planner.plan_batch` are made from the poses at reset. When an
episode's target moves (pick_place: to goal_1), the skills after the grasp are planned again
from the state the episode is in, at the new task parameters, and the episode goes on with the
new plan.

When. Let t_c be the first step at which the env's target is no longer the one at reset (it
is goal_1 from `info["change_step"]` on: a step drawn at reset by the "time" trigger, the step
the block is 2 cm above its start by the "lift" trigger; read here only once the target has
moved, as phi shows it; a change to the same place, as in stack, is none) and t_g the reset
plan's first transport step. Reach and grasp see only the world and object frames,
so the plan is replaced at t_r = max(t_c, t_g), after t_r actions.

From where. The robot's point in the skills' task space, xi = (p, g, s), and its velocity:

    x_0 = (xi_r, dxi_r),   xi_r = (FK(q_r), g_r, s_r),   dxi_r = (J(q) dq, 0, 0),

q_r the joint targets the env holds at t_r (`data.ctrl`: the last command), g_r its gripper
command, s_r = angle(R_0, R(q_r)) / angle(R_0, R_g) the rotation progress of the commanded wrist
(R_0 the home rotation, R_g = A_obj R_rel the learned grasp rotation of the task's mode at the
object frame) and J(q) dq the end-effector velocity of the measured joints (q, dq).

What. The cascade of the skills after the grasp (transport, place, release) with its emissions
at the task parameters of step t_r (the block's frame; the target and grasp frames at goal_1), and the
modified Viterbi over the task mode's states from xi_r to the reset plan's goal:

    s*_{0:T'-1} = argmax_s P(s_{0:T'-1} | xi_0 = xi_r, (g, s)_{T'-1} = (0, 1), s_{T'-1} an end state of release),

T' the three skills' summed mean lengths, pi uniform over the states of the skill the reset plan
is in at t_r (a plan replaced in mid-transport need not go back to the transport's first state).
LQT from x_0 (the command's position and velocity continuous at t_r), the rotation
slerp(R_0, R_g, s) and IK warm-started at q_r follow; the path's row 0 is x_0 (the command
already applied), its rows 1, 2, ... give the actions of steps t_r, t_r + 1, ....
"independent" is replaced the same way, by the three skills' reproductions from xi_r.

How, batched (`run_replanned`): (a) the reset plans run in a `lax.while_loop` over the batch,
each episode frozen once t >= t_r (its state kept by `mjx.Data.where`, which leaves the Warp
backend's contact buffer, shared by the batch, whole), until every episode is frozen or done;
(b) one jit(vmap) replan from the frozen states (`replan_batch`); (c) the frozen episodes go on
with the new actions. An episode whose target does not move runs in pass (a) alone, with the
actions of the open-loop replay (`hsmm.scene_planner.replay`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import sawyer
from envs.expert import PHASE_NAMES
from envs.run import check_batch
from hsmm.scene_planner import (_STATIC, Episodes, ScenePlan, _planner_args, _sequence, _task_frames, _track,
                                grasp_orientation)
from hsmm.scenes import SceneModel
from lfd_common import geometry

POST_GRASP = PHASE_NAMES.index("transport")  # the first skill after the grasp, the first that sees the target


def _replan_one(casc, allowed, grasp_rot, frames_A, frames_b, q_cmd, g_cmd, qpos, qvel, q_home, mode, skill_now, *,
                method, horizon, horizons, frame_names, **track):
    kin = sawyer.default_kinematics()
    _, rot0 = sawyer.fk(kin, q_home)
    p_cmd, r_cmd = sawyer.fk(kin, q_cmd)
    rg = grasp_orientation(grasp_rot, frames_A, mode)
    s_cmd = jnp.clip(geometry.rotation_angle(rot0, r_cmd) / jnp.maximum(geometry.rotation_angle(rot0, rg), 1e-6), 0.0, 1.0)
    start = jnp.concatenate([p_cmd, jnp.stack([g_cmd, s_cmd]).astype(p_cmd.dtype)])
    vel = jax.jvp(lambda q: sawyer.fk(kin, q)[0], (qpos,), (qvel,))[1]
    x0 = jnp.concatenate([start, vel.astype(start.dtype), jnp.zeros(2, start.dtype)])
    tf = _task_frames(frame_names, frames_A, frames_b, rg)
    log_init = jnp.where(casc.skill_of_state == skill_now, 0.0, -jnp.inf).astype(casc.params.log_init.dtype)
    pl = _sequence(method, casc, allowed, tf, start, mode, horizon=horizon, horizons=horizons, log_init=log_init)
    y, actions, ik_pos = _track(pl, x0, rot0, rg, q_cmd, first_row=1, **track)
    return ScenePlan(y, pl.states, pl.skill, mode.astype(jnp.int32), actions, ik_pos, start)


@functools.partial(jax.jit, static_argnames=_STATIC)
def _replan_kernel(casc, allowed, grasp_rot, *per_episode, **static):
    return jax.vmap(functools.partial(_replan_one, casc, allowed, grasp_rot, **static))(*per_episode)


def replan_batch(model: SceneModel, env: envs.Env, state: envs.State, init: dict, skill_now, method: str = "plan", *,
                 alpha: float = 1.0, lqt_r: float = 1e-2) -> ScenePlan:
    """Plans of the skills after the grasp from the episodes' current states (module docstring).

    Args:
      state: a batch of env states [B] (the replan step t_r of each episode): the held joint
        targets and gripper command, the measured joints, the frames (the target's current).
      init: the episodes' `initial_conditions` (the home joints give R_0).
      skill_now: [B] int, the skill (2 transport, 3 place, 4 release) the reset plan is in at t_r.
    Returns:
      ScenePlan with start = (FK(q_r), g_r, s_r), path row 0 = start, actions [B, H, 8]: row j
      the action of step t_r + j; states / skill in the five-skill cascade's indices.
    """
    casc, allowed, rot, static = _planner_args(model, env, method, alpha, lqt_r, POST_GRASP)
    info = state.info
    pl = _replan_kernel(casc, allowed, rot, info["frames_A"], info["frames_b"], state.data.ctrl[:, :7],
                        info["gripper_cmd"], state.obs["qpos"], state.obs["qvel"], init["qpos"],
                        jnp.asarray(info["grasp_mode"], jnp.int32),
                        jnp.asarray(skill_now, jnp.int32) - POST_GRASP, **static)
    # indices of the five-skill cascade: the skills' states shifted, the failure state last
    off = sum(s.n_states for s in model.skills[:POST_GRASP])
    n_real = casc.offsets[-1]
    n_full = sum(s.n_states for s in model.skills) + 1
    states = jnp.where(pl.states < 0, pl.states, jnp.where(pl.states >= n_real, n_full - 1, pl.states + off))
    return pl._replace(states=states, skill=jnp.where(pl.skill < 0, pl.skill, pl.skill + POST_GRASP))


# --------------------------------------------------------------------------- execution


class Replanned(NamedTuple):
    """Outcome of `run_replanned` (B episodes).

    Fields:
      episodes: Episodes (the actions applied: the reset plan's, then the replan's from t_r).
      replanned: [B] bool, the plan was replaced (the target moved before the last step).
      replan_step: [B] int32 t_r, the first step of the new plan (-1 where none).
      change_step: [B] int32 the env's step from which goal_1 applies (`envs.core.NO_CHANGE` if never).
      plan: the replans (`replan_batch`; rows of episodes not replanned unused), None if no
        episode replanned.
    """

    episodes: Episodes
    replanned: jax.Array
    replan_step: jax.Array
    change_step: jax.Array
    plan: ScenePlan | None


def _select(live, new, old):
    """`new` where live, else `old` (one episode, inside vmap). mjx.Data.where keeps the Warp
    backend's contact buffer, which the worlds of a batch share, out of the per-episode select."""
    data = new.data.where(~live, old.data)
    rest = jax.tree.map(lambda a, b: jnp.where(live, a, b), new.replace(data=None), old.replace(data=None))
    return rest.replace(data=data)


def _moved(info):
    """[B] bool: the env's current target is not the one at reset."""
    return jnp.any(info["goal"] != info["goal_0"], axis=-1)


@functools.lru_cache(maxsize=8)
def _compiled_reset_states(env):
    return jax.jit(jax.vmap(env.reset))


@functools.lru_cache(maxsize=16)
def _compiled_advance(env, stop_at_change: bool):
    """jit of: step a batch of episodes by their own step counters through actions [B, H, 8],
    recording action, end-effector position and phi (`Episodes`) per step, until every episode is done (or, with
    stop_at_change, frozen at its replan step: its target moved and t >= replan_from)."""
    H = int(env.config.horizon)

    def live_of(st, replan_from):
        t = st.info["step"]
        live = t < H
        if stop_at_change:
            live = live & ~(_moved(st.info) & (t >= replan_from))
        return live

    def run(state, act, ee, phi, actions, replan_from):
        rows = jnp.arange(actions.shape[0])

        def body(c):
            st, act, ee, phi = c
            live = live_of(st, replan_from)
            t = jnp.minimum(st.info["step"], H - 1)
            a = actions[rows, t]
            st = jax.vmap(_select)(live, jax.vmap(env.step)(st, a), st)
            act = act.at[rows, t].set(jnp.where(live[:, None], a, act[rows, t]))
            ee = ee.at[rows, t].set(jnp.where(live[:, None], st.obs["ee_pos"], ee[rows, t]))
            phi = phi.at[rows, t + 1].set(jnp.where(live[:, None], st.obs["phi"], phi[rows, t + 1]))
            return st, act, ee, phi

        return jax.lax.while_loop(lambda c: jnp.any(live_of(c[0], replan_from)), body, (state, act, ee, phi))

    return jax.jit(run)


def run_replanned(env: envs.Env, model: SceneModel, plan: ScenePlan, init: dict, reset_keys: jax.Array,
                  method: str = "plan", *, alpha: float = 1.0, lqt_r: float = 1e-2) -> Replanned:
    """Execute the reset plans `plan` (`plan_batch` of `init` = `initial_conditions(env, reset_keys)`)
    in the episodes of `reset_keys`, replacing each episode's plan when its target moves: passes
    (a)-(c) of the module docstring. An episode whose target does not move gets the actions of
    `hsmm.scene_planner.replay` exactly."""
    if method not in ("plan", "independent"):
        raise ValueError(f"method: expected 'plan' or 'independent', got {method!r}")
    H = int(env.config.horizon)
    n = int(reset_keys.shape[0])
    check_batch(env, n, H)
    skill = np.asarray(plan.skill)
    replan_from = jnp.asarray(np.argmax(skill >= POST_GRASP, axis=1), jnp.int32)  # t_g
    state = _compiled_reset_states(env)(reset_keys)
    phi0 = state.obs["phi"]
    empty = (jnp.zeros((n, H, 8), jnp.float32), jnp.zeros((n, H, 3), jnp.float32),
             jnp.zeros((n, H + 1, phi0.shape[-1]), phi0.dtype).at[:, 0].set(phi0))
    state, act, ee, phi = _compiled_advance(env, True)(state, *empty, plan.actions, replan_from)
    step = np.asarray(state.info["step"])
    need = (step < H) & np.asarray(_moved(state.info))
    new = None
    if need.any():
        now = np.clip(skill[np.arange(n), np.minimum(step, skill.shape[1] - 1)], POST_GRASP, len(PHASE_NAMES) - 1)
        new = replan_batch(model, env, state, init, now, method, alpha=alpha, lqt_r=lqt_r)
        t_r = np.where(need, step, H)[:, None]
        t = np.arange(H)[None]
        rows = jnp.take_along_axis(new.actions, jnp.asarray(np.clip(t - t_r, 0, H - 1))[..., None], axis=1)
        actions = jnp.where(jnp.asarray(t >= t_r)[..., None], rows, plan.actions)
        state, act, ee, phi = _compiled_advance(env, False)(state, act, ee, phi, actions, replan_from)
    episodes = Episodes(state.metrics["success"], state.metrics["dist"], act, ee, phi, state.obs["gripper"][:, 0])
    return Replanned(episodes, jnp.asarray(need),
                     jnp.asarray(np.where(need, step, -1), jnp.int32), state.info["change_step"], new)


