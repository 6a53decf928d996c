"""The set-down study's events against hand-made stacking episodes."""

from __future__ import annotations

import numpy as np
import pytest

from envs import stages
from envs.core import block_goal
from experiments.studies import set_down


def _episode(points, close_until, steps=10, length=61):
    """phi [length, 6] of a block through `points` (then resting) over a fixed base, and actions
    [length - 1, 8] with the gripper closed (1) before step `close_until`, open after."""
    base = np.array([0.6, 0.1, 0.025])
    pts = np.asarray(points, float)
    path = np.concatenate([np.linspace(a, b, steps, endpoint=False) for a, b in zip(pts[:-1], pts[1:])] + [pts[-1:]])
    path = np.concatenate([path, np.repeat(pts[-1:], length - len(path), 0)])
    act = np.zeros((length - 1, 8))
    act[:close_until, 7] = 1.0
    return np.concatenate([path, np.broadcast_to(base, path.shape)], -1), act


def test_events_tell_a_block_moved_while_held_from_one_moved_by_the_release():
    base = np.array([0.6, 0.1, 0.025])
    goal = block_goal("stack", np.concatenate([base, base]))
    start, up, over = np.array([0.5, -0.1, 0.025]), np.array([0.5, -0.1, 0.2]), goal + [0, 0, 0.095]
    off = goal + [0.04, 0, 0]
    eps = [_episode([start, up, over, goal, off, off], close_until=50),   # slid off while held, released at 50
           _episode([start, up, over, goal, goal, off], close_until=35),  # released at 35 on the goal, then moved
           _episode([start, up, over, goal, goal, goal], close_until=35)]  # placed
    phi, act = np.stack([e[0] for e in eps]), np.stack([e[1] for e in eps])
    ee = np.zeros(act.shape[:2] + (3,))
    ee[:, :, 0] = np.arange(act.shape[1]) * 0.01  # the hand moves 1 cm a step
    ev = set_down.set_down_events("stack", phi, act, ee)
    assert ev["t_set"].tolist() == [29, 29, 29]  # the descent over -> goal is within 1 cm from index 29
    assert ev["t_open"].tolist() == [50, 35, 35]
    np.testing.assert_allclose(ev["xy_set"], 0.0, atol=1e-12)
    np.testing.assert_allclose(ev["xy_open"], [0.04, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ev["xy_end"], [0.04, 0.04, 0.0], atol=1e-12)
    # off the goal (>= 1.5 cm; the slides move 4 mm a step): episode 0 from index 34, before its
    # release at 50, so t_off = 50; episode 1 at 44 (its slide starts at 40), 9 steps after its release; episode 2 never
    assert ev["t_off"].tolist() == [50, 44, -1]
    np.testing.assert_allclose(ev["ee_moved"][:2], [0.0, 0.09], atol=1e-12)
    assert np.isnan(ev["ee_moved"][2])
    st = stages.task_stages("stack", phi, np.ones(3), np.array([False, False, True]))
    r = set_down.lost_after_set_down("stack", st, ev)
    assert (r["n"], r["off_before_release"], r["off_after_release"], r["fell"]) == (2, 1, 1, 0)
    assert r["steps_set_to_open_median"] == pytest.approx((21 + 6) / 2)
    with pytest.raises(ValueError, match="phi, action"):
        set_down.set_down_events("stack", phi, act[:, :-1])
