"""Task stages of the manipulation scenes against hand-made block paths, tolerances from the scene configs."""

import numpy as np
import pytest

import envs
from envs import stages
from envs.core import block_goal


def _block_path(points, steps=10, length=31):
    """[length, 3] piecewise-linear block path through `points`, resting at the last one."""
    pts = np.asarray(points, float)
    path = np.concatenate([np.linspace(a, b, steps, endpoint=False) for a, b in zip(pts[:-1], pts[1:])] + [pts[-1:]])
    return np.concatenate([path, np.repeat(pts[-1:], length - len(path), 0)])


def test_task_stages_follow_hand_made_episodes():
    z, g = 0.025, np.array([0.6, 0.1, 0.025])  # resting height, the pick_place target
    start, up, over = np.array([0.5, -0.1, z]), np.array([0.5, -0.1, z + 0.1]), g + [0, 0, 0.1]
    paths = [
        _block_path([start, start + [0.05, 0, 0]]),            # pushed along the table: nothing
        _block_path([start, up, up + [0.1, 0, 0], start]),     # lifted, never near the target
        _block_path([start, up, over, g + [0.05, 0, 0]]),      # carried over it, set down 5 cm off
        _block_path([start, up, over, g + [0.01, 0, 0]]),      # placed 1 cm off, fingers still closed
        _block_path([start, up, over, g + [0.01, 0, 0]]),      # placed and released, but the env says no
        _block_path([start, up, over, g]),                     # all the way
    ]
    phi = np.stack([np.concatenate([p, np.broadcast_to(g, p.shape)], -1) for p in paths])
    opening = np.array([1.0, 1.0, 1.0, 0.2, 1.0, 1.0])
    success = np.array([False, False, False, False, False, True])
    st = stages.task_stages("pick_place", phi, opening, success)
    got = np.stack([st[k] for k in stages.STAGES], 1).sum(1)  # how many stages each episode passed
    np.testing.assert_array_equal(got, [0, 1, 2, 3, 4, 5])
    np.testing.assert_allclose(st["xy_err"], [np.hypot(0.05, 0.2), np.hypot(0.1, 0.2), 0.05, 0.01, 0.01, 0.0], atol=1e-12)
    assert st["closest_xy"][0] == np.inf and st["closest_xy"][-1] == pytest.approx(0.0, abs=1e-12)
    summary = stages.stage_summary(st)
    assert summary["grasped"] == 5 / 6 and summary["success"] == 1 / 6
    assert summary["xy_err_cm_median_grasped"] == pytest.approx(1.0)
    assert "grasped 83.3% > carried 66.7%" in stages.stage_line(summary)


def test_stack_stages_need_the_block_on_top():
    base = np.array([0.6, 0.1, 0.025])
    start, up = np.array([0.5, -0.1, 0.025]), np.array([0.5, -0.1, 0.15])
    on_top, beside = base + [0.005, 0, 0.05], base + [0.01, 0, 0]  # beside: pushed into the base's place
    paths = [_block_path([start, up, base + [0.005, 0, 0.1], end]) for end in (on_top, beside)]
    phi = np.stack([np.concatenate([p, np.broadcast_to(base, p.shape)], -1) for p in paths])
    st = stages.task_stages("stack", phi, np.ones(2), np.array([True, False]))
    assert st["carried"].all() and st["placed"].tolist() == [True, False] and st["success"].tolist() == [True, False]
    with pytest.raises(ValueError, match="phi"):
        stages.task_stages("stack", phi[..., :3], np.ones(2), np.ones(2, bool))
    with pytest.raises(ValueError, match="scene"):
        stages.task_stages("reach", phi, np.ones(2), np.ones(2, bool))
    assert stages.stage_summary({}) == {} and stages.stage_line({}) == ""


def test_a_carried_block_that_is_not_placed_is_lost_setting_down_or_after():
    """Hand-made stacking episodes: set down 3 cm off the goal, or dropped beside the base, are
    lost setting down; set down on the goal and then dragged 4 cm is lost after; an unmoved block
    has no set-down. The fractions come from the five episodes counted by hand."""
    base = np.array([0.6, 0.1, 0.025])
    goal = block_goal("stack", np.concatenate([base, base]))
    start, up, over = np.array([0.5, -0.1, 0.025]), np.array([0.5, -0.1, 0.2]), goal + [0, 0, 0.1]
    dx = lambda d: np.array([d, 0.0, 0.0])  # noqa: E731
    paths = [
        [start, up, over, over + dx(0.03), goal + dx(0.03)],               # set down 3 cm off
        [start, up, over, goal, goal + dx(0.04)],                          # set down on it, dragged off
        [start, up, over, over + dx(0.04), base + dx(0.04)],               # dropped beside the base
        [start, up, over, goal, goal],                                     # placed
        [start, start, start, start, start],                               # never grasped
    ]
    phi = np.stack([np.concatenate([p, np.broadcast_to(base, p.shape)], -1)
                    for p in (_block_path(q, length=61) for q in paths)])
    st = stages.task_stages("stack", phi, np.ones(5), np.array([False, False, False, True, False]))
    np.testing.assert_allclose(st["set_down_xy"][:4], [0.03, 0.0, 0.04, 0.0], atol=1e-9)
    assert st["set_down_xy"][4] == np.inf
    assert st["set_down_off"].tolist() == [True, False, True, False, True]
    assert st["carried"].tolist() == [True] * 4 + [False] and st["placed"].tolist() == [False] * 3 + [True, False]
    summary = stages.stage_summary(st)
    assert summary["lost_setting_down"] == 2 / 5 and summary["lost_after_set_down"] == 1 / 5
    assert "40.0% set down off the goal, 20.0% moved after" in stages.stage_line(summary)


def test_stage_tolerances_are_the_scenes():

    assert stages.place_tolerance("pick_place") == envs.default_config("pick_place").success_radius
    assert stages.place_tolerance("stack") == envs.default_config("stack").xy_tolerance


def test_episode_conditions_and_success_by_count_hand_made_episodes():
    start, g, moved = np.array([0.5, -0.1, 0.025]), np.array([0.6, 0.1, 0.025]), np.array([0.6, -0.05, 0.025])
    up = start + [0, 0, 0.1]
    block = np.stack([_block_path([start, start, up, g + [0, 0, 0.1], g], length=41)] * 4)  # lifted from step 10 on
    target = np.broadcast_to(g, block.shape).copy()
    target[1, 5:] = moved    # moved at step 5: the block is on the table
    target[2, 15:] = moved   # moved at step 15: the block is 5 cm up
    target[3, 20:] = g + [0.0005, 0, 0]  # 0.5 mm: not a move
    set_down = _block_path([start, start, up, start, start], length=41)  # lifted, set down at step 30
    block, target = np.concatenate([block, set_down[None]]), np.concatenate([target, target[:1]])
    target[4, 35:] = moved   # moved at step 35, the block back on the table
    phi = np.concatenate([block, target], -1)
    psi = np.zeros((5, phi.shape[1], 5))
    psi[[0, 2, 4], :, 3] = 1.0  # top
    psi[1, :, 4] = 1.0          # side; episode 3 asks for no mode
    cond = stages.episode_conditions("pick_place", phi, psi)
    np.testing.assert_array_equal(cond["grasp_mode"], [0, 1, 0, -1, 0])
    np.testing.assert_array_equal(cond["target_move"], [0, 1, 2, 0, 1])
    phi, psi, cond = phi[:4], psi[:4], {k: v[:4] for k, v in cond.items()}
    assert set(stages.episode_conditions("stack", phi, psi)) == {"grasp_mode"}

    success = np.array([[True, False, True, True], [False, False, True, False]])  # two seeds
    by = stages.success_by(success, {k: np.broadcast_to(v, success.shape) for k, v in cond.items()})
    # brute force: the pooled rate over the episodes with each label
    assert by["grasp_mode"] == {"top": {"rate": 3 / 4, "n": 4}, "side": {"rate": 0.0, "n": 2}}
    assert by["target_move"] == {"none": {"rate": 2 / 4, "n": 4}, "before the lift": {"rate": 0.0, "n": 2},
                                 "while lifted": {"rate": 1.0, "n": 2}}
    line = stages.success_by_line(by)
    assert "top 75.0% (n 4), side 0.0% (n 2)" in line and "while lifted 100.0% (n 2)" in line
    assert stages.success_by_line({"grasp_mode": {"top": {"rate": 1.0, "n": 3}}}) == ""
    assert stages.success_by(success, cond) == by  # [E] labels broadcast over the seeds
    with pytest.raises(ValueError, match="broadcast"):
        stages.success_by(success, {"grasp_mode": np.zeros(3, int)})
    with pytest.raises(ValueError, match="keys"):
        stages.success_by(success, {"mode": cond["grasp_mode"]})
    with pytest.raises(ValueError, match="psi"):
        stages.episode_conditions("pick_place", phi, psi[:2])
    with pytest.raises(ValueError, match="scene"):
        stages.episode_conditions("reach", phi, psi)


def test_stages_by_counts_each_label_by_hand():
    """Per grasp mode, the stage fractions of its episodes counted by hand; [E] labels broadcast
    over [seeds, E] stages; no stages give no breakdown."""
    grasped = np.array([[1, 1, 1, 0], [1, 0, 1, 1]], bool)
    carried = np.array([[1, 0, 1, 0], [1, 0, 0, 1]], bool)
    st = {"grasped": grasped, "carried": carried, "placed": carried, "released": carried, "success": carried,
          "xy_err": np.array([[0.01, 0.2, 0.03, 0.5], [0.02, 0.4, 0.3, 0.05]]), "closest_xy": np.zeros((2, 4))}
    modes = np.array([0, 1, 0, 1])
    by = stages.stages_by(st, {"grasp_mode": modes})
    top, side = by["grasp_mode"]["top"], by["grasp_mode"]["side"]
    assert top["grasped"] == 1.0 and top["carried"] == pytest.approx(3 / 4)       # episodes 0 and 2, both seeds
    assert side["grasped"] == pytest.approx(2 / 4) and side["carried"] == pytest.approx(1 / 4)
    assert top["xy_err_cm_median_grasped"] == pytest.approx(2.5)   # of 1, 3, 2, 30 cm
    assert side["xy_err_cm_median_grasped"] == pytest.approx(12.5)  # of 20, 5 cm
    assert stages.stages_by({}, {"grasp_mode": modes}) == {}
    with pytest.raises(ValueError, match="keys"):
        stages.stages_by(st, {"mode": modes})
