"""armdn.evaluation: final distances, task stages, and rollouts of several seeds or sharded over devices."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import envs
from armdn import evaluation, model, scenes
from armdn.policy import make_policy, policy_params
from envs.run import run_episodes
from tests.helpers import assert_trees_close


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
    st = evaluation.task_stages("pick_place", phi, opening, success)
    got = np.stack([st[k] for k in evaluation.STAGES], 1).sum(1)  # how many stages each episode passed
    np.testing.assert_array_equal(got, [0, 1, 2, 3, 4, 5])
    np.testing.assert_allclose(st["xy_err"], [np.hypot(0.05, 0.2), np.hypot(0.1, 0.2), 0.05, 0.01, 0.01, 0.0], atol=1e-12)
    assert st["closest_xy"][0] == np.inf and st["closest_xy"][-1] == pytest.approx(0.0, abs=1e-12)
    summary = evaluation.stage_summary(st)
    assert summary["grasped"] == 5 / 6 and summary["success"] == 1 / 6
    assert summary["xy_err_cm_median_grasped"] == pytest.approx(1.0)
    assert "grasped 83.3% > carried 66.7%" in evaluation.stage_line(summary)


def test_stack_stages_need_the_block_on_top():
    base = np.array([0.6, 0.1, 0.025])
    start, up = np.array([0.5, -0.1, 0.025]), np.array([0.5, -0.1, 0.15])
    on_top, beside = base + [0.005, 0, 0.05], base + [0.01, 0, 0]  # beside: pushed into the base's place
    paths = [_block_path([start, up, base + [0.005, 0, 0.1], end]) for end in (on_top, beside)]
    phi = np.stack([np.concatenate([p, np.broadcast_to(base, p.shape)], -1) for p in paths])
    st = evaluation.task_stages("stack", phi, np.ones(2), np.array([True, False]))
    assert st["carried"].all() and st["placed"].tolist() == [True, False] and st["success"].tolist() == [True, False]
    with pytest.raises(ValueError, match="phi"):
        evaluation.task_stages("stack", phi[..., :3], np.ones(2), np.ones(2, bool))
    with pytest.raises(ValueError, match="scene"):
        evaluation.task_stages("reach", phi, np.ones(2), np.ones(2, bool))
    assert evaluation.stage_summary({}) == {} and evaluation.stage_line({}) == ""


def test_stage_tolerances_are_the_scenes():

    assert evaluation.place_tolerance("pick_place") == envs.default_config("pick_place").success_radius
    assert evaluation.place_tolerance("stack") == envs.default_config("stack").xy_tolerance


def test_all_seeds_in_one_rollout_equal_one_rollout_per_seed():
    """The runner's "seed" axis (S seeds x n episodes in one program) gives each seed's envs.rollout episodes."""

    cfg = scenes.train_config("ac_lstm_mdn", "pick_place", scenes.Hyper(hidden=8, n_components=2)).model
    params = [policy_params(model.init(jax.random.key(s), cfg), model.identity_normalizer(cfg)) for s in range(2)]
    stacked = jax.tree.map(lambda *x: np.stack(x), *params)
    env = evaluation.make_env("pick_place", batch=6, horizon=4)
    pol = make_policy(cfg, how="sample")
    key = jax.random.key(3)
    keys = jax.random.split(key, 3)
    together = run_episodes(env, pol, stacked, keys, params_axis="seed")
    assert together.action.shape == (2, 3, 4, 8)
    for s in range(2):
        alone = envs.rollout(env, pol, params[s], key, 3)[0]
        assert_trees_close(jax.tree.map(lambda x: x[s], together), alone, rtol=1e-5, atol=1e-6)
    assert not np.allclose(together.action[0], together.action[1])  # the seeds' policies differ
    with pytest.raises(ValueError, match="naconmax"):
        run_episodes(evaluation.make_env("pick_place", batch=2, horizon=4, backend="warp"), pol, stacked, keys,
                     params_axis="seed", max_batch=3)


EVAL_SCRIPT = textwrap.dedent(
    """
    import json, jax, numpy as np
    import envs
    from armdn import model, scenes
    from armdn.policy import make_policy, policy_params
    from envs.run import run_episodes
    from lfd_common.sharding import sweep_mesh

    env = envs.make("reach", impl="jax", horizon=3, goal_change_prob=1.0)
    cfg = scenes.train_config("ac_lstm_mdn", "reach", scenes.Hyper(hidden=8, n_components=2)).model
    params = policy_params(model.init(jax.random.key(0), cfg), model.identity_normalizer(cfg))
    pol = make_policy(cfg, how="sample")
    key = jax.random.key(5)
    keys = jax.random.split(key, 6)
    sharded = run_episodes(env, pol, params, keys, mesh=sweep_mesh())     # 6 episodes over 8 devices
    plain = run_episodes(env, pol, params, keys)                          # one program on one device
    diff = max(float(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))))
               for a, b in zip(jax.tree.leaves(sharded), jax.tree.leaves(plain)))
    print(json.dumps({"n_devices": jax.device_count(), "shape": list(np.shape(sharded.action)), "max_diff": diff}))
    """
)


@pytest.mark.slow
def test_sharded_evaluation_rollouts_equal_one_device_rollouts():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", EVAL_SCRIPT], env=env, cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["n_devices"] == 8 and res["shape"] == [6, 3, 8]
    assert res["max_diff"] < 1e-4
