"""MJX Sawyer scenes (reach, pick_place, stack), kinematics, scripted expert and datasets.

    env = envs.make("pick_place", impl="warp", horizon=200)
    state = jax.jit(env.reset)(key)
    state = jax.jit(env.step)(state, action)          # action [8]: 7 joint targets + gripper
    traj, metrics = envs.rollout(env, policy, params, key, n_envs=64, horizon=200)
"""

from __future__ import annotations

import ctypes.util
import dataclasses
import os

# Headless machines with an EGL library: let mujoco.Renderer use EGL unless the user chose a GL
# backend (this must happen before mujoco is first imported; envs/render.py explains the
# choices). Without libEGL, MUJOCO_GL=egl would make `import mujoco` itself fail.
if not os.environ.get("DISPLAY") and ctypes.util.find_library("EGL"):
    os.environ.setdefault("MUJOCO_GL", "egl")

from envs.core import TASKS, Env, EnvConfig, Policy, State, Trajectory, default_impl, rollout

__all__ = ["TASKS", "Env", "EnvConfig", "Policy", "State", "Trajectory", "default_config", "default_impl",
           "make", "rollout"]


def _registry():
    from envs import pick_place, reach, stack

    return {
        "reach": (reach.Reach, reach.Config),
        "pick_place": (pick_place.PickPlace, pick_place.Config),
        "stack": (stack.Stack, stack.Config),
    }


def default_config(name: str) -> EnvConfig:
    """The default config of scene `name`."""
    reg = _registry()
    if name not in reg:
        raise ValueError(f"name: expected one of {tuple(reg)}, got {name!r}")
    return reg[name][1]()


def make(name: str, config: EnvConfig | None = None, **overrides) -> Env:
    """Build scene `name` ("reach", "pick_place", "stack") from its default config + overrides."""
    reg = _registry()
    if name not in reg:
        raise ValueError(f"name: expected one of {tuple(reg)}, got {name!r}")
    cls, cfg_cls = reg[name]
    config = cfg_cls() if config is None else config
    fields = {f.name for f in dataclasses.fields(cfg_cls)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"overrides: unknown config fields {unknown} for {name!r}; expected some of {sorted(fields)}")
    return cls(dataclasses.replace(config, **overrides))
