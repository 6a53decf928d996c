"""Rotations and the minimum-jerk profile used by the scenes, the expert and the skill models.

Every function takes numpy or jax arrays and returns the same kind: numpy in (Python numbers
included), numpy out; jax arrays or tracers in, jax out. Quaternions are (w, x, y, z).
"""

from __future__ import annotations

from types import ModuleType

import jax
import jax.numpy as jnp
import numpy as np


def _xp(*xs) -> ModuleType:
    """jax.numpy when any argument is a jax array (or tracer), else numpy."""
    return jnp if any(isinstance(x, jax.Array) for x in xs) else np


def min_jerk(tau):
    """s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on tau clipped to [0, 1], itself clipped to [0, 1].

    Near tau = 1 float32 rounding puts the polynomial up to 8e-7 above 1; the second clip keeps
    a profile (and a gripper command interpolated by it) inside [0, 1].
    """
    xp = _xp(tau)
    tau = xp.clip(tau, 0.0, 1.0)
    return xp.clip(tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau * tau), 0.0, 1.0)


def rotation_2d(theta):
    """2-D rotation matrices [..., 2, 2] for angles theta [...]."""
    xp = _xp(theta)
    c, s = xp.cos(theta), xp.sin(theta)
    return xp.stack([xp.stack([c, -s], -1), xp.stack([s, c], -1)], -2)


def yaw_rotation(yaw):
    """R_z(yaw) [..., 3, 3] for angles yaw [...]."""
    xp = _xp(yaw)
    c, s = xp.cos(yaw), xp.sin(yaw)
    z, o = xp.zeros_like(c), xp.ones_like(c)
    return xp.stack([xp.stack([c, -s, z], -1), xp.stack([s, c, z], -1), xp.stack([z, z, o], -1)], -2)


def yaw_quat(yaw):
    """Quaternion [4] of R_z(yaw)."""
    xp = _xp(yaw)
    return xp.stack([xp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, xp.sin(yaw / 2)])


def yaw_of(quat):
    """Heading (rad) of a body's x axis in the world xy plane, from its quaternion [4]."""
    xp = _xp(quat)
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    return xp.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def quat_to_mat(q):
    """Rotation matrix [3, 3] of a unit quaternion [4]."""
    xp = _xp(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return xp.stack([
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)]),
        xp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)]),
        xp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]),
    ])


def rotation_angle(r0, r1):
    """Geodesic angle between rotations [3, 3]: arccos((tr(R0^T R1) - 1) / 2)."""
    xp = _xp(r0, r1)
    return xp.arccos(xp.clip((xp.trace(r0.T @ r1) - 1.0) / 2.0, -1.0, 1.0))


def axis_angle_rotation(axis, angle):
    """Rodrigues: the rotation [3, 3] by `angle` about the unit vector `axis` [3]."""
    xp = _xp(axis, angle)
    zero = 0.0 * axis[0]
    k = xp.stack([xp.stack([zero, -axis[2], axis[1]]), xp.stack([axis[2], zero, -axis[0]]),
                  xp.stack([-axis[1], axis[0], zero])])
    return xp.eye(3) + xp.sin(angle) * k + (1 - xp.cos(angle)) * (k @ k)


def slerp(r0, r1, s):
    """R0 exp(s log(R0^T R1)) for rotation matrices [3, 3] (angles below pi)."""
    xp = _xp(r0, r1, s)
    rel = r0.T @ r1
    w = xp.stack([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    n = xp.linalg.norm(w)
    axis = xp.where(n > 1e-8, w / xp.where(n > 1e-8, n, 1.0), xp.asarray([1.0, 0.0, 0.0]))
    return r0 @ axis_angle_rotation(axis, s * rotation_angle(r0, r1))
