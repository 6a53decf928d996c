"""TP-HSMM skills of the MJX scenes (`hsmm.scenes`): task space, segmentation, skill files, bad input."""

import jax
import numpy as np
import pytest

from envs import expert
from envs.core import ABOVE, SIDE
from envs.expert import PHASE_NAMES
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
    for j in range(len(PHASE_NAMES)):
        seg, lens = scenes.segment(x, np.asarray(demos.phase), np.asarray(demos.lengths), j)
        total += lens
        for n in range(len(lens)):
            idx = np.flatnonzero(demos.phase[n, :demos.lengths[n]] == j)
            np.testing.assert_array_equal(seg[n, :lens[n]], x[n, idx])
    np.testing.assert_array_equal(total, demos.lengths)
    # the rotation progress runs from 0 (home) to 1 (grasp orientation) within the reach phase
    assert np.allclose(x[:, 0, 4], 0.0, atol=0.05) and np.allclose(x[np.arange(4), demos.lengths - 1, 4], 1.0, atol=1e-3)


def test_the_grasp_orientation_is_learned_in_the_object_frame(tiny):
    """The learned rotation of each mode, put at a demonstration's block frame, is the expert's grasp
    of that block (the planner does not call the expert); a demonstration that grasped another
    face does not move the mean."""
    demos, model = tiny["demos"], tiny["model"]
    rot = np.asarray(model.grasp_rotation)
    assert rot.shape == (2, 3, 3)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    for n in range(len(demos.lengths)):
        A = np.asarray(demos.frames_A[n, 1])
        yaw = np.arctan2(A[1, 0], A[0, 0])
        mode = int(demos.grasp_mode[n])
        want = np.asarray(expert.grasp_rotation(mode, demos.frames_b[n, 1], yaw))
        got = A @ rot[mode]
        assert np.arccos(np.clip((np.trace(want.T @ got) - 1) / 2, -1, 1)) < 0.02, (n, mode)
    # a fifth top demonstration grasping the face a quarter turn away: the mean stays
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], np.float32)
    top = int(np.flatnonzero(np.asarray(demos.grasp_mode) == ABOVE)[0])
    odd = demos._replace(**{k: np.concatenate([getattr(demos, k), getattr(demos, k)[top:top + 1]])
                            for k in ("lengths", "action", "phase", "grasp_mode", "frames_b")},
                         frames_A=np.concatenate([demos.frames_A, demos.frames_A[top:top + 1] @ turn]))
    np.testing.assert_allclose(scenes.grasp_rotations(odd), rot, atol=1e-5)
    only_top = demos._replace(grasp_mode=np.zeros_like(demos.grasp_mode))
    got = scenes.grasp_rotations(only_top)
    np.testing.assert_array_equal(got[SIDE], got[ABOVE])  # no side data: the top rotation


def test_the_release_ends_at_one_point_of_the_grasp_frame(tiny):
    """Seen from GRASP_FRAME (the demonstration's grasp orientation at the target), the end of every
    release is the expert's retreat keypoint of its grasp mode, whatever the block's pose: back
    along the approach by the standoff, and for side grasps also 3 cm up (x_g points up)."""
    demos, c = tiny["demos"], expert.ExpertConfig()
    assert scenes.skill_frames("pick_place")["release"] == (demos.frame_names[2], scenes.GRASP_FRAME)
    x = scenes.task_space(demos)
    seg, lens = scenes.segment(x, np.asarray(demos.phase), np.asarray(demos.lengths), PHASE_NAMES.index("release"))
    end = seg[np.arange(len(lens)), lens - 1, :3].astype(np.float64)
    frames = scenes.frames_by_name(demos.frame_names, np.asarray(demos.frames_A, np.float64),
                                   np.asarray(demos.frames_b, np.float64), scenes.demo_grasp_rotations(demos))
    A, b = frames[scenes.GRASP_FRAME]
    np.testing.assert_array_equal(b, np.asarray(demos.frames_b)[:, 2])
    local = np.einsum("nji,nj->ni", A, end - b)
    want = {ABOVE: [0.0, 0.0, -(c.standoff + c.place_clearance + c.grasp_dz_above)],
            SIDE: [c.place_clearance + 0.03, 0.0, -c.standoff]}
    modes = np.asarray(demos.grasp_mode)
    assert set(modes) == {ABOVE, SIDE}
    for n in range(len(lens)):
        np.testing.assert_allclose(local[n], want[int(modes[n])], atol=2e-3, err_msg=f"demonstration {n}")


def test_bad_demonstrations_are_a_value_error(tmp_path, example_path):
    with pytest.raises(ValueError, match="no such dataset"):
        scenes.load_demos("pick_place", tmp_path / "missing.npz", n=4)
    with pytest.raises(ValueError, match="expected a stack dataset"):
        scenes.load_demos("stack", example_path, n=4)
    with pytest.raises(ValueError, match="scene"):
        scenes.load_demos("pick_and_place", example_path, n=4)
    with pytest.raises(ValueError, match=r"n: expected 1\.\.500 demonstrations, got 501"):
        scenes.load_demos("pick_place", example_path, n=501)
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


def test_a_skills_file_of_another_format_is_a_value_error(tmp_path, tiny):
    path = scenes.save_model(tmp_path / "skills.npz", tiny["model"])
    with np.load(path) as f:
        data = {k: f[k] for k in f.files}
    data["meta"] = np.asarray(str(data["meta"]).replace(f'"format": {scenes.MODEL_FORMAT}', '"format": 1'))
    np.savez(tmp_path / "old.npz", **data)
    with pytest.raises(ValueError, match=f"format 1, expected {scenes.MODEL_FORMAT}"):
        scenes.load_model(tmp_path / "old.npz")
    data = {k: v for k, v in data.items() if k not in ("meta", "grasp_rotation")}
    with np.load(path) as f:
        data["meta"] = f["meta"]
    np.savez(tmp_path / "no_rotation.npz", **data)
    with pytest.raises(ValueError, match="grasp_rotation"):
        scenes.load_model(tmp_path / "no_rotation.npz")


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


def test_mode_visits_agree_with_the_step_shares_and_count_every_demonstration(tiny):
    """Against the same hard assignment counted by steps (`side_step_share`): a state only one
    mode's steps fall in is entered by none of the other mode's demonstrations, a state no step
    falls in (share 0.5 by convention) by none at all; every demonstration enters a state of
    every skill, the fractions are multiples of 1 / (the mode's demonstrations), and the learned
    model carries the same visits."""
    demos, model = tiny["demos"], tiny["model"]
    counts = np.bincount(np.asarray(demos.grasp_mode), minlength=2)  # 3 above, 1 side
    visits = scenes.mode_visits(model, demos)
    shares = scenes.side_step_share(model, demos)
    assert len(visits) == len(shares) == len(model.skills)
    for v, frac, skill, kept in zip(visits, shares, model.skills, model.mode_visits):
        assert v.shape == (2, skill.n_states) and np.all((0 <= v) & (v <= 1))
        np.testing.assert_array_equal(v, kept)
        assert np.all(v[scenes.SIDE][frac == 0] == 0) and np.all(v[scenes.ABOVE][frac == 1] == 0)
        assert np.all(v[:, (frac > 0) & (frac < 1) & (frac != 0.5)] > 0)  # steps of both modes: both enter
        used = v.max(axis=0) > 0
        assert np.all(frac[~used] == 0.5) and np.all(v.sum(axis=1) >= 1 - 1e-9)
        np.testing.assert_allclose(v * counts[:, None], np.round(v * counts[:, None]), atol=1e-9)


def test_mode_states_by_enumeration():
    """Every pair of (often, seldom) entries per mode, checked against the rule in words: a mode
    loses a state only when it seldom enters it and the other mode often does; with one mode
    demonstrated (the other's row NaN) that mode keeps every state."""
    lo, hi = scenes.MODE_SHARE / 2, scenes.MODE_SHARE  # seldom, often (the threshold itself counts as often)
    visits = np.array([[lo, lo, hi, hi, 1.0, 0.0],
                       [lo, hi, lo, hi, 1.0, 1.0]])
    got = scenes.mode_states(visits)
    for k in range(visits.shape[1]):
        for m in (0, 1):
            often = visits[:, k] >= scenes.MODE_SHARE
            assert got[m, k] == (often[m] or not often[1 - m]), (m, k)
    np.testing.assert_array_equal(got, [[True, False, True, True, True, False], [True, True, False, True, True, True]])
    alone = np.stack([visits[0], np.full(6, np.nan)])
    assert scenes.mode_states(alone)[0].all()
    assert scenes.mode_states(alone[::-1])[1].all()
