"""Batched rollout (contract), the planner's math, and the scripted expert in the simulator."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import expert, sawyer
from envs.core import ABOVE, SIDE
from envs.stages import task_stages


def _hold_policy():
    def init(params, obs, key):
        return jnp.zeros((), jnp.int32)

    def apply(params, obs, carry, key):
        action = jnp.concatenate([params["q"], jnp.zeros(1)])
        return action, carry + 1

    return envs.Policy(init, apply)


def test_rollout_shapes_schedule_and_carry():
    env = envs.make("reach", impl="warp", max_batch=8, goal_change_prob=1.0, goal_change_time=(0.1, 0.2))
    params = {"q": jnp.asarray(sawyer.HOME_QPOS)}
    traj, metrics = envs.rollout(env, _hold_policy(), params, jax.random.key(0), n_envs=3, horizon=12)
    assert traj.action.shape == (3, 12, 8) and traj.obs["qpos"].shape == (3, 12, 7)
    assert traj.obs["phi"].shape == (3, 12, 3) and traj.final_obs["ee_pos"].shape == (3, 3)
    assert metrics["success"].shape == (3,) and metrics["success_rate"].shape == ()
    # every episode's goal changes once between steps 4 and 8 (0.1..0.2 s at 25 ms) and stays
    g = np.asarray(traj.goal)
    jumps = np.linalg.norm(np.diff(g, axis=1), axis=-1) > 1e-6
    assert np.all(jumps.sum(axis=1) == 1)
    assert np.all((np.argmax(jumps, axis=1) + 2 >= 4) & (np.argmax(jumps, axis=1) + 2 <= 8))
    # the policy sees the current goal in phi (one step behind the post-step goal)
    np.testing.assert_allclose(np.asarray(traj.obs["phi"][:, 1:]), g[:, :-1], atol=1e-6)
    # holding home: the arm stays at home
    assert np.abs(np.asarray(traj.final_obs["qpos"]) - sawyer.HOME_QPOS).max() < 5e-3
    np.testing.assert_allclose(np.asarray(metrics["return"]), np.asarray(traj.reward).sum(1), rtol=1e-5)


def test_rollout_validates():
    env = envs.make("pick_place", impl="warp", max_batch=2)
    with pytest.raises(ValueError, match="naconmax"):
        envs.rollout(env, _hold_policy(), {"q": jnp.zeros(7)}, jax.random.key(0), n_envs=4, horizon=2)
    with pytest.raises(ValueError, match="policy"):
        envs.rollout(env, lambda *a: None, {}, jax.random.key(0), n_envs=1, horizon=2)


def test_quintic_boundary_conditions():
    p0, v0, a0, p1, dur = 0.3, -0.7, 2.0, 1.1, 0.8
    f = lambda t: expert.quintic(p0, v0, a0, p1, dur, t)
    df, ddf = jax.grad(f), jax.grad(jax.grad(f))
    np.testing.assert_allclose([f(0.0), df(1e-7), ddf(1e-7)], [p0, v0, a0], atol=1e-4)
    np.testing.assert_allclose([f(dur), df(dur - 1e-7), ddf(dur - 1e-7)], [p1, 0.0, 0.0], atol=1e-3)
    # zero start velocity/acceleration: the minimum-jerk profile
    t = jnp.linspace(0, 1, 11)
    np.testing.assert_allclose(expert.quintic(0.0, 0.0, 0.0, 1.0, 1.0, t), 10 * t**3 - 15 * t**4 + 6 * t**5, atol=1e-6)


@pytest.mark.parametrize("mode", [ABOVE, SIDE])
def test_grasp_rotation_is_proper_and_aligned(mode):
    yaw = 0.3
    r = np.asarray(expert.grasp_rotation(mode, jnp.array([0.6, -0.1, 0.025]), jnp.array(yaw)))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-6)
    face = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    # the finger axis is normal to a block face (parallel or perpendicular to the yaw direction)
    assert min(abs(abs(r[:, 1] @ face) - 1), abs(r[:, 1] @ face)) < 1e-6
    if mode == ABOVE:
        np.testing.assert_allclose(r[:, 2], [0, 0, -1], atol=1e-6)
    else:
        assert abs(r[2, 2]) < 1e-6 and r[:, 2] @ np.array([0.6, -0.1, 0.0]) > 0


def test_replanned_path_is_continuous():
    """A goal change mid-transport: position and velocity stay continuous at t_change."""
    c = expert.ExpertConfig()
    ee0, rot0 = jnp.array([0.45, 0.16, 0.13]), jnp.diag(jnp.array([1.0, -1.0, -1.0]))
    block, yaw = jnp.array([0.6, -0.1, 0.025]), jnp.array(0.1)
    kp_a = expert.pick_keypoints(ee0, rot0, block, yaw, jnp.array([0.6, 0.15, 0.025]), 0, c)
    kp_b = expert.pick_keypoints(ee0, rot0, block, yaw, jnp.array([0.7, 0.2, 0.025]), 0, c)
    tc = 3.0
    dt = 1e-3
    times = jnp.arange(0.0, 7.0, dt)
    plan = expert.sample_plan(kp_a, kp_b, jnp.array(tc), times, c)
    pos = np.asarray(plan.pos)
    vel = np.diff(pos, axis=0) / dt
    acc = np.diff(vel, axis=0) / dt
    assert np.abs(np.diff(pos, axis=0)).max() < 2e-3  # no jump anywhere
    i = int(tc / dt)
    assert np.abs(vel[i + 1] - vel[i - 2]).max() < 0.05  # velocity continuous across tc
    assert np.abs(acc).max() < 20.0
    # ends at the new target's retreat point; phases are non-decreasing 0..4
    np.testing.assert_allclose(pos[-1], np.asarray(kp_b.pos[-1]), atol=1e-5)
    ph = np.asarray(plan.phase)
    assert np.all(np.diff(ph) >= 0) and ph[0] == 0 and ph[-1] == 4 and set(ph) == {0, 1, 2, 3, 4}


def test_plan_end_covers_the_motion_to_a_goal_moved_after_plan_a_ended():
    """A reach goal moved after the first goal was reached: the plan's end (which sets the
    demonstration's length) is where the path reaches the new goal, not plan A's end."""
    c = expert.ExpertConfig()
    ee0, rot0 = jnp.array([0.45, 0.16, 0.13]), jnp.diag(jnp.array([1.0, -1.0, -1.0]))
    kp_a = expert.reach_keypoints(ee0, rot0, jnp.array([0.6, 0.2, 0.3]), c)
    kp_b = expert.reach_keypoints(ee0, rot0, jnp.array([0.65, -0.2, 0.25]), c)
    dt = 1e-2
    times = jnp.arange(1, 1001) * dt
    for tc in (float(kp_a.t[-1]) + 0.3, float(kp_a.t[-1]) - 0.5):  # after plan A ended, and during it
        plan = expert.sample_plan(kp_a, kp_b, jnp.array(tc), times, c, phase_override=0)
        pos = np.asarray(plan.pos)
        end = int(np.ceil(float(plan.end_time) / dt))
        assert float(plan.end_time) > tc
        np.testing.assert_allclose(pos[end:], np.broadcast_to(np.asarray(kp_b.pos[-1]), pos[end:].shape), atol=1e-4)
        assert np.linalg.norm(pos[end - 30] - np.asarray(kp_b.pos[-1])) > 1e-3  # still on its way 0.3 s before the end
    never = expert.sample_plan(kp_a, kp_b, jnp.array(1e6), times, c, phase_override=0)
    assert float(never.end_time) == float(kp_a.t[-1])


@pytest.mark.slow
@pytest.mark.parametrize("task", envs.TASKS)
def test_expert_success_small_batch(task):
    n = 12
    env = envs.make(task, impl="warp", max_batch=n, goal_change_prob=0.5)
    demo = expert.demonstrations(env, jax.random.key(7), n)
    success = np.asarray(demo.success)
    print(f"{task}: expert success {success.mean():.3f} on {n}")
    assert success.mean() >= 11 / 12
    assert float(demo.ik_error.max()) < 1e-3
    lengths = np.asarray(demo.length)
    assert np.all((lengths >= 1) & (lengths <= env.config.horizon))
    modes = np.asarray(demo.grasp_mode)
    if task == "reach":
        assert np.all(modes == -1)
        assert set(np.unique(np.asarray(demo.phase))) == {0, 4}
    else:
        assert set(modes) == {0, 1}  # both grasp modes occur

        stages = task_stages(task, np.asarray(demo.phi), np.asarray(demo.gripper_obs[:, -1]), success)
        np.testing.assert_array_equal(stages["success"], success)  # a success passes every stage
        for i in range(n):  # every phase appears, in order
            ph = np.asarray(demo.phase[i, : lengths[i]])
            assert np.all(np.diff(ph) >= 0) and set(ph) == {0, 1, 2, 3, 4}
