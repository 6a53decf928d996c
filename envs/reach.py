"""Reach: bring the end effector to a goal point; the goal may jump once mid-episode.

Success: the end effector is within `success_radius` (2 cm) of the *current* goal at
the end of the episode (`metrics["success"]` is that test at every step; read the last one).
phi = the current goal xyz [3]; frames: world, goal (A = I, b = goal).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs import core


@dataclasses.dataclass(frozen=True)
class Config(core.EnvConfig):
    """Reach settings (plus EnvConfig's).

    Attributes:
      goal_low, goal_high: box the goals are drawn from (m, world).
      qpos_noise: uniform noise (rad) on the initial joint angles.
      success_radius: the success distance (m).
    """

    horizon: int = 120
    goal_change_time: tuple[float, float] = (0.8, 1.6)
    goal_low: tuple[float, float, float] = (0.45, -0.3, 0.08)
    goal_high: tuple[float, float, float] = (0.8, 0.3, 0.4)
    qpos_noise: float = 0.02
    success_radius: float = 0.02

    def __post_init__(self):
        core.check_box("goal_low, goal_high", self.goal_low, self.goal_high)
        if not (np.isfinite(self.qpos_noise) and self.qpos_noise >= 0):
            raise ValueError(f"qpos_noise: expected a finite value >= 0 (rad), got {self.qpos_noise}")
        core.check_positive(success_radius=self.success_radius)


PROTOCOLS = {"random": {}, "paper": {}}  # the paper's reacher is this scene: the goal jumps once mid-way

def default_config() -> Config:
    return Config()


class Reach(core.Env):
    name = "reach"
    n_phi = 3
    contacts_per_env = 0

    def _reset_task(self, key):
        c = self.config
        k0, k1, k2, k3 = jax.random.split(key, 4)
        lo, hi = jnp.asarray(c.goal_low), jnp.asarray(c.goal_high)
        g0 = jax.random.uniform(k0, (3,), minval=lo, maxval=hi)
        g1 = jax.random.uniform(k1, (3,), minval=lo, maxval=hi)
        qpos = jnp.asarray(self.home_qpos)
        qpos = qpos.at[self.arm_qadr].add(jax.random.uniform(k3, (7,), minval=-c.qpos_noise, maxval=c.qpos_noise))
        return qpos, dict(self.sample_schedule(k2, g0, g1), grasp_mode=jnp.int32(-1))

    def _task(self, data, info):
        goal = info["goal"]
        ee = data.site_xpos[self.ee_site]
        dist = jnp.linalg.norm(ee - goal)
        frames = core.stack_frames(core.world_frame(), (jnp.eye(3), goal))
        return goal, -dist, dist < self.config.success_radius, {"dist": dist}, frames
