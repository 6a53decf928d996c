"""Scene skills planned and executed in MJX episodes (`hsmm.scene_planner`, `hsmm.scene_replan`): a
tiny end-to-end run, the task's grasp mode, the open-loop replay, replanning when the target
moves, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import core, expert, sawyer
from envs.core import replay_policy
from hsmm import scene_planner, scene_replan, scenes


def test_plan_grasps_at_the_block_and_releases_at_the_target(tiny, c_mujoco_ee):
    env, init, plan = tiny["env"], tiny["init"], tiny["plan"]
    acts = np.asarray(plan.actions)
    for i in range(acts.shape[0]):
        grip = acts[i, :, 7]
        t_close = int(np.argmax(grip > 0.5))  # the gripper starts closing: the grasp pose
        t_open = t_close + int(np.argmax(grip[t_close:] < 0.5))  # it opens again: the place pose
        assert 0 < t_close < t_open < acts.shape[1]
        block = np.asarray(init["block_pos"][i])  # the simulator's block at reset
        target = np.asarray(init["phi"][i, 3:6])  # the simulator's target
        at_grasp = c_mujoco_ee(env, acts[i, t_close, :7])
        at_place = c_mujoco_ee(env, acts[i, t_open, :7])
        # top grasps hold the end-effector 6 mm above the block centre, side grasps at it
        assert np.linalg.norm(at_grasp[:2] - block[:2]) < 0.02, (at_grasp, block)
        assert abs(at_grasp[2] - block[2]) < 0.025, (at_grasp, block)
        assert np.linalg.norm(at_place[:2] - target[:2]) < 0.02, (at_place, target)
        assert abs(at_place[2] - target[2]) < 0.03, (at_place, target)
        # the planner's own FK of the targets agrees with C MuJoCo
        np.testing.assert_allclose(np.asarray(plan.ik_pos[i, t_close]), at_grasp, atol=1e-4)
        # the learned grasp orientation at the episode's block is the expert's for the task's mode
        _, rot = sawyer.fk(env.kin, jnp.asarray(acts[i, t_close, :7]))
        want = expert.grasp_rotation(init["grasp_mode"][i], init["block_pos"][i], init["block_yaw"][i])
        cos = (np.trace(np.asarray(want).T @ np.asarray(rot)) - 1) / 2
        assert np.arccos(np.clip(cos, -1, 1)) < 0.05, np.asarray(rot)


def _assert_in_mode(model, demos, plan):
    """Every state the plan visits is one its mode may use by the rule applied to visits counted
    afresh from the demonstrations (`mode_visits`, `mode_states`); the failure state is open to both."""
    allowed = np.concatenate([*map(scenes.mode_states, scenes.mode_visits(model, demos)), np.ones((2, 1), bool)], axis=1)
    for states, mode in zip(np.asarray(plan.states), np.asarray(plan.mode)):
        assert np.all(allowed[mode, np.maximum(states, 0)]), (mode, states)


def test_plan_is_for_the_grasp_mode_the_task_asks_for(tiny):
    """The plan's mode is the task's (info["grasp_mode"]), and every state it visits belongs to that
    mode (its data is >= 25% that mode); asked for the other mode, it plans that one."""
    model, env, init, plan = tiny["model"], tiny["env"], tiny["init"], tiny["plan"]
    np.testing.assert_array_equal(np.asarray(plan.mode), np.asarray(init["grasp_mode"]))
    _assert_in_mode(model, tiny["demos"], plan)
    other = dict(init, grasp_mode=1 - jnp.asarray(init["grasp_mode"]))
    for method in ("plan", "independent"):
        pl = scene_planner.plan_batch(model, env, other, method)
        np.testing.assert_array_equal(np.asarray(pl.mode), np.asarray(other["grasp_mode"]))
        _assert_in_mode(model, tiny["demos"], pl)


def test_executed_plan_puts_the_block_near_the_target(tiny):
    env, keys, ep = tiny["env"], tiny["keys"], tiny["episodes"]
    init = tiny["init"]
    d0 = np.linalg.norm(np.asarray(init["phi"][:, :3] - init["phi"][:, 3:6]), axis=1)
    dist = np.asarray(ep.final_dist)
    # the block was moved from >= 12 cm (the scene's min separation) to within the 3 cm success radius
    assert np.all(d0 >= 0.12 - 1e-6)
    assert np.all(dist < 0.03), dist
    # and the scene's own success test (released, resting, within 3 cm) holds
    assert ep.success.shape == (keys.shape[0],) and np.all(np.asarray(ep.success)), (ep.success, dist)
    # the recorded task inputs: the reset's first, and the last one's block-to-target distance is final_dist
    phi = np.asarray(ep.phi)
    assert phi.shape[:2] == (keys.shape[0], env.config.horizon + 1)
    np.testing.assert_allclose(phi[:, 0], np.asarray(init["phi"]), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(phi[:, -1, :3] - phi[:, -1, 3:6], axis=1), dist, atol=1e-5)
    assert np.all(np.asarray(ep.opening) > 0.7)  # released


def test_evaluation_stages_follow_the_episodes(tiny):
    """`evaluate`'s stages are `envs.stages.task_stages` of the recorded episodes: every stage
    implies the one before, the last is the scene's success, and a block put at its target was
    grasped and carried there."""
    from envs.stages import STAGES

    ev = scene_planner.evaluate(tiny["env"], tiny["model"], tiny["keys"], "plan", batch=2, replan=False, n_keep=0)
    assert ev.ee_pos.shape[0] == 0 and ev.path.shape[0] == 0  # no episode kept for a plot
    assert set(STAGES) <= set(ev.stages) and all(v.shape == (2,) for v in ev.stages.values())
    for before, after in zip(STAGES, STAGES[1:]):
        assert np.all(ev.stages[before] | ~ev.stages[after]), (before, after)
    np.testing.assert_array_equal(ev.stages["success"], ev.success)
    assert np.all(ev.stages["carried"][ev.final_dist < 0.01])
    np.testing.assert_array_equal(ev.success, np.asarray(tiny["episodes"].success))


def test_replay_policy_returns_exactly_the_planned_targets(tiny):
    plan, ep = tiny["plan"], tiny["episodes"]
    np.testing.assert_array_equal(np.asarray(ep.action), np.asarray(plan.actions))
    # past the plan's end the last row is held
    policy = replay_policy()
    params = {"actions": plan.actions[0]}
    H_ = plan.actions.shape[1]
    a, t = policy.apply(params, None, jax.numpy.int32(H_ + 5), None)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(plan.actions[0, -1]))
    assert int(t) == H_ + 6
    assert int(policy.init(params, None, None)) == 0


def test_a_replan_starts_from_the_command_the_state_holds(tiny, c_mujoco_ee):
    """`replan_batch` from states holding the reset plan's command at its first transport step:
    its path starts at (FK of the held joint targets, the gripper command, the wrist progress),
    its first joint targets continue the held ones, it runs transport, place, release in the
    task's grasp mode and opens the gripper at the target."""
    model, env, init, plan = tiny["model"], tiny["env"], tiny["init"], tiny["plan"]
    state = jax.jit(jax.vmap(env.reset))(tiny["keys"])
    t_g = np.argmax(np.asarray(plan.skill) >= scene_replan.POST_GRASP, axis=1)
    held = plan.actions[np.arange(2), t_g]
    state = state.replace(data=state.data.replace(ctrl=state.data.ctrl.at[:, :7].set(held[:, :7])),
                          info=dict(state.info, gripper_cmd=held[:, 7]))
    rp = scene_replan.replan_batch(model, env, state, init, np.full(2, scene_replan.POST_GRASP))
    for i in range(2):
        np.testing.assert_allclose(np.asarray(rp.start[i, :3]), c_mujoco_ee(env, np.asarray(held[i, :7])), atol=1e-4)
    np.testing.assert_allclose(np.asarray(rp.start[:, 3]), np.asarray(held[:, 7]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(rp.start[:, 4]), 1.0, atol=0.05)  # the wrist turned for the grasp
    np.testing.assert_allclose(np.asarray(rp.path[:, 0]), np.asarray(rp.start), atol=1e-6)
    assert float(jnp.max(jnp.abs(rp.actions[:, 0, :7] - held[:, :7]))) < 0.05  # rad: no jump at the replan
    skill = np.asarray(rp.skill)
    assert np.all(skill >= scene_replan.POST_GRASP) and np.all(skill[:, 0] == 2) and np.all(skill[:, -1] == 4)
    np.testing.assert_array_equal(np.asarray(rp.mode), np.asarray(init["grasp_mode"]))
    _assert_in_mode(model, tiny["demos"], rp)
    target = np.asarray(init["phi"][:, 3:6])
    for i in range(2):
        t_open = int(np.argmax(np.asarray(rp.actions[i, :, 7]) < 0.5))
        at_open = c_mujoco_ee(env, np.asarray(rp.actions[i, t_open, :7]))
        assert np.linalg.norm(at_open[:2] - target[i, :2]) < 0.02, (at_open, target[i])


def test_replanning_leaves_episodes_whose_target_stays_as_they_were(tiny):
    """No target change: the replanning execution applies exactly the open-loop replay's actions
    and ends the same way."""
    r = scene_replan.run_replanned(tiny["env"], tiny["model"], tiny["plan"], tiny["init"], tiny["keys"])
    assert not np.any(np.asarray(r.replanned)) and r.plan is None
    np.testing.assert_array_equal(np.asarray(r.replan_step), -1)
    np.testing.assert_array_equal(np.asarray(r.change_step), core.NO_CHANGE)
    ep = tiny["episodes"]
    np.testing.assert_array_equal(np.asarray(r.episodes.action), np.asarray(ep.action))
    np.testing.assert_array_equal(np.asarray(r.episodes.success), np.asarray(ep.success))
    np.testing.assert_allclose(np.asarray(r.episodes.final_dist), np.asarray(ep.final_dist), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.episodes.ee_pos), np.asarray(ep.ee_pos), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.episodes.phi), np.asarray(ep.phi), atol=1e-6)
    np.testing.assert_allclose(np.asarray(r.episodes.opening), np.asarray(ep.opening), atol=1e-6)


@pytest.mark.slow
def test_replanned_paper_episodes_succeed_at_the_moved_target(moved, c_mujoco_ee):
    """Paper protocol (lift trigger), Warp on the CPU, one batch: the episodes whose target moved
    were replanned at the step the env moved it, from the command the env held then, and put the
    block at goal_1 (where the reset plan alone misses it); the episode whose target stayed got
    the open-loop replay's actions bit for bit and the same outcome."""
    env, r, plain, plan, reset = moved["env"], moved["replanned"], moved["plain"], moved["plan"], moved["reset"]
    armed = np.asarray(reset.info["change_armed"])
    np.testing.assert_array_equal(armed, [False, True, True, True])
    rp = np.asarray(r.replanned)
    np.testing.assert_array_equal(rp, armed)
    step, change = np.asarray(r.replan_step), np.asarray(r.change_step)
    act = np.asarray(r.episodes.action)
    goal_1 = np.asarray(reset.info["goal_1"])
    for i in np.flatnonzero(rp):
        t = int(step[i])
        assert t == change[i] and 0 < t < env.config.horizon  # replanned at the env's change step
        # the actions before the change are the reset plan's; the replan starts from the command held
        np.testing.assert_array_equal(act[i, :t], np.asarray(plan.actions[i, :t]))
        np.testing.assert_allclose(np.asarray(r.plan.start[i, :3]), c_mujoco_ee(env, act[i, t - 1, :7]), atol=1e-4)
        np.testing.assert_allclose(np.asarray(r.plan.start[i, 3]), act[i, t - 1, 7], atol=1e-6)
        np.testing.assert_array_equal(act[i, t:], np.asarray(r.plan.actions[i, :env.config.horizon - t]))
        assert np.max(np.abs(act[i, t, :7] - act[i, t - 1, :7])) < 0.05
    dist, succ = np.asarray(r.episodes.final_dist), np.asarray(r.episodes.success)
    assert np.all(succ[rp]) and np.all(dist[rp] < 0.03), (succ, dist)
    # final_dist is to the target the env has at the end: goal_1 where it moved, far from goal_0
    assert np.all(np.linalg.norm(goal_1[rp] - np.asarray(reset.info["goal_0"])[rp], axis=1) > 0.05)
    assert np.all(np.asarray(plain.final_dist)[rp] > 0.03)  # the reset plans alone miss goal_1
    # the episode whose target stayed: the replay's actions and outcome
    np.testing.assert_array_equal(act[~rp], np.asarray(plain.action)[~rp])
    np.testing.assert_array_equal(act[~rp], np.asarray(plan.actions)[~rp])
    np.testing.assert_array_equal(succ[~rp], np.asarray(plain.success)[~rp])
    np.testing.assert_allclose(dist[~rp], np.asarray(plain.final_dist)[~rp], atol=1e-6)
    assert np.all(succ[~rp])


def test_bad_input_is_a_value_error(tiny):
    with pytest.raises(ValueError, match="scene"):
        scene_planner.make_env("reach", batch=2)
    with pytest.raises(ValueError, match="reset_keys"):
        scene_planner.evaluate(tiny["env"], tiny["model"], tiny["keys"][:0])
    with pytest.raises(ValueError, match="method"):
        scene_planner.evaluate(tiny["env"], tiny["model"], tiny["keys"], method="viterbi")
    with pytest.raises(ValueError, match="n_keep"):
        scene_planner.evaluate(tiny["env"], tiny["model"], tiny["keys"], n_keep=-1)
    with pytest.raises(ValueError, match="method"):
        scene_planner.plan_batch(tiny["model"], tiny["env"], tiny["init"], method="expert")
    with pytest.raises(ValueError, match="method"):
        scene_replan.run_replanned(tiny["env"], tiny["model"], tiny["plan"], tiny["init"], tiny["keys"], "expert")
    with pytest.raises(ValueError, match="protocol"):
        scene_planner.make_env("pick_place", batch=2, protocol="fig3")
