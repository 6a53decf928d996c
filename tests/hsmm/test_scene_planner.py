"""Scene skills planned and executed in MJX episodes (`hsmm.scene_planner`): a tiny end-to-end
run, the open-loop replay, bad input."""

import jax
import numpy as np
import pytest

from hsmm import scene_planner, scenes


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


def test_plan_stays_in_its_grasp_mode(tiny):
    """Every state the plan visits belongs to the plan's grasp mode (its data is >= 25% that mode)."""
    model, plan = tiny["model"], tiny["plan"]
    frac = np.concatenate([*map(np.asarray, model.side_fraction), [0.5]])  # the failure state last
    for states, mode in zip(np.asarray(plan.states), np.asarray(plan.mode)):
        share = frac[np.maximum(states, 0)]
        share = share if mode == scenes.SIDE else 1 - share
        assert np.all(share >= scenes.MODE_SHARE), (mode, share.min())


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


def test_replay_policy_returns_exactly_the_planned_targets(tiny):
    plan, ep = tiny["plan"], tiny["episodes"]
    np.testing.assert_array_equal(np.asarray(ep.action), np.asarray(plan.actions))
    # past the plan's end the last row is held
    policy = scene_planner.replay_policy()
    params = {"actions": plan.actions[0]}
    H_ = plan.actions.shape[1]
    a, t = policy.apply(params, None, jax.numpy.int32(H_ + 5), None)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(plan.actions[0, -1]))
    assert int(t) == H_ + 6
    assert int(policy.init(params, None, None)) == 0


def test_bad_input_is_a_value_error(tiny):
    with pytest.raises(ValueError, match="scene"):
        scene_planner.make_env("reach", batch=2)
    with pytest.raises(ValueError, match="reset_keys"):
        scene_planner.evaluate(tiny["env"], tiny["model"], tiny["keys"][:0])
    with pytest.raises(ValueError, match="method"):
        scene_planner.evaluate(tiny["env"], tiny["model"], tiny["keys"], method="viterbi")
    with pytest.raises(ValueError, match="method"):
        scene_planner.plan_batch(tiny["model"], tiny["env"], tiny["init"], method="expert")
