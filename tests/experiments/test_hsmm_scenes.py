"""The TP-HSMM pipeline in the MJX scenes: a tiny end-to-end run, the open-loop replay, bad input."""

from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

from experiments import hsmm_scenes as H

EXAMPLE = Path(__file__).resolve().parents[2] / "experiments" / "results" / "envs" / "pick_place_example.npz"


@pytest.fixture(scope="module")
def tiny():
    """4 committed pick_place demos, small skills, 2 fresh episodes (a seed the demos did not use)."""
    demos = H.load_demos("pick_place", str(EXAMPLE), n=4)
    model = H.learn_skills("pick_place", demos, (4, 2, 3, 2, 3), n_iter=5, n_init=1)
    env = H.make_env("pick_place", batch=2)
    keys = jax.random.split(jax.random.key(7), 2)
    init = H.initial_conditions(env, keys)
    plan = H.plan_batch(model, env, init, "plan")
    episodes = H.run_episodes(env, H.replay_policy(), {"actions": plan.actions}, keys)
    return dict(demos=demos, model=model, env=env, keys=keys, init=init, plan=plan, episodes=episodes)


def _c_mujoco_ee(env, q):
    """End-effector site position for arm joints q [7] by C MuJoCo's mj_kinematics (independent of envs.sawyer.fk)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[env.arm_qadr] = q
    mujoco.mj_kinematics(m, d)
    return d.site_xpos[env.ee_site].copy()


def test_plan_grasps_at_the_block_and_releases_at_the_target(tiny):
    env, init, plan = tiny["env"], tiny["init"], tiny["plan"]
    acts = np.asarray(plan.actions)
    for i in range(acts.shape[0]):
        grip = acts[i, :, 7]
        t_close = int(np.argmax(grip > 0.5))  # the gripper starts closing: the grasp pose
        t_open = t_close + int(np.argmax(grip[t_close:] < 0.5))  # it opens again: the place pose
        assert 0 < t_close < t_open < acts.shape[1]
        block = np.asarray(init["block_pos"][i])  # the simulator's block at reset
        target = np.asarray(init["phi"][i, 3:6])  # the simulator's target
        at_grasp = _c_mujoco_ee(env, acts[i, t_close, :7])
        at_place = _c_mujoco_ee(env, acts[i, t_open, :7])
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
        share = share if mode == H.SIDE else 1 - share
        assert np.all(share >= H.MODE_SHARE), (mode, share.min())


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
    policy = H.replay_policy()
    params = {"actions": plan.actions[0]}
    H_ = plan.actions.shape[1]
    a, t = policy.apply(params, None, jax.numpy.int32(H_ + 5), None)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(plan.actions[0, -1]))
    assert int(t) == H_ + 6
    assert int(policy.init(params, None, None)) == 0


def test_segments_are_the_phase_labels(tiny):
    demos = tiny["demos"]
    x = H.task_space(demos)
    # positions are the FK of the joint targets: C MuJoCo at one step of each demo
    env = tiny["env"]
    for n in range(len(demos.lengths)):
        t = int(demos.lengths[n]) // 2
        np.testing.assert_allclose(x[n, t, :3], _c_mujoco_ee(env, demos.action[n, t, :7]), atol=1e-4)
    total = 0
    for j in range(len(H.SKILL_NAMES)):
        seg, lens = H.segment(x, np.asarray(demos.phase), np.asarray(demos.lengths), j)
        total += lens
        for n in range(len(lens)):
            idx = np.flatnonzero(demos.phase[n, :demos.lengths[n]] == j)
            np.testing.assert_array_equal(seg[n, :lens[n]], x[n, idx])
    np.testing.assert_array_equal(total, demos.lengths)
    # the rotation progress runs from 0 (home) to 1 (grasp orientation) within the reach phase
    assert np.allclose(x[:, 0, 4], 0.0, atol=0.05) and np.allclose(x[np.arange(4), demos.lengths - 1, 4], 1.0, atol=1e-3)


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest

    for k, n in ((0, 10), (7, 10), (995, 1000), (1000, 1000)):
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        np.testing.assert_allclose(H.wilson(k, n), (ci.low, ci.high), atol=1e-6)


def test_bad_input_is_a_value_error(tmp_path, tiny):
    with pytest.raises(ValueError, match="no such dataset"):
        H.load_demos("pick_place", str(tmp_path / "missing.npz"), n=4)
    with pytest.raises(ValueError, match="expected a stack dataset"):
        H.load_demos("stack", str(EXAMPLE), n=4)
    with pytest.raises(ValueError, match="scene"):
        H.load_demos("pick_and_place", str(EXAMPLE), n=4)
    with pytest.raises(ValueError, match="scene"):
        H.make_env("reach", batch=2)
    with pytest.raises(ValueError, match="scenes"):
        H.Config(scenes=("reach",))
    with pytest.raises(ValueError, match="n_episodes"):
        H.Config(n_episodes=0)
    with pytest.raises(ValueError, match="n_demos"):
        H.Config(n_demos=51)
    with pytest.raises(ValueError, match="seed"):
        H.Config(seed=0, demo_seed=0)
    with pytest.raises(ValueError, match="reset_keys"):
        H.evaluate(tiny["env"], tiny["model"], tiny["keys"][:0])
    with pytest.raises(ValueError, match="method"):
        H.evaluate(tiny["env"], tiny["model"], tiny["keys"], method="viterbi")


def test_saved_skills_load_back_and_plan_the_same(tmp_path, tiny):
    path = H.save_model(tmp_path / "skills_pick_place.npz", tiny["model"])
    model = H.load_model(path)
    assert model.scene == "pick_place" and model.frame_names == tiny["model"].frame_names
    for a, b in zip(jax.tree.leaves(tiny["model"]), jax.tree.leaves(model)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [s.max_duration for s in model.skills] == [s.max_duration for s in tiny["model"].skills]
    plan = H.plan_batch(model, tiny["env"], tiny["init"], "plan")
    np.testing.assert_array_equal(np.asarray(plan.actions), np.asarray(tiny["plan"].actions))


def test_a_corrupt_or_foreign_skills_file_is_a_value_error(tmp_path, tiny):
    good = H.save_model(tmp_path / "skills.npz", tiny["model"])
    with pytest.raises(ValueError, match="no such skills file"):
        H.load_model(tmp_path / "missing.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ValueError, match="truncated.npz: not a readable skills file"):
        H.load_model(truncated)
    with pytest.raises(ValueError, match="not a readable skills file"):
        H.load_model(EXAMPLE)  # a demonstrations file, no skills in it
    with np.load(good) as f:
        data = {k: f[k] for k in f.files}
    data["0/log_trans"] = data["0/log_trans"][:-1]
    np.savez(tmp_path / "bad_shape.npz", **data)
    with pytest.raises(ValueError, match="skill 0: log_trans"):
        H.load_model(tmp_path / "bad_shape.npz")
    with pytest.raises(ValueError, match=".npz"):
        H.save_model(tmp_path / "skills.pkl", tiny["model"])
    assert H.load_model(good).scene == "pick_place"  # the failed save left the good file as it was
