"""envs.run: the episode runner's chunking, padding, per-episode / per-seed params and reset keys."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import sawyer
from envs.run import chunk_rows, run_episodes
from tests.helpers import assert_trees_close


def _noisy_policy():
    """action = [q + scale * N(0, 1) per step, 0]: the episode's keys and params both matter."""

    def init(params, obs, key):
        return jnp.zeros((), jnp.int32)

    def apply(params, obs, carry, key):
        q = params["q"] + params["scale"] * jax.random.normal(key, (7,))
        return jnp.concatenate([q, jnp.zeros(1)]), carry + 1

    return envs.Policy(init, apply)


@pytest.fixture(scope="module")
def env():
    return envs.make("reach", impl="warp", max_batch=8, horizon=3, goal_change_prob=1.0, goal_change_time=(0.0, 0.05))


def _params(n=None):
    q, scale = jnp.asarray(sawyer.HOME_QPOS), jnp.asarray(0.05)
    if n is None:
        return {"q": q, "scale": scale}
    return {"q": q + 0.01 * jnp.arange(n)[:, None], "scale": scale * (1 + jnp.arange(n))}


def test_chunk_rows_pad_the_last_chunk_with_the_first_rows():
    assert [r.tolist() for r in chunk_rows(5, 2)] == [[0, 1], [2, 3], [4, 0]]
    assert [r.tolist() for r in chunk_rows(3, 4)] == [[0, 1, 2]]  # one chunk, not padded
    assert [r.tolist() for r in chunk_rows(4, 2)] == [[0, 1], [2, 3]]


def test_chunked_and_padded_episodes_equal_one_batch(env):
    keys = jax.random.split(jax.random.key(0), 5)
    one = run_episodes(env, _noisy_policy(), _params(), keys)
    chunked = run_episodes(env, _noisy_policy(), _params(), keys, max_batch=2)  # 2 + 2 + 1 padded to 2
    assert one.action.shape == (5, 3, 8) and chunked.action.shape == (5, 3, 8)
    assert_trees_close(chunked, one, rtol=1e-5, atol=1e-6)
    assert not np.allclose(one.action[0], one.action[1])  # the episodes differ
    traj, metrics = envs.rollout(env, _noisy_policy(), _params(), jax.random.key(0), n_envs=5)
    assert_trees_close(traj, one, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(metrics["success"]), np.asarray(one.success[:, -1]))


def test_per_episode_params_equal_separate_runs(env):
    keys = jax.random.split(jax.random.key(1), 3)
    params = _params(3)
    together = run_episodes(env, _noisy_policy(), params, keys, params_axis="episode", max_batch=2)
    for i in range(3):
        alone = run_episodes(env, _noisy_policy(), jax.tree.map(lambda x: x[i], params), keys[i:i + 1])
        assert_trees_close(jax.tree.map(lambda x: x[i:i + 1], together), alone, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="one row per episode"):
        run_episodes(env, _noisy_policy(), _params(2), keys, params_axis="episode")


def test_per_seed_params_run_every_episode(env):
    keys = jax.random.split(jax.random.key(2), 3)
    params = _params(2)
    seeds = run_episodes(env, _noisy_policy(), params, keys, params_axis="seed", max_batch=2)
    assert seeds.action.shape == (2, 3, 3, 8)
    for s in range(2):
        alone = run_episodes(env, _noisy_policy(), jax.tree.map(lambda x: x[s], params), keys)
        assert_trees_close(jax.tree.map(lambda x: x[s], seeds), alone, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="params_axis"):
        run_episodes(env, _noisy_policy(), params, keys, params_axis="seeds")


def test_exact_reset_starts_from_the_key_itself(env):
    keys = jax.random.split(jax.random.key(3), 2)
    traj = run_episodes(env, _noisy_policy(), _params(), keys, exact_reset=True)
    reset = jax.jit(jax.vmap(env.reset))(keys)
    np.testing.assert_allclose(np.asarray(traj.obs["phi"][:, 0]), np.asarray(reset.obs["phi"]), atol=1e-6)
    split = run_episodes(env, _noisy_policy(), _params(), keys)
    assert not np.allclose(np.asarray(split.obs["phi"][:, 0]), np.asarray(reset.obs["phi"]))
