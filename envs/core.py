"""Scene machinery shared by reach / pick_place / stack: State, the Env base, backends, policies.

An env is a pure pair `reset(key) -> State`, `step(state, action) -> State` over one scene
(batch with `jax.vmap`). The simulator is MJX with either backend, chosen by `config.impl`:

  - "jax": MJX's XLA implementation (differentiable; the default on GPUs),
  - "warp": MJX's Warp implementation (fast on CPUs; the default there),
  - "auto": "warp" when `jax.default_backend() == "cpu"`, else "jax".

The Warp backend shares one contact buffer of `naconmax` entries among all worlds of a vmapped
batch, so `naconmax` must cover `contacts_per_env * batch` (the default covers a batch of
`max_batch`); MJX's JAX backend allocates the scene's contact pairs per world.

Action (contract): float32 [8] = 7 absolute joint-position targets (clipped to the joint
ranges) + 1 gripper command in [0, 1] (0 open, 1 closed). Each `step` holds the targets for
`ctrl_dt / sim_dt` physics steps.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from envs import sawyer

TASKS = ("reach", "pick_place", "stack")  # the scene names
MANIPULATION = ("pick_place", "stack")  # the scenes with a block to move to a goal
GRASP_MODES = ("top", "side")  # grasp_mode 0 / 1 of the manipulation scenes (-1: none, reach)
ABOVE, SIDE = GRASP_MODES.index("top"), GRASP_MODES.index("side")
PROTOCOLS = ("random", "paper")
# Named physics settings (`envs.make(..., physics=name)`), EnvConfig fields over the model file's.
# "reference" is what every result of the project uses unless it names another. Measured in
# experiments/results/studies/physics_budget_{cpu,h100,h100_speed}.json (MJX-JAX, one H100, batch
# 8192, the moving-arm sweep; the expert over 1000 random-protocol episodes):
#   "fast": 3 physics steps per control step, solver limits, no joint friction: 2.0x the
#     reference's env-steps/s (pick_place 786k, stack 578k); the expert 100.0 / 99.8%
#     (pick_place / stack); blocks within 1.5 mm (median) of C MuJoCo's reference replay; the
#     hsmm plan as under the reference (CPU, 200 episodes: 99.5 / 95.5%, physics_budget_cpu_hsmm.json).
#   "fastest": 2 physics steps: 3.0x (1.18M, 868k); the expert 98.3 / 95.6%, 3.3-3.5 mm.
PHYSICS = {
    "reference": {},
    "fast": {"sim_dt": 0.025 / 3, "solver_tolerance": 1e-6, "solver_iterations": 3, "ls_iterations": 4,
             "joint_friction": 0.0},
    "fastest": {"sim_dt": 0.0125, "solver_tolerance": 1e-6, "solver_iterations": 3, "ls_iterations": 4,
                "joint_friction": 0.0},
}
GOAL_CHANGE_TRIGGERS = ("time", "lift")
# EnvConfig.matmul_precision: "default" leaves JAX's setting alone; the others are jax.lax.Precision names.
MATMUL_PRECISIONS = ("default", "high", "highest")
ACTION_DIM = 8
NO_CHANGE = 2**30  # goal-change step of an episode whose goal never changes


def default_impl() -> str:
    """'warp' on CPUs (MJX's JAX backend is ~100x slower there), 'jax' on accelerators."""
    return "warp" if jax.default_backend() == "cpu" else "jax"


# Shown when an env runs MJX's JAX backend on a CPU (`Env.__init__`).
JAX_ON_CPU_WARNING = (
    "MJX's JAX backend on a CPU: about 100x slower than its Warp backend (which impl='auto' picks "
    "on CPUs), and on a 2-core machine (jaxlib 0.10.2) a vmapped batch of 100 stacking episodes "
    "has hung for good: XLA ran two of MJX's batched Cholesky factorisations at once, "
    "each waiting for helper tasks on the intra-op thread pool whose two threads they occupy. "
    "Keep such batches small or use impl='warp'.")


def resolve_impl(impl: str) -> str:
    if impl == "auto":
        return default_impl()
    if impl not in ("jax", "warp"):
        raise ValueError(f"impl: expected 'auto', 'jax' or 'warp', got {impl!r}")
    return impl


def quiet_warp() -> None:
    """Turn off Warp's info messages (its init banner, one "Module ... load on device ... took ...
    ms" line per kernel module); its warnings and errors still show. Leaves Warp as it is when the
    environment variable LFD_SKILLS_VERBOSE is set to anything but "" or "0" (`python -m
    experiments --verbose` sets it). Applies to messages after the call: call it before Warp
    initialises (`mjx.put_model(..., impl="warp")` does)."""
    import warp  # only where the Warp backend is used

    if os.environ.get("LFD_SKILLS_VERBOSE", "") not in ("", "0"):
        return
    if hasattr(warp, "LOG_WARNING"):  # Warp with log levels (warp.config.quiet is gone or deprecated)
        warp.config.log_level = max(warp.config.log_level, warp.LOG_WARNING)
    else:  # Warp before log levels
        warp.config.quiet = True


@struct.dataclass
class State:
    """One environment's state (a pytree; batch with vmap).

    Attributes:
      data: the mjx.Data of the simulation.
      obs: dict of float32 arrays: "qpos" [7], "qvel" [7], "gripper" [1] (measured finger
        opening, 0 closed .. 1 open), "ee_pos" [3], "phi" [n_phi] (task input: `n_phi_points`
        xyz points, then the scene's other entries), "psi" [5] (task description: one-hot over
        TASKS, then one-hot over GRASP_MODES, all zero for reach).
      reward: [] float32, the scene's shaped reward (negative distances).
      done: [] bool, True once `step >= horizon`.
      metrics: dict of [] arrays, including "success" (bool: the scene's success test now) and
        "dist" (m, the goal distance: ||ee - goal|| (reach), ||block - target|| (pick_place),
        ||block - (bottom block + one block height)|| (stack)).
      info: dict: "step" [] int32 (control steps taken), the goal schedule "goal_0" [3],
        "goal_1" [3], "change_armed" [] bool (the goal will change once), "change_step" []
        int32 (goal_1 applies from that step on; NO_CHANGE until it is known: drawn at reset
        for the time trigger, set when the block is lifted for the lift trigger), "goal" [3]
        (current), "grasp_mode" [] int32 (index into GRASP_MODES; -1 for reach), "frames_A"
        [P, 3, 3], "frames_b" [P, 3] (task frames, world first), "gripper_cmd" [] float32 (last command), plus scene extras.
    """

    data: mjx.Data
    obs: dict[str, jax.Array]
    reward: jax.Array
    done: jax.Array
    metrics: dict[str, jax.Array]
    info: dict[str, Any]


class Policy(NamedTuple):
    """A pure policy: `init(params, obs, key) -> carry`, `apply(params, obs, carry, key) -> (action, carry)`."""

    init: Callable[..., Any]
    apply: Callable[..., Any]


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Settings common to all scenes (each scene's Config extends it).

    Attributes:
      ctrl_dt: control period (s): one `step`.
      sim_dt: physics time step (s).
      horizon: episode length in control steps (`done` afterwards).
      impl: "auto" | "jax" | "warp" (module docstring).
      max_batch: the largest batch the Warp contact buffer is sized for (naconmax = 0 only).
      naconmax: Warp contact buffer size shared by a batch (0: contacts_per_env * max_batch).
      njmax: constraint rows per world (0: the scene's default).
      goal_change_prob: probability that an episode's goal (reach) / target (pick_place)
        moves once, mid-episode.
      goal_change_trigger: "time": the change happens at a uniform time in goal_change_time;
        "lift": right after the grasp, at the first step the block is `lift_height` above its
        start height (manipulation scenes).
      goal_change_time: (lo, hi) seconds: uniform range of the change time ("time" trigger).
      lift_height: block rise (m) that fires the "lift" trigger.
      p_side: probability that an episode's task asks for a side grasp (manipulation scenes;
        the mode is part of the task description psi).
      protocol: the protocol this config was made for ("random" or "paper"; `envs.make`
        applies the scene's preset, recorded here so result files can name it).
      solver_iterations, ls_iterations, solver_tolerance: the constraint solver's iteration
        limit, line-search iteration limit and tolerance (0: the model file's 5, 8 and 1e-8).
      joint_friction: scale of the joints' dry friction (frictionloss; 1: the model file's,
        0: none, which also drops its constraint rows from the solver).
      matmul_precision: the float32 matrix-product precision of the physics (MJX's steps and
        forward passes are traced under `jax.default_matmul_precision` of it, which sets the
        products that name no precision of their own): "default", the platform's (TF32 tensor
        cores on recent NVIDIA GPUs, full float32 on CPUs), or another of `MATMUL_PRECISIONS`,
        e.g. "highest" for full float32 on a GPU too. The JAX backend's alone: Warp's kernels
        make no XLA products.
      The physics settings default to the model file's, which every result of the project uses;
      the others are for measuring what the physics costs (`experiments.studies.physics_budget`).
    """

    ctrl_dt: float = 0.025
    sim_dt: float = 0.005
    horizon: int = 120
    impl: str = "auto"
    max_batch: int = 4096
    naconmax: int = 0
    njmax: int = 0
    goal_change_prob: float = 0.5
    goal_change_trigger: str = "time"
    goal_change_time: tuple[float, float] = (0.8, 1.6)
    lift_height: float = 0.02
    p_side: float = 0.0
    protocol: str = "random"
    solver_iterations: int = 0
    ls_iterations: int = 0
    solver_tolerance: float = 0.0
    joint_friction: float = 1.0
    matmul_precision: str = "default"

    @property
    def n_substeps(self) -> int:
        return max(1, int(round(self.ctrl_dt / self.sim_dt)))


def validate_config(config: EnvConfig) -> None:
    if config.sim_dt <= 0 or config.ctrl_dt < config.sim_dt:
        raise ValueError(f"ctrl_dt, sim_dt: expected ctrl_dt >= sim_dt > 0, got {config.ctrl_dt}, {config.sim_dt}")
    if abs(config.ctrl_dt / config.sim_dt - config.n_substeps) > 1e-6:
        raise ValueError(f"ctrl_dt: expected a multiple of sim_dt={config.sim_dt}, got {config.ctrl_dt}")
    if config.horizon < 1:
        raise ValueError(f"horizon: expected >= 1, got {config.horizon}")
    if not 0.0 <= config.goal_change_prob <= 1.0:
        raise ValueError(f"goal_change_prob: expected in [0, 1], got {config.goal_change_prob}")
    lo, hi = config.goal_change_time
    if not 0.0 <= lo <= hi:
        raise ValueError(f"goal_change_time: expected 0 <= lo <= hi, got {config.goal_change_time}")
    if config.goal_change_trigger not in GOAL_CHANGE_TRIGGERS:
        raise ValueError(f"goal_change_trigger: expected one of {GOAL_CHANGE_TRIGGERS}, got {config.goal_change_trigger!r}")
    if not config.lift_height > 0:
        raise ValueError(f"lift_height: expected > 0 (m), got {config.lift_height}")
    if not 0.0 <= config.p_side <= 1.0:
        raise ValueError(f"p_side: expected in [0, 1], got {config.p_side}")
    if config.protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {PROTOCOLS}, got {config.protocol!r}")
    if not (isinstance(config.solver_iterations, int) and isinstance(config.ls_iterations, int)
            and config.solver_iterations >= 0 and config.ls_iterations >= 0):
        raise ValueError(f"solver_iterations, ls_iterations: expected integers >= 0 (0: the model file's), got "
                         f"{config.solver_iterations!r}, {config.ls_iterations!r}")
    if not (np.isfinite(config.solver_tolerance) and config.solver_tolerance >= 0):
        raise ValueError(f"solver_tolerance: expected a finite value >= 0 (0: the model file's), got {config.solver_tolerance}")
    if not (np.isfinite(config.joint_friction) and config.joint_friction >= 0):
        raise ValueError(f"joint_friction: expected a finite scale >= 0, got {config.joint_friction}")
    if config.matmul_precision not in MATMUL_PRECISIONS:
        raise ValueError(f"matmul_precision: expected one of {MATMUL_PRECISIONS}, got {config.matmul_precision!r}")
    if config.max_batch < 1 or config.naconmax < 0 or config.njmax < 0:
        raise ValueError(f"max_batch, naconmax, njmax: expected >= 1, >= 0, >= 0, got "
                         f"{config.max_batch}, {config.naconmax}, {config.njmax}")
    resolve_impl(config.impl)


def apply_physics(m: mujoco.MjModel, config: EnvConfig) -> mujoco.MjModel:
    """The MjModel `m` with `config`'s physics settings: the time step sim_dt, the solver's
    limits and tolerance where set, the joints' frictionloss scaled by joint_friction."""
    m.opt.timestep = config.sim_dt
    if config.solver_iterations:
        m.opt.iterations = config.solver_iterations
    if config.ls_iterations:
        m.opt.ls_iterations = config.ls_iterations
    if config.solver_tolerance:
        m.opt.tolerance = config.solver_tolerance
    m.dof_frictionloss[:] = m.dof_frictionloss * config.joint_friction
    return m


def check_box(name: str, low, high) -> None:
    """ValueError unless `low` and `high` are finite and low <= high entrywise."""
    lo, hi = np.asarray(low, float), np.asarray(high, float)
    if lo.shape != hi.shape or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        raise ValueError(f"{name}: expected finite low <= high entrywise, got {tuple(low)}, {tuple(high)}")


def check_positive(**values: float) -> None:
    """ValueError naming the first value that is not finite and > 0."""
    for name, v in values.items():
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: expected a finite value > 0, got {v}")


def block_goal(scene: str, phi):
    """Where a manipulation scene wants its block [..., 3], from phi [..., >= 6] (block xyz, then the
    target xyz (pick_place) or the bottom block's xyz (stack)): the target, or the top of the
    bottom block (one block height above its centre). numpy or jax arrays."""
    if scene not in MANIPULATION:
        raise ValueError(f"scene: expected one of {MANIPULATION}, got {scene!r}")
    return phi[..., 3:6] + (np.array([0.0, 0.0, 2 * sawyer.BLOCK_HALF]) if scene == "stack" else 0.0)


def _replay_init(params, obs, key):
    return jnp.zeros((), jnp.int32)


def _replay_apply(params, obs, t, key):
    acts = params["actions"]
    return acts[jnp.minimum(t, acts.shape[0] - 1)], t + 1


def replay_policy() -> Policy:
    """Policy replaying params["actions"] [H, 8] open loop: action_t = actions[min(t, H-1)]; carry = t.

    Equal calls give equal (hashable) Policies, so compiled rollouts are reused.
    """
    return Policy(_replay_init, _replay_apply)


class Env:
    """Base of the scenes: the model on the chosen backend, action mapping, substepping, obs.

    Subclasses set `name`, `n_phi`, `n_phi_points` (phi's leading xyz points), `contacts_per_env`,
    and implement `_reset_task(key)` -> (qpos [nq], info extras) and `_task(data, info) ->
    (phi, reward, success, metrics, frames)`; scenes with a block also `block_rise(data, info)`
    (the "lift" trigger).
    """

    name: str = ""
    n_phi: int = 3
    n_phi_points: int = 1
    contacts_per_env: int = 0

    def __init__(self, config: EnvConfig):
        validate_config(config)
        self.config = config
        self.impl = resolve_impl(config.impl)
        if self.impl == "jax" and jax.default_backend() == "cpu":
            warnings.warn(JAX_ON_CPU_WARNING, RuntimeWarning, stacklevel=2)
        m = apply_physics(sawyer.load_model(self.name), config)
        if self.impl == "warp":
            quiet_warp()  # before put_model, which initialises Warp
        self.mj_model = m
        self.device = jax.local_devices()[0]  # mjx's default, jax.devices()[0], may be another process's
        self.mjx_model = mjx.put_model(m, device=self.device, impl=self.impl)
        self.kin = sawyer.default_kinematics()
        self.task_onehot = np.eye(len(TASKS), dtype=np.float32)[TASKS.index(self.name)]
        self.arm_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in sawyer.ARM_JOINTS])
        self.arm_dadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in sawyer.ARM_JOINTS])
        self.finger_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in sawyer.FINGER_JOINTS])
        self.ee_site = m.site(sawyer.EE_SITE).id
        self.ctrl_lo = np.asarray(m.actuator_ctrlrange[:7, 0], np.float32)
        self.ctrl_hi = np.asarray(m.actuator_ctrlrange[:7, 1], np.float32)
        self.home_qpos = np.asarray(m.key_qpos[0], np.float32)
        self.njmax = config.njmax or (16 + 4 * self.contacts_per_env)
        self.naconmax = config.naconmax or max(1, self.contacts_per_env * config.max_batch)

    # ----------------------------------------------------------------- simulation helpers
    def make_data(self) -> mjx.Data:
        """A fresh mjx.Data of the scene for the chosen backend."""
        if self.impl == "warp":
            return mjx.make_data(self.mj_model, device=self.device, impl="warp", naconmax=self.naconmax,
                                 njmax=self.njmax)
        return mjx.make_data(self.mjx_model, device=self.device)

    def action_to_ctrl(self, action: jax.Array) -> jax.Array:
        """[8] action -> [9] ctrl: clipped joint targets, both fingers at 0.04 (1 - command)."""
        q = jnp.clip(action[:7], self.ctrl_lo, self.ctrl_hi)
        g = jnp.clip(action[7], 0.0, 1.0)
        f = sawyer.FINGER_OPEN * (1.0 - g)
        return jnp.concatenate([q, jnp.stack([f, f])]).astype(jnp.float32)

    def _precision(self):
        """The context MJX is traced in: `config.matmul_precision` for its float32 products."""
        p = self.config.matmul_precision
        return contextlib.nullcontext() if p == "default" else jax.default_matmul_precision(p)

    def physics(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """Hold `ctrl` for `n_substeps` MJX steps."""
        data = data.replace(ctrl=ctrl)
        with self._precision():
            return jax.lax.fori_loop(0, self.config.n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data)

    def current_goal(self, info: dict[str, Any], step: jax.Array) -> jax.Array:
        return jnp.where(step >= info["change_step"], info["goal_1"], info["goal_0"])

    def sample_schedule(self, key: jax.Array, goal_0: jax.Array, goal_1: jax.Array) -> dict[str, jax.Array]:
        """The goal-change schedule: with prob. goal_change_prob the goal becomes goal_1 once,
        at a uniform time in goal_change_time (converted to a control step; "time" trigger) or
        when the block is first lifted `lift_height` ("lift" trigger, `fire_lift_trigger`)."""
        c = self.config
        k1, k2 = jax.random.split(key)
        change = jax.random.bernoulli(k1, c.goal_change_prob)
        t = jax.random.uniform(k2, (), minval=c.goal_change_time[0], maxval=c.goal_change_time[1])
        step = jnp.round(t / c.ctrl_dt).astype(jnp.int32)
        timed = change & (c.goal_change_trigger == "time")
        return {"goal_0": goal_0, "goal_1": goal_1, "change_armed": change,
                "change_step": jnp.where(timed, step, NO_CHANGE).astype(jnp.int32)}

    def sample_grasp_mode(self, key: jax.Array) -> jax.Array:
        """The grasp the task asks for: 1 (side) with probability p_side, else 0 (top)."""
        return jax.random.bernoulli(key, self.config.p_side).astype(jnp.int32)

    def task_description(self, grasp_mode: jax.Array) -> jax.Array:
        """psi [5]: one-hot task over TASKS, then one-hot grasp mode (zeros when grasp_mode < 0)."""
        mode = jnp.where(grasp_mode[..., None] == jnp.arange(len(GRASP_MODES)), 1.0, 0.0)
        return jnp.concatenate([jnp.asarray(self.task_onehot), mode.astype(jnp.float32)])

    def block_rise(self, data: mjx.Data, info: dict[str, Any]) -> jax.Array:
        """Height (m) of the manipulated block above its start (scenes without one: 0)."""
        del data, info
        return jnp.zeros((), jnp.float32)

    def fire_lift_trigger(self, data: mjx.Data, info: dict[str, Any], step: jax.Array) -> dict[str, Any]:
        """"lift" trigger: an armed change that has not happened takes effect at `step` once the
        block has risen `lift_height`."""
        if self.config.goal_change_trigger != "lift":
            return info
        fire = info["change_armed"] & (info["change_step"] == NO_CHANGE) \
            & (self.block_rise(data, info) > self.config.lift_height)
        info = dict(info, change_step=jnp.where(fire, step, info["change_step"]).astype(jnp.int32))
        info["goal"] = self.current_goal(info, step)
        return info

    def observe(self, data: mjx.Data, phi: jax.Array, info: dict[str, Any]) -> dict[str, jax.Array]:
        f = data.qpos[self.finger_qadr]
        return {
            "qpos": data.qpos[self.arm_qadr].astype(jnp.float32),
            "qvel": data.qvel[self.arm_dadr].astype(jnp.float32),
            "gripper": (jnp.sum(f) / (2 * sawyer.FINGER_OPEN))[None].astype(jnp.float32),
            "ee_pos": data.site_xpos[self.ee_site].astype(jnp.float32),
            "phi": phi.astype(jnp.float32),
            "psi": self.task_description(info["grasp_mode"]),
        }

    def gripper_opening(self, data: mjx.Data) -> jax.Array:
        return jnp.sum(data.qpos[self.finger_qadr]) / (2 * sawyer.FINGER_OPEN)

    # ----------------------------------------------------------------- the pure interface
    def reset(self, key: jax.Array) -> State:
        """A new episode: randomised task parameters, the arm at home, fingers open."""
        qpos, info = self._reset_task(key)
        data = self.make_data()
        ctrl = jnp.concatenate([jnp.asarray(self.home_qpos[:7]),
                                jnp.full((2,), sawyer.FINGER_OPEN, jnp.float32)])
        data = data.replace(qpos=qpos.astype(jnp.float32), qvel=jnp.zeros_like(data.qvel), ctrl=ctrl)
        info = dict(info, step=jnp.zeros((), jnp.int32), gripper_cmd=jnp.zeros((), jnp.float32))
        info["goal"] = self.current_goal(info, info["step"])
        data = data.replace(mocap_pos=data.mocap_pos.at[0].set(info["goal"]))
        with self._precision():
            data = mjx.forward(self.mjx_model, data)
        return self._finish(data, info, done=jnp.zeros((), bool))

    def step(self, state: State, action: jax.Array) -> State:
        """Apply `action` [8] for one control period; advance the goal schedule."""
        info = dict(state.info)
        step = info["step"] + 1
        info["step"] = step
        info["gripper_cmd"] = jnp.clip(action[7], 0.0, 1.0).astype(jnp.float32)
        info["goal"] = self.current_goal(info, step)
        data = state.data.replace(mocap_pos=state.data.mocap_pos.at[0].set(info["goal"]))
        data = self.physics(data, self.action_to_ctrl(action))
        info = self.fire_lift_trigger(data, info, step)
        return self._finish(data, info, done=step >= self.config.horizon)

    def _finish(self, data: mjx.Data, info: dict[str, Any], done: jax.Array) -> State:
        phi, reward, success, metrics, (fa, fb) = self._task(data, info)
        info = dict(info, frames_A=fa, frames_b=fb)
        metrics = dict(metrics, success=success)
        return State(data=data, obs=self.observe(data, phi, info), reward=reward.astype(jnp.float32),
                     done=jnp.asarray(done), metrics=metrics, info=info)

    def _reset_task(self, key: jax.Array):
        raise NotImplementedError(f"{type(self).__name__}: a scene subclass implements _reset_task(key)")

    def _task(self, data: mjx.Data, info: dict[str, Any]):
        raise NotImplementedError(f"{type(self).__name__}: a scene subclass implements _task(data, info)")


def world_frame() -> tuple[jax.Array, jax.Array]:
    return jnp.eye(3, dtype=jnp.float32), jnp.zeros(3, jnp.float32)


def stack_frames(*frames: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
    return (jnp.stack([a for a, _ in frames]).astype(jnp.float32),
            jnp.stack([b for _, b in frames]).astype(jnp.float32))
