"""Scene protocols (paper presets, random scenes), the lift-triggered target change, and config checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import core, data, expert, pick_place


@pytest.fixture(scope="module")
def paper_pick():
    return envs.make("pick_place", protocol="paper", impl="warp", max_batch=8)


def test_paper_protocol_presets(paper_pick):
    env = paper_pick
    assert env.config.protocol == "paper" and env.config.goal_change_trigger == "lift"
    s = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), 8))
    np.testing.assert_allclose(np.asarray(s.info["block_pos0"])[:, :2], np.tile(pick_place.PRESET_BLOCK, (8, 1)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.info["block_yaw0"]), 0.0, atol=1e-7)
    assert np.all(np.asarray(s.info["grasp_mode"]) == 0) and np.all(np.asarray(s.info["change_armed"]))
    # nothing has been lifted yet: the change is armed but has not happened
    assert np.all(np.asarray(s.info["change_step"]) == core.NO_CHANGE)
    # targets still vary and keep their distance from the block
    t0 = np.asarray(s.info["goal_0"])
    assert np.ptp(t0[:, :2], axis=0).min() > 1e-3
    assert np.all(np.linalg.norm(t0[:, :2] - pick_place.PRESET_BLOCK, axis=1) >= env.config.min_separation)
    # phi: block, target, cos / sin of the block's yaw
    phi = np.asarray(s.obs["phi"])
    np.testing.assert_allclose(phi[:, 6:], np.tile([1.0, 0.0], (8, 1)), atol=1e-6)
    np.testing.assert_allclose(phi[:, 3:6], t0, atol=1e-6)


def test_lift_trigger_fires_once_when_the_block_rises(paper_pick):
    env = paper_pick
    s = env.reset(jax.random.key(1))
    z = env.block_qadr + 2

    def lifted(state, dz):
        return state.data.replace(qpos=state.data.qpos.at[z].add(dz))

    info = env.fire_lift_trigger(lifted(s, 0.01), s.info, jnp.int32(5))  # 1 cm: below the 2 cm threshold
    assert int(info["change_step"]) == core.NO_CHANGE
    np.testing.assert_allclose(np.asarray(info["goal"]), np.asarray(s.info["goal_0"]))
    info = env.fire_lift_trigger(lifted(s, 0.03), s.info, jnp.int32(7))
    assert int(info["change_step"]) == 7
    np.testing.assert_allclose(np.asarray(info["goal"]), np.asarray(s.info["goal_1"]))
    again = env.fire_lift_trigger(lifted(s, 0.05), info, jnp.int32(9))  # later lifts change nothing
    assert int(again["change_step"]) == 7
    unarmed = dict(s.info, change_armed=jnp.zeros((), bool))
    assert int(env.fire_lift_trigger(lifted(s, 0.03), unarmed, jnp.int32(7))["change_step"]) == core.NO_CHANGE


@pytest.mark.slow
def test_paper_demonstrations_react_after_the_lift_is_seen(paper_pick):
    env = paper_pick
    d = expert.demonstrations(env, jax.random.key(2), 2)
    assert np.all(np.asarray(d.success))
    block_z = np.asarray(d.sim_qpos)[:, :, env.block_qadr + 2]
    for i in range(2):
        goal = np.asarray(d.goal[i])
        k = int(np.argmax(np.any(np.abs(goal - goal[0]) > 1e-6, axis=1)))  # first step showing the new target
        assert k > 0
        # it is the first step whose block is 2 cm above its start (sim_qpos[t] is the state before action t)
        rise = block_z[i] - block_z[i, 0]
        assert rise[k] > env.config.lift_height and rise[k - 1] <= env.config.lift_height
        # the new target is in phi from step k on, and the expert's actions before k are those of the
        # plan without a change (they equal the replayed plan-A actions)
        np.testing.assert_allclose(np.asarray(d.phi[i, k:, 3:6]), goal[k:], atol=1e-6)
        k_reset, _ = jax.random.split(jax.random.split(jax.random.key(2), 2)[i])  # demonstration i's reset key
        state = env.reset(k_reset)
        plan_a, _ = expert.plan_for(env, state, None, expert.ExpertConfig())
        actions_a, _ = expert.plan_actions(env, state, plan_a)
        # (float32 IK batched or alone: 1e-5 rad apart)
        np.testing.assert_allclose(np.asarray(d.action[i, :k]), np.asarray(actions_a[:k]), atol=1e-4)
        assert np.abs(np.asarray(d.action[i, k + 5:k + 40]) - np.asarray(actions_a[k + 5:k + 40])).max() > 1e-3


def test_random_protocol_mixes_grasp_modes_and_yaws():
    env = envs.make("stack", impl="warp", max_batch=64)
    s = jax.vmap(env.reset)(jax.random.split(jax.random.key(3), 64))
    mode = np.asarray(s.info["grasp_mode"])
    assert 10 < mode.sum() < 54
    yaw = np.asarray(s.info["block_yaw0"])
    np.testing.assert_allclose(np.asarray(s.obs["phi"])[:, 6:], np.stack([np.cos(yaw), np.sin(yaw)], 1), atol=1e-5)


def test_sampled_targets_keep_their_separation():
    c = pick_place.Config()
    keys = jax.random.split(jax.random.key(4), 4000)
    blocks = jax.vmap(lambda k: jax.random.uniform(k, (2,), minval=jnp.asarray(c.block_low),
                                                   maxval=jnp.asarray(c.block_high)))(keys)
    pts = jax.vmap(lambda k, b: pick_place.sample_xy(k, c.target_low, c.target_high, b, c.min_separation))(
        jax.random.split(jax.random.key(5), 4000), blocks)
    pts, blocks = np.asarray(pts), np.asarray(blocks)
    assert np.all(np.linalg.norm(pts - blocks, axis=1) >= c.min_separation)
    assert np.all((pts >= np.asarray(c.target_low) - 1e-7) & (pts <= np.asarray(c.target_high) + 1e-7))


@pytest.mark.parametrize("scene, over, match", [
    ("pick_place", {"block_low": (0.7, 0.0), "block_high": (0.5, 0.05)}, "block_low, block_high"),
    ("pick_place", {"target_low": (0.5, float("nan"))}, "target_low, target_high"),
    ("pick_place", {"min_separation": 0.5}, "min_separation"),
    ("pick_place", {"min_separation": -0.1}, "min_separation"),
    ("pick_place", {"success_radius": 0.0}, "success_radius"),
    ("pick_place", {"yaw_range": (0.4, -0.4)}, "yaw_range"),
    ("pick_place", {"p_side": 1.5}, "p_side"),
    ("pick_place", {"lift_height": 0.0}, "lift_height"),
    ("pick_place", {"goal_change_trigger": "grasp"}, "goal_change_trigger"),
    ("stack", {"base_low": (0.9, 0.0)}, "base_low, base_high"),
    ("stack", {"xy_tolerance": -1.0}, "xy_tolerance"),
    ("stack", {"rest_speed": float("inf")}, "rest_speed"),
    ("reach", {"goal_low": (0.9, 0.0, 0.1)}, "goal_low, goal_high"),
    ("reach", {"qpos_noise": -0.1}, "qpos_noise"),
    ("reach", {"success_radius": -0.02}, "success_radius"),
    ("reach", {"max_batch": 0}, "max_batch"),
])
def test_bad_scene_configs_are_refused(scene, over, match):
    with pytest.raises(ValueError, match=match):
        envs.make(scene, impl="warp", **over)


def test_unknown_protocol_is_refused():
    with pytest.raises(ValueError, match="protocol"):
        envs.make("reach", protocol="lab")


def test_npy_renamed_npz_is_a_clear_error(tmp_path):
    path = tmp_path / "x.npz"
    with open(path, "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(ValueError, match="single .npy array"):
        data.load(path)
