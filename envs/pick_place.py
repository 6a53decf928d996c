"""Pick and place: grasp a 5 cm block, put it at a target; the target may move mid-episode.

Success: the block's centre is within `success_radius` (3 cm) of the *current* target, the
block is released (finger opening above `release_opening`) and resting (block speed below
`rest_speed` and its centre within 1 cm of the table-resting height).
phi = block xyz, current target xyz, cos and sin of the block's yaw [8]; psi asks for a top or
a side grasp; frames: world, block (initial pose: A = R_z(yaw), b = position), target (A = I,
b = current target).

Protocols (`PROTOCOLS`, applied by `envs.make(..., protocol=...)`):
  - "random": the block anywhere in a 22 x 30 cm box with yaw in +-0.4 rad, top or side
    grasps asked for at random, the target moved at a random time in 2.7-3.7 s (half the
    episodes by default).
  - "paper" (Zhang et al. 2019, Fig. 3 right): the block at one preset pose, top grasps only,
    and the target moved in every episode right after the grasp, once the block is lifted 2 cm,
    to a new random target.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import core, sawyer
from lfd_common import geometry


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
    p_side: float = 0.5
    block_low: tuple[float, float] = (0.5, -0.25)
    block_high: tuple[float, float] = (0.72, 0.05)
    target_low: tuple[float, float] = (0.5, -0.05)
    target_high: tuple[float, float] = (0.72, 0.25)
    min_separation: float = 0.12
    yaw_range: tuple[float, float] = (-0.4, 0.4)
    success_radius: float = 0.03
    release_opening: float = 0.7
    rest_speed: float = 0.05

    def __post_init__(self):
        check_layout(self, "block", "target")
        core.check_positive(success_radius=self.success_radius, release_opening=self.release_opening,
                            rest_speed=self.rest_speed)


PRESET_BLOCK = (0.61, -0.10)  # the paper protocol's block position (m), the centre of the random box
PROTOCOLS = {
    "random": {},
    "paper": {"block_low": PRESET_BLOCK, "block_high": PRESET_BLOCK, "yaw_range": (0.0, 0.0), "p_side": 0.0,
              "goal_change_prob": 1.0, "goal_change_trigger": "lift"},
}


def default_config() -> Config:
    return Config()


def check_layout(config, obj: str, other: str) -> None:
    """Ranges low <= high, and an `other` point (target / base) at least `min_separation` from
    the `obj` block reachable wherever the block starts (checked on a grid of block starts)."""
    lo_o, hi_o = getattr(config, f"{obj}_low"), getattr(config, f"{obj}_high")
    lo_t, hi_t = getattr(config, f"{other}_low"), getattr(config, f"{other}_high")
    core.check_box(f"{obj}_low, {obj}_high", lo_o, hi_o)
    core.check_box(f"{other}_low, {other}_high", lo_t, hi_t)
    core.check_box("yaw_range", config.yaw_range[:1], config.yaw_range[1:])
    if not (np.isfinite(config.min_separation) and config.min_separation >= 0):
        raise ValueError(f"min_separation: expected a finite value >= 0 (m), got {config.min_separation}")
    grid = np.stack(np.meshgrid(*(np.linspace(lo_o[i], hi_o[i], 9) for i in range(2))), -1).reshape(-1, 2)
    corners = np.array([[x, y] for x in (lo_t[0], hi_t[0]) for y in (lo_t[1], hi_t[1])])
    farthest = np.linalg.norm(grid[:, None] - corners[None], axis=-1).max(axis=1)
    # rejection sampling must find a point: ask for a margin of one fifth of the separation
    if farthest.min() < 1.2 * config.min_separation:
        raise ValueError(f"min_separation: {config.min_separation} m cannot be kept from every {obj} start in "
                         f"{lo_o}..{hi_o} with {other}s in {lo_t}..{hi_t} (farthest reachable "
                         f"{farthest.min():.3f} m at the worst start)")


def sample_xy(key, low, high, avoid, min_sep, n_tries: int = 32):
    """A uniform xy point in [low, high] at least `min_sep` from `avoid`: the first of `n_tries`
    uniform draws that is far enough (rejection sampling with a fixed budget), or the farthest
    draw if none is (`check_layout` makes that rare by asking for a margin)."""
    pts = jax.random.uniform(key, (n_tries, 2), minval=jnp.asarray(low), maxval=jnp.asarray(high))
    dist = jnp.linalg.norm(pts - avoid[:2], axis=1)
    ok = dist >= min_sep
    return pts[jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(dist))]


def block_rest_z() -> float:
    return sawyer.TABLE_Z + sawyer.BLOCK_HALF


class PickPlace(core.Env):
    name = "pick_place"
    n_phi = 8
    n_phi_points = 2
    contacts_per_env = 24

    def __init__(self, config):
        super().__init__(config)
        m = self.mj_model
        j = m.joint("block").id
        self.block_qadr = int(m.jnt_qposadr[j])
        self.block_dadr = int(m.jnt_dofadr[j])

    def _reset_task(self, key):
        c = self.config
        kb, ky, kt0, kt1, ks, km = jax.random.split(key, 6)
        bxy = jax.random.uniform(kb, (2,), minval=jnp.asarray(c.block_low), maxval=jnp.asarray(c.block_high))
        yaw = jax.random.uniform(ky, (), minval=c.yaw_range[0], maxval=c.yaw_range[1])
        z = block_rest_z()
        t0 = sample_xy(kt0, c.target_low, c.target_high, bxy, c.min_separation)
        t1 = sample_xy(kt1, c.target_low, c.target_high, bxy, c.min_separation)
        block = jnp.array([bxy[0], bxy[1], z])
        qpos = jnp.asarray(self.home_qpos)
        qpos = qpos.at[self.block_qadr:self.block_qadr + 3].set(block)
        qpos = qpos.at[self.block_qadr + 3:self.block_qadr + 7].set(geometry.yaw_quat(yaw))
        info = self.sample_schedule(ks, jnp.array([t0[0], t0[1], z]), jnp.array([t1[0], t1[1], z]))
        info.update(block_pos0=block, block_yaw0=yaw, grasp_mode=self.sample_grasp_mode(km))
        return qpos, info

    def block_rise(self, data, info):
        return data.qpos[self.block_qadr + 2] - info["block_pos0"][2]

    def _task(self, data, info):
        c = self.config
        target = info["goal"]
        block = data.qpos[self.block_qadr:self.block_qadr + 3]
        yaw = geometry.yaw_of(data.qpos[self.block_qadr + 3:self.block_qadr + 7])
        speed = jnp.linalg.norm(data.qvel[self.block_dadr:self.block_dadr + 3])
        dist = jnp.linalg.norm(block - target)
        opening = self.gripper_opening(data)
        released = opening > c.release_opening
        resting = (speed < c.rest_speed) & (jnp.abs(block[2] - block_rest_z()) < 0.01)
        success = (dist < c.success_radius) & released & resting
        ee = data.site_xpos[self.ee_site]
        reward = -dist - 0.5 * jnp.linalg.norm(ee - block)
        frames = core.stack_frames(core.world_frame(),
                                   (geometry.yaw_rotation(info["block_yaw0"]), info["block_pos0"]),
                                   (jnp.eye(3), target))
        metrics = {"dist": dist, "released": released, "resting": resting}
        phi = jnp.concatenate([block, target, jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])])
        return phi, reward, success, metrics, frames
