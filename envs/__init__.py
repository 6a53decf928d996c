"""MJX Sawyer scenes (reach, pick_place, stack), kinematics, scripted expert and datasets.

    env = envs.make("pick_place", impl="warp", horizon=200)   # protocol="paper": the paper's preset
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

from envs import pick_place, reach, stack
from envs.core import GRASP_MODES, PHYSICS, PROTOCOLS, TASKS, Env, EnvConfig, Policy, State, default_impl
from envs.run import Trajectory, rollout

__all__ = ["GRASP_MODES", "PHYSICS", "PROTOCOLS", "TASKS", "Env", "EnvConfig", "Policy", "State", "Trajectory", "default_config",
           "default_impl", "make", "protocol_overrides", "rollout", "state_dims"]


def _registry():
    return {
        "reach": (reach.Reach, reach.Config, reach.PROTOCOLS),
        "pick_place": (pick_place.PickPlace, pick_place.Config, pick_place.PROTOCOLS),
        "stack": (stack.Stack, stack.Config, stack.PROTOCOLS),
    }


def default_config(name: str) -> EnvConfig:
    """The default config of scene `name`."""
    reg = _registry()
    if name not in reg:
        raise ValueError(f"name: expected one of {tuple(reg)}, got {name!r}")
    return reg[name][1]()


def state_dims(name: str) -> dict[str, int]:
    """The observation sizes of scene `name` that a learned model is built for: n_phi (phi
    entries), n_phi_points (phi's leading xyz points) and n_psi (task description entries)."""
    reg = _registry()
    if name not in reg:
        raise ValueError(f"name: expected one of {tuple(reg)}, got {name!r}")
    cls = reg[name][0]
    return {"n_phi": cls.n_phi, "n_phi_points": cls.n_phi_points, "n_psi": len(TASKS) + len(GRASP_MODES)}


def protocol_overrides(name: str, protocol: str) -> dict:
    """The config fields that scene `name`'s protocol ("random" or "paper") sets, with
    `protocol` itself (each scene module's PROTOCOLS and docstring say what they are)."""
    reg = _registry()
    if name not in reg:
        raise ValueError(f"name: expected one of {tuple(reg)}, got {name!r}")
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {PROTOCOLS}, got {protocol!r}")
    return dict(reg[name][2][protocol], protocol=protocol)


def make(name: str, config: EnvConfig | None = None, *, protocol: str = "random", physics: str = "reference",
         **overrides) -> Env:
    """Build scene `name` ("reach", "pick_place", "stack"): its default config (or `config`),
    then the protocol's preset (`protocol_overrides`), then the named physics settings
    (`envs.PHYSICS[physics]`: "reference", or "fast" / "fastest", which trade fidelity to C
    MuJoCo for 2x / 3x the env-steps/s), then `overrides`."""
    reg = _registry()
    if name not in reg:
        raise ValueError(f"name: expected one of {tuple(reg)}, got {name!r}")
    if physics not in PHYSICS:
        raise ValueError(f"physics: expected one of {tuple(PHYSICS)}, got {physics!r}")
    cls, cfg_cls, _ = reg[name]
    config = cfg_cls() if config is None else config
    fields = {f.name for f in dataclasses.fields(cfg_cls)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"overrides: unknown config fields {unknown} for {name!r}; expected some of {sorted(fields)}")
    return cls(dataclasses.replace(config, **{**protocol_overrides(name, protocol), **PHYSICS[physics], **overrides}))
