"""TP-HSMM skills of the MJX scenes (`hsmm.scenes`): task space, segmentation, skill files, bad input."""

import jax
import numpy as np
import pytest

from hsmm import scene_planner, scenes


def test_segments_are_the_phase_labels(tiny, c_mujoco_ee):
    demos = tiny["demos"]
    x = scenes.task_space(demos)
    # positions are the FK of the joint targets: C MuJoCo at one step of each demo
    env = tiny["env"]
    for n in range(len(demos.lengths)):
        t = int(demos.lengths[n]) // 2
        np.testing.assert_allclose(x[n, t, :3], c_mujoco_ee(env, demos.action[n, t, :7]), atol=1e-4)
    total = 0
    for j in range(len(scenes.SKILL_NAMES)):
        seg, lens = scenes.segment(x, np.asarray(demos.phase), np.asarray(demos.lengths), j)
        total += lens
        for n in range(len(lens)):
            idx = np.flatnonzero(demos.phase[n, :demos.lengths[n]] == j)
            np.testing.assert_array_equal(seg[n, :lens[n]], x[n, idx])
    np.testing.assert_array_equal(total, demos.lengths)
    # the rotation progress runs from 0 (home) to 1 (grasp orientation) within the reach phase
    assert np.allclose(x[:, 0, 4], 0.0, atol=0.05) and np.allclose(x[np.arange(4), demos.lengths - 1, 4], 1.0, atol=1e-3)


def test_bad_demonstrations_are_a_value_error(tmp_path, example_path):
    with pytest.raises(ValueError, match="no such dataset"):
        scenes.load_demos("pick_place", tmp_path / "missing.npz", n=4)
    with pytest.raises(ValueError, match="expected a stack dataset"):
        scenes.load_demos("stack", example_path, n=4)
    with pytest.raises(ValueError, match="scene"):
        scenes.load_demos("pick_and_place", example_path, n=4)
    with pytest.raises(ValueError, match="n: expected 1..50"):
        scenes.load_demos("pick_place", example_path, n=51)
    with pytest.raises(ValueError, match="expected at least 5 demonstrations"):
        scenes.load_demos("pick_place", example_path, n=5)


def test_saved_skills_load_back_and_plan_the_same(tmp_path, tiny):
    path = scenes.save_model(tmp_path / "skills_pick_place.npz", tiny["model"])
    model = scenes.load_model(path)
    assert model.scene == "pick_place" and model.frame_names == tiny["model"].frame_names
    for a, b in zip(jax.tree.leaves(tiny["model"]), jax.tree.leaves(model)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [s.max_duration for s in model.skills] == [s.max_duration for s in tiny["model"].skills]
    plan = scene_planner.plan_batch(model, tiny["env"], tiny["init"], "plan")
    np.testing.assert_array_equal(np.asarray(plan.actions), np.asarray(tiny["plan"].actions))


def test_a_corrupt_or_foreign_skills_file_is_a_value_error(tmp_path, tiny, example_path):
    good = scenes.save_model(tmp_path / "skills.npz", tiny["model"])
    with pytest.raises(ValueError, match="no such skills file"):
        scenes.load_model(tmp_path / "missing.npz")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ValueError, match="truncated.npz: not a readable skills file"):
        scenes.load_model(truncated)
    with pytest.raises(ValueError, match="not a readable skills file"):
        scenes.load_model(example_path)  # a demonstrations file, no skills in it
    with np.load(good) as f:
        data = {k: f[k] for k in f.files}
    data["0/log_trans"] = data["0/log_trans"][:-1]
    np.savez(tmp_path / "bad_shape.npz", **data)
    with pytest.raises(ValueError, match="skill 0: log_trans"):
        scenes.load_model(tmp_path / "bad_shape.npz")
    with pytest.raises(ValueError, match=".npz"):
        scenes.save_model(tmp_path / "skills.pkl", tiny["model"])
    assert scenes.load_model(good).scene == "pick_place"  # the failed save left the good file as it was
