"""Scripted expert: task-space keypoint plans, minimum-jerk segments, IK, executed in the scene.

A plan is K keypoints (time t_k, end-effector position p_k, rotation R_k, gripper command g_k)
and a skill-phase label per segment (PHASE_NAMES). Between keypoints the position follows a
quintic with zero end velocity and acceleration (Flash & Hogan 1985 minimum jerk):

    p(tau) = p_0 + v_0 D tau + a_0 D^2 tau^2 / 2 + c_3 tau^3 + c_4 tau^4 + c_5 tau^5,  tau in [0, 1],

which for v_0 = a_0 = 0 is p_0 + (p_1 - p_0)(10 tau^3 - 15 tau^4 + 6 tau^5); the rotation is
slerped and the gripper interpolated with the same profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5.

When the scene's goal moves at time t_c, the plan is re-made from t_c. With the "time" trigger
t_c comes from the schedule drawn at reset (`State.info`); with the "lift" trigger the plan
without a change is executed once to find the step at which the block's lift moves the
target, and the demonstration reacts from the next action on, the first that sees the new
target in phi: the segment under way is replaced by a quintic starting from the current position,
velocity and acceleration (continuous up to acceleration) to the re-planned keypoint, and the
later keypoints shift by the change in arrival time. The task-space path goes through
damped-least-squares IK (`sawyer.ik_path`) to joint targets, which the scene executes.

Grasp modes (the task's `info["grasp_mode"]`, drawn by the scene, `core.GRASP_MODES`): 0 from
above (gripper z down, fingers closing across a block face), 1 from the side (gripper z
horizontal along the block face normal closest to the radial direction from the robot, palm up).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import core, sawyer
from envs.core import SIDE
from lfd_common import geometry

PHASE_NAMES = ("reach", "grasp", "transport", "place", "release")


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Timing (s) and geometry (m) of the scripted plans.

    Attributes:
      t_approach, t_approach_side (side grasps turn the wrist further), t_descend, t_close, t_squeeze, t_lift, t_transport, t_place, t_open,
        t_retreat: segment durations of the pick plans.
      t_reach, t_hold: move and settle durations of the reach plan.
      standoff: pre-grasp distance from the grasp pose along the approach direction.
      lift: lift height above the grasp / place poses.
      place_clearance: height above the resting pose at which the block is released.
      grasp_dz_above: end-effector height above the block centre for top grasps.
      replan_min, replan_max: bounds on the duration of a re-planned segment.
      settle: time after the last keypoint counted in a demonstration's length.
    """

    t_approach: float = 1.0
    t_approach_side: float = 1.8
    t_descend: float = 0.6
    t_close: float = 0.4
    t_squeeze: float = 0.1
    t_lift: float = 0.6
    t_transport: float = 1.0
    t_place: float = 0.6
    t_open: float = 0.3
    t_retreat: float = 0.5
    t_reach: float = 1.0
    t_hold: float = 0.1
    standoff: float = 0.10
    lift: float = 0.12
    place_clearance: float = 0.004
    grasp_dz_above: float = 0.006
    replan_min: float = 0.6
    replan_max: float = 1.2
    settle: float = 0.5


class Keypoints(NamedTuple):
    """A plan: K keypoints, K - 1 segments.

    Attributes:
      t: [K] keypoint times (s), non-decreasing.
      pos: [K, 3] end-effector positions.
      rot: [K, 3, 3] end-effector rotations.
      grip: [K] gripper commands (0 open, 1 closed).
      phase: [K - 1] int32 phase label of each segment (after the last keypoint: the last label).
    """

    t: jax.Array
    pos: jax.Array
    rot: jax.Array
    grip: jax.Array
    phase: jax.Array


class Plan(NamedTuple):
    """A sampled task-space plan on the control grid (T steps).

    Attributes:
      pos: [T, 3] end-effector targets; rot: [T, 3, 3]; grip: [T] gripper commands;
      phase: [T] int32 phase labels; end_time: [] time of the last (re-timed) keypoint (s).
    """

    pos: jax.Array
    rot: jax.Array
    grip: jax.Array
    phase: jax.Array
    end_time: jax.Array


def quintic(p0, v0, a0, p1, duration, t):
    """Quintic from (p0, v0, a0) at time 0 to (p1, 0, 0) at `duration`, evaluated at t (clipped)."""
    d = jnp.maximum(duration, 1e-6)
    t = jnp.clip(t, 0.0, d)
    h = p1 - p0
    c3 = (20 * h - 12 * v0 * d - 3 * a0 * d * d) / (2 * d ** 3)
    c4 = (-30 * h + 16 * v0 * d + 3 * a0 * d * d) / (2 * d ** 4)
    c5 = (12 * h - 6 * v0 * d - a0 * d * d) / (2 * d ** 5)
    return p0 + v0 * t + 0.5 * a0 * t * t + c3 * t ** 3 + c4 * t ** 4 + c5 * t ** 5


def _segment(kp: Keypoints, t):
    return jnp.clip(jnp.searchsorted(kp.t, t, side="right") - 1, 0, kp.t.shape[0] - 2)


def eval_keypoints(kp: Keypoints, t, start=None):
    """Plan value at time t: (pos [3], rot [3, 3], grip [], phase []).

    `start` = (segment j, t_s, p_s, v_s, a_s, R_s, g_s, phase_s) replaces segment j's start by a
    moving state (a re-planned segment); None evaluates the plain plan.
    """
    s = _segment(kp, t)
    t0, t1 = kp.t[s], kp.t[s + 1]
    p0, v0, a0 = kp.pos[s], jnp.zeros(3), jnp.zeros(3)
    r0, g0, ph = kp.rot[s], kp.grip[s], kp.phase[s]
    if start is not None:
        j, ts, ps, vs, as_, rs, gs, phs = start
        sel = s == j
        t0 = jnp.where(sel, ts, t0)
        p0, v0, a0 = (jnp.where(sel, ps, p0), jnp.where(sel, vs, v0), jnp.where(sel, as_, a0))
        r0, g0, ph = jnp.where(sel, rs, r0), jnp.where(sel, gs, g0), jnp.where(sel, phs, ph)
    dur = t1 - t0
    pos = quintic(p0, v0, a0, kp.pos[s + 1], dur, t - t0)
    sigma = geometry.min_jerk((t - t0) / jnp.maximum(dur, 1e-6))
    rot = geometry.slerp(r0, kp.rot[s + 1], sigma)
    grip = g0 + (kp.grip[s + 1] - g0) * sigma
    last = t >= kp.t[-1]
    ph = jnp.where(last, kp.phase[-1], ph)
    return pos, rot, grip, ph


def replanned(kp_a: Keypoints, kp_b: Keypoints, t_change, config: ExpertConfig, phase_override=None):
    """Keypoints of plan B re-timed from t_change and the moving start of its first segment."""
    j = _segment(kp_a, t_change)
    pos_a = lambda t: eval_keypoints(kp_a, t)[0]
    p = pos_a(t_change)
    v = jax.jacfwd(pos_a)(t_change)
    a = jax.jacfwd(jax.jacfwd(pos_a))(t_change)
    _, r, g, ph = eval_keypoints(kp_a, t_change)
    ph = ph if phase_override is None else jnp.asarray(phase_override, ph.dtype)
    arrival = t_change + jnp.clip(kp_a.t[j + 1] - t_change, config.replan_min, config.replan_max)
    delay = arrival - kp_a.t[j + 1]
    idx = jnp.arange(kp_a.t.shape[0])
    t_b = jnp.where(idx > j, kp_a.t + delay, kp_a.t)
    return kp_b._replace(t=t_b), (j, t_change, p, v, a, r, g, ph)


def sample_plan(kp_a: Keypoints, kp_b: Keypoints, t_change, times, config: ExpertConfig,
                phase_override=None) -> Plan:
    """Plan A before t_change, the re-planned plan B from t_change on, sampled at `times` [T]."""
    kp_b, start = replanned(kp_a, kp_b, t_change, config, phase_override)
    a = jax.vmap(lambda t: eval_keypoints(kp_a, t))(times)
    b = jax.vmap(lambda t: eval_keypoints(kp_b, t, start))(times)
    use_b = times >= t_change
    pick = lambda x, y: jnp.where(use_b.reshape((-1,) + (1,) * (x.ndim - 1)), y, x)
    pos, rot, grip, phase = (pick(x, y) for x, y in zip(a, b))
    # plan B (re-timed) is followed whenever the change comes within the sampled times, also
    # after plan A's end (a reach goal moved once the first goal was reached)
    end = jnp.where(t_change <= times[-1], kp_b.t[-1], kp_a.t[-1])
    return Plan(pos, rot, grip, phase.astype(jnp.int32), end)


# ------------------------------------------------------------------------ grasp geometry
DOWN = np.array([0.0, 0.0, -1.0], np.float32)  # numpy: a jnp constant made while a trace imports this module leaks


def _face_normals(yaw):
    ang = yaw + jnp.arange(4) * (jnp.pi / 2)
    return jnp.stack([jnp.cos(ang), jnp.sin(ang), jnp.zeros(4)], axis=1)


def grasp_rotation(mode, block_pos, block_yaw):
    """End-effector rotation [3, 3] (columns x_g, y_g, z_g) for a grasp of a block.

    Above: z_g = down, y_g (finger axis) = the face normal closest to -y (the home wrist).
    Side: z_g = the face normal closest to the radial direction, y_g = (z_y, -z_x, 0), x_g up.
    """
    normals = _face_normals(block_yaw)
    y_above = normals[jnp.argmax(normals @ jnp.array([0.0, -1.0, 0.0]))]
    rot_above = jnp.stack([jnp.cross(y_above, DOWN), y_above, DOWN], axis=1)
    radial = block_pos * jnp.array([1.0, 1.0, 0.0])
    radial = radial / jnp.linalg.norm(radial)
    z_side = normals[jnp.argmax(normals @ radial)]
    y_side = jnp.array([z_side[1], -z_side[0], 0.0])
    rot_side = jnp.stack([jnp.cross(y_side, z_side), y_side, z_side], axis=1)
    return jnp.where(mode == SIDE, rot_side, rot_above)


def pick_keypoints(ee0, rot0, block, block_yaw, place, mode, c: ExpertConfig) -> Keypoints:
    """Approach, grasp, lift, transport, place, release, retreat (10 keypoints, 9 segments)."""
    rg = grasp_rotation(mode, block, block_yaw)
    approach = rg[:, 2]
    up = jnp.array([0.0, 0.0, 1.0])
    offset = jnp.where(mode == SIDE, jnp.zeros(3), c.grasp_dz_above * up)
    back = jnp.where(mode == SIDE, -c.standoff * approach, c.standoff * up)
    grasp = block + offset
    put = place + offset + c.place_clearance * up
    retreat = jnp.where(mode == SIDE, put - c.standoff * approach + 0.03 * up, put + c.standoff * up)
    pos = jnp.stack([ee0, grasp + back, grasp, grasp, grasp, grasp + c.lift * up,
                     put + c.lift * up, put, put, retreat])
    t_app = jnp.where(mode == SIDE, c.t_approach_side, c.t_approach)
    durs = jnp.array([0.0, t_app, c.t_descend, c.t_close, c.t_squeeze, c.t_lift,
                      c.t_transport, c.t_place, c.t_open, c.t_retreat])
    rot = jnp.stack([rot0] + [rg] * 9)
    grip = jnp.array([0, 0, 0, 1, 1, 1, 1, 1, 0, 0], jnp.float32)
    phase = jnp.array([0, 0, 1, 1, 2, 2, 3, 4, 4], jnp.int32)
    return Keypoints(jnp.cumsum(durs), pos, rot, grip, phase)


def reach_keypoints(ee0, rot0, goal, c: ExpertConfig) -> Keypoints:
    pos = jnp.stack([ee0, goal, goal])
    t = jnp.array([0.0, c.t_reach, c.t_reach + c.t_hold])
    return Keypoints(t, pos, jnp.stack([rot0] * 3), jnp.zeros(3, jnp.float32), jnp.array([0, 4], jnp.int32))


# ------------------------------------------------------------------------ demonstrations
class Demo(NamedTuple):
    """One executed demonstration (T = horizon control steps; batch with vmap).

    Attributes:
      qpos, qvel: [T, 7] observed before each action; action: [T, 8]; ee_pos: [T, 3];
      phi: [T, n_phi]; psi: [5]; phase: [T] int32; grasp_mode: [] int32 (-1 for reach);
      frames_A: [P, 3, 3], frames_b: [P, 3] at the end; success: [] bool at the end;
      length: [] int32 valid steps (plan end + settle); gripper_obs: [T] measured opening;
      ik_error: [] max |p_des - fk(q_target)| along the path (m);
      sim_qpos: [T, nq] the full simulator qpos (blocks included; for rendering);
      goal: [T, 3] the scene's current goal at each step (schedule applied).
    """

    qpos: jax.Array
    qvel: jax.Array
    action: jax.Array
    ee_pos: jax.Array
    phi: jax.Array
    psi: jax.Array
    phase: jax.Array
    grasp_mode: jax.Array
    frames_A: jax.Array
    frames_b: jax.Array
    success: jax.Array
    length: jax.Array
    gripper_obs: jax.Array
    ik_error: jax.Array
    sim_qpos: jax.Array
    goal: jax.Array


def plan_for(env: core.Env, state: core.State, key: jax.Array, c: ExpertConfig):
    """The expert's task-space plan for a freshly reset scene (its schedule included):
    (Plan, grasp mode). The mode is the task's (`info["grasp_mode"]`); `key` is not used."""
    del key
    dt, T = env.config.ctrl_dt, env.config.horizon
    times = (jnp.arange(T) + 1.0) * dt  # action t is the target for the end of step t
    q0 = state.obs["qpos"]
    ee0, rot0 = sawyer.fk(env.kin, q0)
    info = state.info
    # a lift-triggered change shows in the observation after step change_step: react from there
    react = dt if env.config.goal_change_trigger == "lift" else 0.0
    tc = jnp.where(info["change_step"] < T, info["change_step"] * dt + react, 1e6)
    if env.name == "reach":
        kp_a = reach_keypoints(ee0, rot0, info["goal_0"], c)
        kp_b = reach_keypoints(ee0, rot0, info["goal_1"], c)
        return sample_plan(kp_a, kp_b, tc, times, c, phase_override=0), jnp.int32(-1)
    mode = info["grasp_mode"]
    block, yaw = info["block_pos0"], info["block_yaw0"]
    kp_a = pick_keypoints(ee0, rot0, block, yaw, info["goal_0"], mode, c)
    kp_b = pick_keypoints(ee0, rot0, block, yaw, info["goal_1"], mode, c)
    return sample_plan(kp_a, kp_b, tc, times, c), mode


def plan_actions(env: core.Env, state: core.State, plan: Plan) -> tuple[jax.Array, jax.Array]:
    """(actions [T, 8], max IK position error (m)): the plan through damped-least-squares IK."""
    q_path = sawyer.ik_path(env.kin, plan.pos, plan.rot, state.obs["qpos"])
    p_ik = jax.vmap(lambda q: sawyer.fk(env.kin, q)[0])(q_path)
    ik_error = jnp.max(jnp.linalg.norm(p_ik - plan.pos, axis=-1))
    return jnp.concatenate([q_path, plan.grip[:, None]], axis=1).astype(jnp.float32), ik_error


def execute(env: core.Env, state: core.State, actions: jax.Array):
    """Step `env` through `actions` [T, 8]: (final State, (obs, success, sim qpos, goal) per step)."""
    def body(s, a):
        nxt = env.step(s, a)
        return nxt, (s.obs, nxt.metrics["success"], s.data.qpos, s.info["goal"])

    return jax.lax.scan(body, state, actions)


def demonstrate(env: core.Env, key: jax.Array, config: ExpertConfig = ExpertConfig()) -> Demo:
    """Reset `env`, plan, solve IK along the plan and execute it for `horizon` steps (with the
    "lift" trigger, first without the change to find its step: module docstring)."""
    k_reset, k_plan = jax.random.split(key)
    state = env.reset(k_reset)
    plan, mode = plan_for(env, state, k_plan, config)
    if env.config.goal_change_trigger == "lift" and env.name != "reach":
        first, _ = execute(env, state, plan_actions(env, state, plan)[0])
        state = state.replace(info=dict(state.info, change_step=first.info["change_step"]))
        plan, mode = plan_for(env, state, k_plan, config)
    actions, ik_error = plan_actions(env, state, plan)
    final, (obs, succ, sim_qpos, goal) = execute(env, state, actions)
    length = jnp.minimum(jnp.ceil((plan.end_time + config.settle) / env.config.ctrl_dt), env.config.horizon)
    return Demo(qpos=obs["qpos"], qvel=obs["qvel"], action=actions, ee_pos=obs["ee_pos"], phi=obs["phi"],
                psi=state.obs["psi"], phase=plan.phase, grasp_mode=mode, frames_A=final.info["frames_A"],
                frames_b=final.info["frames_b"], success=succ[-1], length=length.astype(jnp.int32),
                gripper_obs=obs["gripper"][:, 0], ik_error=ik_error, sim_qpos=sim_qpos, goal=goal)


@functools.lru_cache(maxsize=16)
def _compiled_demos(env: core.Env, n: int, config: ExpertConfig):
    return jax.jit(lambda key: jax.vmap(lambda k: demonstrate(env, k, config))(jax.random.split(key, n)))


def demonstrations(env: core.Env, key: jax.Array, n: int, config: ExpertConfig = ExpertConfig()) -> Demo:
    """`n` expert demonstrations under one jit(vmap) (leading axis n)."""
    if int(n) < 1:
        raise ValueError(f"n: expected >= 1, got {n}")
    if env.impl == "warp" and n * env.contacts_per_env > env.naconmax:
        raise ValueError(f"n: {n} envs need naconmax >= {n * env.contacts_per_env}, the env has {env.naconmax}")
    return _compiled_demos(env, int(n), config)(key)


def frame_names(task: str) -> tuple[str, ...]:
    return {"reach": ("world", "goal"), "pick_place": ("world", "block", "target"),
            "stack": ("world", "block_a", "block_b")}[task]


def to_numpy(demo: Demo) -> dict[str, Any]:
    return {k: np.asarray(v) for k, v in demo._asdict().items()}
