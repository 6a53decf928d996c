"""armdn.evaluation: rollouts of several seeds or sharded over devices."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

import envs
from armdn import evaluation, model, scenes, train
from armdn.policy import make_policy, policy_params
from envs.run import run_episodes
from tests.helpers import assert_trees_close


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


def test_evaluation_conditions_are_the_episodes_grasp_modes():
    """`evaluate` labels each episode with the grasp mode its reset drew (the env's own record)."""
    hyper = scenes.Hyper(hidden=8, n_components=2)
    cfg = scenes.train_config("ac_lstm_mdn", "pick_place", hyper)
    one = [train.TrainState(model.init(jax.random.key(s), cfg.model), (), np.int32(0), model.identity_normalizer(cfg.model))
           for s in range(2)]
    states = jax.tree.map(lambda *x: np.stack(x), *one)
    ev, _ = evaluation.evaluate(cfg, states, "pick_place", 6, seed=7, batch=3, horizon=3)
    env = evaluation.make_env("pick_place", batch=3, horizon=3)
    keys = [jax.random.split(jax.random.fold_in(jax.random.key(7), c), 3) for c in range(2)]
    reset = jax.vmap(lambda k: env.reset(jax.random.split(k, 3)[0]))  # `envs.run.episode`'s reset key
    drawn = np.concatenate([np.asarray(reset(k).info["grasp_mode"]) for k in keys])
    assert set(ev.conditions) == {"grasp_mode", "target_move"} and ev.conditions["grasp_mode"].shape == (2, 6)
    np.testing.assert_array_equal(ev.conditions["grasp_mode"], np.broadcast_to(drawn, (2, 6)))
    np.testing.assert_array_equal(ev.conditions["target_move"], 0)  # 3 steps: no move yet


def test_evaluation_on_given_reset_keys_runs_the_episodes_of_env_reset():
    """With reset_keys, episode i is env.reset(reset_keys[i]) (the episodes another method runs
    from the same keys): its phi at the first step and its grasp mode are that reset's, also in
    the padded last chunk; keys of another shape are refused."""
    cfg = scenes.train_config("ac_lstm_mdn", "pick_place", scenes.Hyper(hidden=8, n_components=2))
    one = [train.TrainState(model.init(jax.random.key(s), cfg.model), (), np.int32(0), model.identity_normalizer(cfg.model))
           for s in range(2)]
    states = jax.tree.map(lambda *x: np.stack(x), *one)
    keys = jax.random.split(jax.random.key(11), 7)
    ev, kept = evaluation.evaluate(cfg, states, "pick_place", 7, batch=3, horizon=2, reset_keys=keys, keep=3)
    env = evaluation.make_env("pick_place", batch=7, horizon=2)
    reset = jax.vmap(env.reset)(keys)
    np.testing.assert_array_equal(ev.conditions["grasp_mode"], np.broadcast_to(np.asarray(reset.info["grasp_mode"]), (2, 7)))
    for s in range(2):
        np.testing.assert_allclose(kept["phi"][s, :, 0], np.asarray(reset.obs["phi"])[:3], atol=1e-6)
    with pytest.raises(ValueError, match=r"reset_keys: expected \[6\] keys"):
        evaluation.evaluate(cfg, states, "pick_place", 6, batch=3, horizon=2, reset_keys=keys)
