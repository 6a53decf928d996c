"""The solver-iterations study: its C MuJoCo replay is the benchmark's episode, and it counts."""

import copy

import jax
import mujoco
import numpy as np

import envs
from envs.core import replay_policy
from envs.run import run_episodes
from experiments import bench_closed_loop
from experiments.studies import solver_iterations


def test_c_mujoco_replay_reaches_the_mjx_episodes_states_and_counts_iterations():
    n, horizon = 2, 4
    env = envs.make("pick_place", impl="warp", max_batch=n, horizon=horizon)
    keys = bench_closed_loop.episode_keys(n)
    rows = solver_iterations.row_actions(env, keys)
    assert set(rows) == {"raw MJX", "armdn"} and rows["armdn"].shape == (n, horizon, 8)
    qpos_mjx = run_episodes(env, replay_policy(), {"actions": rows["armdn"]}, keys, horizon,
                            params_axis="episode").final_obs["qpos"]
    qpos, qvel = solver_iterations.reset_states(env, keys)
    iters = solver_iterations.count_iterations(env, qpos, qvel, rows["armdn"])
    assert iters.shape == (n, horizon * env.config.n_substeps)
    assert iters.min() >= 0 and iters.max() <= env.mj_model.opt.iterations and iters.sum() > 0
    # the same episode in C MuJoCo, stepped here without the study's counter
    m = copy.copy(env.mj_model)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
    d = mujoco.MjData(m)
    for i in range(n):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        for t in range(horizon):
            d.ctrl[:] = np.asarray(env.action_to_ctrl(jax.numpy.asarray(rows["armdn"][i, t])))
            mujoco.mj_step(m, d, nstep=env.config.n_substeps)
        np.testing.assert_allclose(d.qpos[env.arm_qadr], np.asarray(qpos_mjx[i]), atol=2e-3)
    for a in rows["armdn"].reshape(-1, 8)[:5]:  # the study's numpy action mapping is the env's
        np.testing.assert_allclose(solver_iterations.ctrl_of(env, a), np.asarray(env.action_to_ctrl(jax.numpy.asarray(a))), atol=1e-6)
    assert not env.mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ISLAND  # the env's model untouched


def test_batch_maximum_is_what_a_vmapped_while_loop_pays():
    iters = np.array([[1, 5, 0, 2], [3, 1, 0, 5]])
    s = solver_iterations.summary(iters, limit=5)
    assert s["mean_per_episode_step"] == iters.mean()
    assert s["batch_max_per_step"] == np.mean([3, 5, 0, 5])
    assert s["share_at_limit"] == 2 / 8 and s["batch_share_at_limit"] == 2 / 4
    assert s["batch_max_by_batch_size"] == {"1": np.mean([1, 5, 0, 2]), "2": np.mean([3, 5, 0, 5])}
