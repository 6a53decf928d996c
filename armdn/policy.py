"""Policy adapter for `envs.rollout` (contract: `Policy(init, apply)` of two pure functions).

    policy = make_policy(model_config)
    params = policy_params(state.params, state.norm)        # from a TrainState / checkpoint
    traj, metrics = envs.rollout(env, policy, params, key, n_envs, horizon)

Each step builds s_t from the observation dict in the model's state layout (`armdn.model`):
delta q_t is the last commanded target increment (`delta="commanded"`) or the measured motion
qpos_t - qpos_{t-1} (`"measured"`), 0 at the first step; the gripper entry is the last command
(0 = open before the first prediction); phi_t is relative to the measured end effector
(`phi_frame="ee"`) or as observed. It feeds s_t to the model, draws the next (delta q, gripper
command) and sends the action [target_t, clip(gripper, 0, 1)]. The loop is closed through phi
(and, with measured deltas, through the joint motion).

The joint target: with `targets="integrate"` (default) target_t = target_{t-1} + delta q, starting
from the measured q_0, so the commanded path advances by the predicted motion each step as the
demonstrator's targets did, and the servo's tracking lag does not shrink the motion; with
`targets="measured"`, target_t = q_t + delta q (a position servo then lags behind and each step
moves less than delta q, so the arm creeps).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from armdn import model
from envs.core import Policy


class PolicyParams(NamedTuple):
    """Fields: model (armdn.model.Params), norm (Normalizer, mean/std [S])."""

    model: model.Params
    norm: model.Normalizer


class PolicyCarry(NamedTuple):
    """Fields: lstm (Carry, [L, H] each), prev_qpos [n_dq], gripper [n_gripper] last command,
    target [n_dq] last joint target sent (the measured q_0 before the first step), delta [n_dq]
    the last predicted joint increment (0 before the first step)."""

    lstm: model.Carry
    prev_qpos: jax.Array
    gripper: jax.Array
    target: jax.Array
    delta: jax.Array


def policy_params(params: model.Params, norm: model.Normalizer) -> PolicyParams:
    """Bundle trained parameters and the training set's normalisation statistics."""
    return PolicyParams(params, norm)


def state_from_obs(config: model.ModelConfig, obs: dict, carry: PolicyCarry) -> jax.Array:
    """s_t [S] = (delta q, last gripper command, phi, psi) from a contract obs dict, in the layout
    of `config` (delta: carry.delta if commanded, qpos - carry.prev_qpos if measured)."""
    q = jnp.asarray(obs["qpos"])
    dq = carry.delta if config.delta == "commanded" else q - carry.prev_qpos
    phi = model.task_input(jnp.asarray(obs["phi"]), jnp.asarray(obs["ee_pos"]), config.phi_frame, config.phi_points)
    return jnp.concatenate([dq, carry.gripper, phi, obs["psi"]]).astype(q.dtype)


def make_policy(config: model.ModelConfig, *, how: str = "sample", temperature: float = 1.0,
                targets: str = "integrate") -> Policy:
    """A Policy sampling (`how="sample"`, or "mean" / "mode") the next delta from the model;
    `targets` ("integrate" or "measured", module docstring) sets how joint targets are formed."""
    if how not in ("sample", "mean", "mode"):
        raise ValueError(f"how: expected 'sample', 'mean' or 'mode', got {how!r}")
    if targets not in ("integrate", "measured"):
        raise ValueError(f"targets: expected 'integrate' or 'measured', got {targets!r}")

    def init(params: PolicyParams, obs: dict, key: jax.Array) -> PolicyCarry:
        del key
        q = jnp.asarray(obs["qpos"])
        return PolicyCarry(model.init_carry(config, (), q.dtype), q, jnp.zeros((config.n_gripper,), q.dtype), q,
                           jnp.zeros_like(q))

    def apply(params: PolicyParams, obs: dict, carry: PolicyCarry, key: jax.Array):
        q = jnp.asarray(obs["qpos"])
        s = state_from_obs(config, obs, carry)
        lstm, out = model.step(params.model, carry.lstm, model.normalize(params.norm, s))
        pred = model.denormalize(params.norm, model.predict(params.model, out, key, how=how, temperature=temperature))
        dq = pred[:config.n_dq]
        grip = jnp.clip(pred[config.n_dq:config.n_dq + config.n_gripper], 0.0, 1.0)
        target = (carry.target if targets == "integrate" else q) + dq
        action = jnp.concatenate([target, grip]).astype(q.dtype)
        return action, PolicyCarry(lstm, q, grip, target, dq.astype(q.dtype))

    return Policy(init, apply)
