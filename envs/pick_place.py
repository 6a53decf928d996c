"""Pick and place: grasp a 5 cm block, put it at a target; the target may move after the grasp.

Success (issue 5): the block's centre is within `success_radius` (3 cm) of the *current*
target, the block is released (finger opening above `release_opening`) and resting (block
speed below `rest_speed` and its centre within 1 cm of the table-resting height).
phi = block xyz + current target xyz [6]; frames: world, block (initial pose: A = R_z(yaw),
b = position), target (A = I, b = current target).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from envs import core, sawyer


@dataclasses.dataclass(frozen=True)
class Config(core.EnvConfig):
    """Pick-and-place settings (plus EnvConfig's).

    Attributes:
      block_low, block_high: (x, y) box of the block's initial position (m).
      target_low, target_high: (x, y) box of the targets (m).
      min_separation: least xy distance between block and target (m).
      yaw_range: (lo, hi) of the block's initial yaw (rad).
      success_radius, release_opening, rest_speed: the success test.
    """

    horizon: int = 280
    goal_change_time: tuple[float, float] = (2.7, 3.7)
    block_low: tuple[float, float] = (0.5, -0.25)
    block_high: tuple[float, float] = (0.72, 0.05)
    target_low: tuple[float, float] = (0.5, -0.05)
    target_high: tuple[float, float] = (0.72, 0.25)
    min_separation: float = 0.12
    yaw_range: tuple[float, float] = (-0.4, 0.4)
    success_radius: float = 0.03
    release_opening: float = 0.7
    rest_speed: float = 0.05


def default_config() -> Config:
    return Config()


def sample_xy(key, low, high, avoid, min_sep, n_tries: int = 16):
    """A uniform xy point in [low, high] at least `min_sep` from `avoid` (rejection, fixed tries)."""
    pts = jax.random.uniform(key, (n_tries, 2), minval=jnp.asarray(low), maxval=jnp.asarray(high))
    ok = jnp.linalg.norm(pts - avoid[:2], axis=1) >= min_sep
    return pts[jnp.argmax(ok)]


def block_rest_z() -> float:
    return sawyer.TABLE_Z + sawyer.BLOCK_HALF


class PickPlace(core.Env):
    name = "pick_place"
    n_phi = 6
    contacts_per_env = 24

    def __init__(self, config):
        super().__init__(config)
        m = self.mj_model
        j = m.joint("block").id
        self.block_qadr = int(m.jnt_qposadr[j])
        self.block_dadr = int(m.jnt_dofadr[j])

    def _reset_task(self, key):
        c = self.config
        kb, ky, kt0, kt1, ks = jax.random.split(key, 5)
        bxy = jax.random.uniform(kb, (2,), minval=jnp.asarray(c.block_low), maxval=jnp.asarray(c.block_high))
        yaw = jax.random.uniform(ky, (), minval=c.yaw_range[0], maxval=c.yaw_range[1])
        z = block_rest_z()
        t0 = sample_xy(kt0, c.target_low, c.target_high, bxy, c.min_separation)
        t1 = sample_xy(kt1, c.target_low, c.target_high, bxy, c.min_separation)
        block = jnp.array([bxy[0], bxy[1], z])
        qpos = jnp.asarray(self.home_qpos)
        qpos = qpos.at[self.block_qadr:self.block_qadr + 3].set(block)
        qpos = qpos.at[self.block_qadr + 3:self.block_qadr + 7].set(core.yaw_quat(yaw))
        info = self.sample_schedule(ks, jnp.array([t0[0], t0[1], z]), jnp.array([t1[0], t1[1], z]))
        info.update(block_pos0=block, block_yaw0=yaw)
        return qpos, info

    def _task(self, data, info):
        c = self.config
        target = info["goal"]
        block = data.qpos[self.block_qadr:self.block_qadr + 3]
        speed = jnp.linalg.norm(data.qvel[self.block_dadr:self.block_dadr + 3])
        dist = jnp.linalg.norm(block - target)
        opening = self.gripper_opening(data)
        released = opening > c.release_opening
        resting = (speed < c.rest_speed) & (jnp.abs(block[2] - block_rest_z()) < 0.01)
        success = (dist < c.success_radius) & released & resting
        ee = data.site_xpos[self.ee_site]
        reward = -dist - 0.5 * jnp.linalg.norm(ee - block)
        frames = core.stack_frames(core.world_frame(),
                                   (core.yaw_rotation(info["block_yaw0"]), info["block_pos0"]),
                                   (jnp.eye(3), target))
        metrics = {"dist": dist, "released": released, "resting": resting}
        return jnp.concatenate([block, target]), reward, success, metrics, frames
