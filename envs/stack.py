"""Stack: put block_a on block_b.

Success: block_a rests on top of block_b (xy distance within `xy_tolerance`, 1.5 cm; its centre
one block height above block_b's within 1 cm), released (finger opening above
`release_opening`) and resting (both blocks slower than `rest_speed`).
phi = block_a xyz, block_b xyz, cos and sin of block_a's yaw [8]; psi asks for a top or a side
grasp; frames: world, block_a (initial pose), block_b (initial pose); the goal is the top of
block_b (no goal change by default).

Protocols (`PROTOCOLS`, applied by `envs.make(..., protocol=...)`):
  - "random": both blocks anywhere in their boxes with yaw in +-0.4 rad, top or side grasps.
  - "paper" (Zhang et al. 2019, block stacking): block_a at one preset pose, top grasps only;
    block_b, the place to stack on, at a random position (given in phi) with zero yaw.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from envs import core, sawyer
from envs.pick_place import PRESET_BLOCK, block_rest_z, check_layout, sample_xy
from lfd_common import geometry


@dataclasses.dataclass(frozen=True)
class Config(core.EnvConfig):
    """Stacking settings (plus EnvConfig's).

    Attributes:
      block_low, block_high: (x, y) box of block_a's initial position (m).
      base_low, base_high: (x, y) box of block_b's position (m).
      min_separation: least xy distance between the blocks (m).
      yaw_range: (lo, hi) of both blocks' initial yaw (rad).
      xy_tolerance, release_opening, rest_speed: the success test.
    """

    horizon: int = 280
    goal_change_prob: float = 0.0
    p_side: float = 0.5
    goal_change_time: tuple[float, float] = (2.7, 3.7)
    block_low: tuple[float, float] = (0.5, -0.25)
    block_high: tuple[float, float] = (0.72, 0.05)
    base_low: tuple[float, float] = (0.5, -0.05)
    base_high: tuple[float, float] = (0.72, 0.25)
    min_separation: float = 0.12
    yaw_range: tuple[float, float] = (-0.4, 0.4)
    xy_tolerance: float = 0.015
    release_opening: float = 0.7
    rest_speed: float = 0.05

    def __post_init__(self):
        check_layout(self, "block", "base")
        core.check_positive(xy_tolerance=self.xy_tolerance, release_opening=self.release_opening,
                            rest_speed=self.rest_speed)


PROTOCOLS = {
    "random": {},
    "paper": {"block_low": PRESET_BLOCK, "block_high": PRESET_BLOCK, "yaw_range": (0.0, 0.0), "p_side": 0.0},
}


def default_config() -> Config:
    return Config()


class Stack(core.Env):
    name = "stack"
    n_phi = 8
    n_phi_points = 2
    contacts_per_env = 40

    def __init__(self, config):
        super().__init__(config)
        m = self.mj_model
        self.a_qadr = int(m.jnt_qposadr[m.joint("block_a").id])
        self.a_dadr = int(m.jnt_dofadr[m.joint("block_a").id])
        self.b_qadr = int(m.jnt_qposadr[m.joint("block_b").id])
        self.b_dadr = int(m.jnt_dofadr[m.joint("block_b").id])

    def _reset_task(self, key):
        c = self.config
        ka, kya, kb, kyb, ks, km = jax.random.split(key, 6)
        axy = jax.random.uniform(ka, (2,), minval=jnp.asarray(c.block_low), maxval=jnp.asarray(c.block_high))
        bxy = sample_xy(kb, c.base_low, c.base_high, axy, c.min_separation)
        ya = jax.random.uniform(kya, (), minval=c.yaw_range[0], maxval=c.yaw_range[1])
        yb = jax.random.uniform(kyb, (), minval=c.yaw_range[0], maxval=c.yaw_range[1])
        z = block_rest_z()
        a = jnp.array([axy[0], axy[1], z])
        b = jnp.array([bxy[0], bxy[1], z])
        qpos = jnp.asarray(self.home_qpos)
        qpos = qpos.at[self.a_qadr:self.a_qadr + 3].set(a).at[self.a_qadr + 3:self.a_qadr + 7].set(geometry.yaw_quat(ya))
        qpos = qpos.at[self.b_qadr:self.b_qadr + 3].set(b).at[self.b_qadr + 3:self.b_qadr + 7].set(geometry.yaw_quat(yb))
        top = b + jnp.array([0.0, 0.0, 2 * sawyer.BLOCK_HALF])
        info = self.sample_schedule(ks, top, top)
        info.update(block_pos0=a, block_yaw0=ya, base_pos0=b, base_yaw0=yb, grasp_mode=self.sample_grasp_mode(km))
        return qpos, info

    def block_rise(self, data, info):
        return data.qpos[self.a_qadr + 2] - info["block_pos0"][2]

    def _task(self, data, info):
        c = self.config
        a = data.qpos[self.a_qadr:self.a_qadr + 3]
        b = data.qpos[self.b_qadr:self.b_qadr + 3]
        va = jnp.linalg.norm(data.qvel[self.a_dadr:self.a_dadr + 3])
        vb = jnp.linalg.norm(data.qvel[self.b_dadr:self.b_dadr + 3])
        xy = jnp.linalg.norm(a[:2] - b[:2])
        on_top = (xy < c.xy_tolerance) & (jnp.abs(a[2] - b[2] - 2 * sawyer.BLOCK_HALF) < 0.01)
        released = self.gripper_opening(data) > c.release_opening
        resting = (va < c.rest_speed) & (vb < c.rest_speed)
        success = on_top & released & resting
        top = b + jnp.array([0.0, 0.0, 2 * sawyer.BLOCK_HALF])
        ee = data.site_xpos[self.ee_site]
        reward = -jnp.linalg.norm(a - top) - 0.5 * jnp.linalg.norm(ee - a)
        frames = core.stack_frames(core.world_frame(),
                                   (geometry.yaw_rotation(info["block_yaw0"]), info["block_pos0"]),
                                   (geometry.yaw_rotation(info["base_yaw0"]), info["base_pos0"]))
        metrics = {"dist": jnp.linalg.norm(a - top), "xy_dist": xy, "on_top": on_top, "released": released,
                   "resting": resting}
        yaw = geometry.yaw_of(data.qpos[self.a_qadr + 3:self.a_qadr + 7])
        phi = jnp.concatenate([a, b, jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])])
        return phi, reward, success, metrics, frames
