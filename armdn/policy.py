"""Policy adapter for `envs.rollout` (contract: `Policy(init, apply)` of two pure functions).

    policy = make_policy(model_config)
    params = policy_params(state.params, state.norm)        # from a TrainState / checkpoint
    traj, metrics = envs.rollout(env, policy, params, key, n_envs, horizon)

Each step builds s_t = (qpos_t - qpos_{t-1}, last gripper command, phi_t, psi) from the
observation dict (delta 0 at the first step, gripper command 0 = open before the first
prediction), feeds it to the model, draws the next (delta q, gripper command) and sends the
action [target_t, clip(gripper, 0, 1)]. The joint deltas in the state are the measured ones
(closed loop), so the model sees where the arm actually went.

The joint target: with `targets="integrate"` (default) target_t = target_{t-1} + delta q, starting
from the measured q_0, so the commanded path advances by the predicted motion each step as the
demonstrator's targets did, and the servo's tracking lag does not shrink the motion; with
`targets="measured"`, target_t = q_t + delta q (a position servo then lags behind and each step
moves less than delta q, so the arm creeps).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from armdn import model as M


class Policy(NamedTuple):
    """Same fields as `envs.core.Policy`: init(params, obs, key) -> carry and
    apply(params, obs, carry, key) -> (action [n_dq + n_gripper], carry)."""

    init: Any
    apply: Any


class PolicyParams(NamedTuple):
    """Fields: model (armdn.model.Params), norm (Normalizer, mean/std [S])."""

    model: M.Params
    norm: M.Normalizer


class PolicyCarry(NamedTuple):
    """Fields: lstm (Carry, [L, H] each), prev_qpos [n_dq], gripper [n_gripper] last command,
    target [n_dq] last joint target sent (the measured q_0 before the first step)."""

    lstm: M.Carry
    prev_qpos: jax.Array
    gripper: jax.Array
    target: jax.Array


def policy_params(params: M.Params, norm: M.Normalizer) -> PolicyParams:
    """Bundle trained parameters and the training set's normalisation statistics."""
    return PolicyParams(params, norm)


def state_from_obs(obs: dict, prev_qpos: jax.Array, gripper: jax.Array) -> jax.Array:
    """s_t [S] = (qpos - prev_qpos, gripper command, phi, psi) from a contract obs dict."""
    return jnp.concatenate([obs["qpos"] - prev_qpos, gripper, obs["phi"], obs["psi"]]).astype(obs["qpos"].dtype)


def make_policy(config: M.ModelConfig, *, how: str = "sample", temperature: float = 1.0,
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
        return PolicyCarry(M.init_carry(config, (), q.dtype), q, jnp.zeros((config.n_gripper,), q.dtype), q)

    def apply(params: PolicyParams, obs: dict, carry: PolicyCarry, key: jax.Array):
        q = jnp.asarray(obs["qpos"])
        s = state_from_obs(obs, carry.prev_qpos, carry.gripper)
        lstm, out = M.step(params.model, carry.lstm, M.normalize(params.norm, s))
        pred = M.denormalize(params.norm, M.predict(params.model, out, key, how=how, temperature=temperature))
        dq = pred[:config.n_dq]
        grip = jnp.clip(pred[config.n_dq:config.n_dq + config.n_gripper], 0.0, 1.0)
        target = (carry.target if targets == "integrate" else q) + dq
        action = jnp.concatenate([target, grip]).astype(q.dtype)
        return action, PolicyCarry(lstm, q, grip, target)

    return Policy(init, apply)
