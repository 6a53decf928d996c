"""The Sawyer model: scene loading, pure-JAX forward kinematics and damped-least-squares IK.

The kinematic chain (body offsets, hinge axes, joint ranges) is read from the compiled MjModel,
so `fk` is the same function MuJoCo's `mj_kinematics` computes for the end-effector site:

    T_ee(q) = prod_{b in chain} Trans(p_b) Rot(quat_b) Rot(axis_b, q_b)  .  Trans(p_site) Rot(quat_site)

`ik` minimises ||p_des - p(q)||^2 + w_R^2 ||e_R(q)||^2 + mu ||q - q_rest||^2 over the joint box by
damped Gauss-Newton steps (Levenberg-Marquardt / damped least squares, Nakamura & Hanafusa 1986):

    dq = (J^T J + (lambda + mu) I)^{-1} (J^T r - mu (q - q_rest)),   q <- clip(q + dq, lower, upper)

with r = [p_des - p(q); w_R e_R(q)], e_R = 1/2 sum_i R[:, i] x R_des[:, i] (the orientation error
whose Jacobian is the angular Jacobian to first order).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from lfd_common import geometry

ASSETS = Path(__file__).resolve().parent / "assets"
ARM_JOINTS = tuple(f"right_j{i}" for i in range(7))
FINGER_JOINTS = ("finger_l", "finger_r")
EE_SITE = "ee"
HOME_QPOS = np.array([0.0, -1.18, 0.0, 2.18, 0.0, 0.57, 3.3161], np.float32)
FINGER_OPEN = 0.04  # opening of each finger (m) when fully open
BLOCK_HALF = 0.025  # half edge of the blocks (m)
TABLE_Z = 0.0       # height of the table top (m)
N_ARM = 7


def load_model(scene: str) -> mujoco.MjModel:
    """Compile `envs/assets/<scene>.xml` (a scene of `envs.TASKS`, or "sawyer" for the arm alone)."""
    if not (ASSETS / f"{scene}.xml").is_file():
        models = sorted(p.stem for p in ASSETS.glob("*.xml"))
        raise ValueError(f"scene: expected the name of a model in {ASSETS} ({', '.join(models)}), got {scene!r}")
    return mujoco.MjModel.from_xml_path(str(ASSETS / f"{scene}.xml"))


class ArmKinematics(NamedTuple):
    """The chain from the world to the end-effector site (arrays; B bodies, 7 of them jointed).

    Attributes:
      body_pos: [B, 3] each chain body's position in its parent frame.
      body_rot: [B, 3, 3] each chain body's rotation in its parent frame.
      joint_index: [B] int, the arm joint (0..6) rotating the body about its local z, or -1.
      site_pos: [3] the end-effector site's position in the last body's frame.
      site_rot: [3, 3] its rotation in the last body's frame.
      lower, upper: [7] joint ranges (rad).
    """

    body_pos: np.ndarray
    body_rot: np.ndarray
    joint_index: np.ndarray
    site_pos: np.ndarray
    site_rot: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


def arm_kinematics(m: mujoco.MjModel) -> ArmKinematics:
    """Extract the world -> `ee` site chain of model `m` (float64 numpy arrays)."""
    site = m.site(EE_SITE)
    chain = []
    b = int(site.bodyid[0])
    while b != 0:
        chain.append(b)
        b = int(m.body_parentid[b])
    chain = chain[::-1]
    arm_ids = [m.joint(n).id for n in ARM_JOINTS]
    joint_index = []
    for b in chain:
        jid = [j for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])]
        if jid:
            if len(jid) != 1 or jid[0] not in arm_ids:
                raise ValueError(f"chain body {m.body(b).name} has unexpected joints {jid}")
            j = jid[0]
            if not (np.allclose(m.jnt_axis[j], [0, 0, 1]) and np.allclose(m.jnt_pos[j], 0)):
                raise ValueError("arm joints must be hinges about the body z axis at the body origin")
            joint_index.append(arm_ids.index(j))
        else:
            joint_index.append(-1)
    f32 = lambda x: np.asarray(x, np.float64)  # cast to the dtype of q in fk
    return ArmKinematics(
        body_pos=f32(m.body_pos[chain]),
        body_rot=f32(np.stack([geometry.quat_to_mat(np.asarray(m.body_quat[b], np.float64)) for b in chain])),
        joint_index=np.asarray(joint_index, np.int32),
        site_pos=f32(m.site_pos[site.id]),
        site_rot=f32(geometry.quat_to_mat(np.asarray(m.site_quat[site.id], np.float64))),
        lower=f32(m.jnt_range[arm_ids, 0]),
        upper=f32(m.jnt_range[arm_ids, 1]),
    )


@functools.lru_cache(maxsize=None)
def default_kinematics() -> ArmKinematics:
    """The chain of the project's Sawyer model (cached)."""
    return arm_kinematics(load_model("sawyer"))


def fk(kin: ArmKinematics, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """End-effector site pose for joint angles q [7]: (position [3], rotation [3, 3], world).

    Pure JAX (differentiable, vmappable); equals `mj_kinematics`'s `site_xpos` / `site_xmat`.
    """
    dtype = q.dtype
    pos = jnp.zeros(3, dtype)
    rot = jnp.eye(3, dtype=dtype)
    for i in range(len(kin.joint_index)):  # a fixed chain of ~9 bodies (not a loop over time)
        pos = pos + rot @ jnp.asarray(kin.body_pos[i], dtype)
        rot = rot @ jnp.asarray(kin.body_rot[i], dtype)
        j = int(kin.joint_index[i])
        if j >= 0:
            rot = rot @ geometry.yaw_rotation(q[j])
    pos = pos + rot @ jnp.asarray(kin.site_pos, dtype)
    rot = rot @ jnp.asarray(kin.site_rot, dtype)
    return pos, rot


def rotation_error(rot: jax.Array, rot_des: jax.Array) -> jax.Array:
    """e_R = 1/2 sum_i R[:, i] x R_des[:, i] [3]: zero iff R = R_des (for errors below pi/2)."""
    return 0.5 * jnp.sum(jnp.cross(rot.T, rot_des.T), axis=0)


class IKConfig(NamedTuple):
    """Damped-least-squares settings.

    Attributes:
      n_iter: Gauss-Newton iterations.
      damping: lambda, Levenberg-Marquardt damping (m^2).
      posture: mu, weight of ||q - q_rest||^2 (a small pull towards the rest posture).
      rot_weight: w_R, metres per radian of orientation error.
      limit_margin: distance kept from the joint limits (rad).
    """

    n_iter: int = 60
    damping: float = 1e-4
    posture: float = 1e-5
    rot_weight: float = 0.3
    limit_margin: float = 0.02


def ik(
    kin: ArmKinematics,
    pos: jax.Array,
    rot: jax.Array | None,
    q_init: jax.Array,
    q_rest: jax.Array | None = None,
    config: IKConfig = IKConfig(),
) -> jax.Array:
    """Joint angles q [7] that put the end-effector at `pos` [3] with rotation `rot` [3, 3].

    `rot=None` solves for the position only. Damped least squares with a posture term, clipped
    to the joint ranges (module docstring); `config.n_iter` fixed iterations (jit friendly).
    """
    dtype = q_init.dtype
    q_rest = q_init if q_rest is None else q_rest
    lo = jnp.asarray(kin.lower, dtype) + config.limit_margin
    hi = jnp.asarray(kin.upper, dtype) - config.limit_margin

    def residual(q):
        p, r = fk(kin, q)
        if rot is None:
            return pos - p
        return jnp.concatenate([pos - p, config.rot_weight * rotation_error(r, rot)])

    def body(q, _):
        r = residual(q)
        jac = -jax.jacfwd(residual)(q)  # d(model output)/dq, so that r ~ jac dq
        lhs = jac.T @ jac + (config.damping + config.posture) * jnp.eye(N_ARM, dtype=dtype)
        rhs = jac.T @ r - config.posture * (q - q_rest)
        dq = jnp.linalg.solve(lhs, rhs)
        return jnp.clip(q + dq, lo, hi), None

    q, _ = jax.lax.scan(body, jnp.clip(q_init, lo, hi), None, length=config.n_iter)
    return q


def ik_path(
    kin: ArmKinematics,
    pos: jax.Array,
    rot: jax.Array,
    q0: jax.Array,
    config: IKConfig = IKConfig(n_iter=8),
    first_iter: int = 80,
) -> jax.Array:
    """Joint path q [T, 7] tracking a task-space path pos [T, 3], rot [T, 3, 3].

    The first point is solved from `q0` with `first_iter` iterations; each later point is warm
    started from the previous solution (a `lax.scan` over time) and pulled towards it (posture).
    """
    q_first = ik(kin, pos[0], rot[0], q0, q0, config._replace(n_iter=first_iter))

    def step(q_prev, x):
        p, r = x
        q = ik(kin, p, r, q_prev, q_prev, config)
        return q, q

    _, qs = jax.lax.scan(step, q_first, (pos, rot))
    return qs
