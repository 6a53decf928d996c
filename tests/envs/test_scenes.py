"""Scenes: reset/step under jit + vmap, random actions, success on hand-made states, schedule."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import core, sawyer

B = 4


@pytest.fixture(scope="module", params=envs.TASKS)
def scene(request):
    env = envs.make(request.param, impl="warp", max_batch=16)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    states = reset(jax.random.split(jax.random.key(0), B))
    return env, reset, step, states


def test_reset_obs_contract(scene):
    env, _, _, s = scene
    n_phi = {"reach": 3, "pick_place": 8, "stack": 8}[env.name]
    shapes = {"qpos": (7,), "qvel": (7,), "gripper": (1,), "ee_pos": (3,), "phi": (n_phi,), "psi": (5,)}
    assert set(s.obs) == set(shapes)
    for k, shp in shapes.items():
        assert s.obs[k].shape == (B,) + shp and s.obs[k].dtype == jnp.float32, k
    # psi: the task one-hot, then the grasp mode the task asks for (none for reach)
    psi = np.asarray(s.obs["psi"])
    np.testing.assert_array_equal(psi[:, :3], np.broadcast_to(np.eye(3)[envs.TASKS.index(env.name)], (B, 3)))
    mode = np.asarray(s.info["grasp_mode"])
    np.testing.assert_array_equal(psi[:, 3:], (mode[:, None] == np.arange(2)).astype(np.float32))
    assert np.all(mode == -1) if env.name == "reach" else np.all((mode == 0) | (mode == 1))
    np.testing.assert_allclose(np.asarray(s.obs["gripper"]), 1.0, atol=1e-5)  # open at reset
    # randomised task parameters differ between episodes
    assert np.ptp(np.asarray(s.obs["phi"]), axis=0).max() > 1e-3
    P = {"reach": 2, "pick_place": 3, "stack": 3}[env.name]
    assert s.info["frames_A"].shape == (B, P, 3, 3) and s.info["frames_b"].shape == (B, P, 3)
    np.testing.assert_allclose(np.asarray(s.info["frames_A"][:, 0]), np.broadcast_to(np.eye(3), (B, 3, 3)))
    # the end-effector obs is the FK of the joint angles
    p = jax.vmap(lambda q: sawyer.fk(env.kin, q)[0])(s.obs["qpos"])
    np.testing.assert_allclose(np.asarray(p), np.asarray(s.obs["ee_pos"]), atol=1e-5)


def test_dist_metric_is_the_goal_distance(scene):
    """metrics["dist"]: end effector to goal (reach), block to target (pick_place), block to the top
    of the bottom block (stack), from phi's block and goal entries."""
    env, _, _, s = scene
    phi, ee = np.asarray(s.obs["phi"], float), np.asarray(s.obs["ee_pos"], float)
    if env.name == "reach":
        want = np.linalg.norm(ee - np.asarray(s.info["goal"]), axis=-1)
    else:
        want = np.linalg.norm(phi[:, :3] - np.asarray(core.block_goal(env.name, phi)), axis=-1)
    np.testing.assert_allclose(np.asarray(s.metrics["dist"]), want, atol=1e-5)
    assert want.min() > 0.01


def test_random_actions_no_nan(scene):
    env, _, step, s = scene
    key = jax.random.key(1)
    lo, hi = env.ctrl_lo, env.ctrl_hi
    for i in range(8):
        key, k1, k2 = jax.random.split(key, 3)
        q = jax.random.uniform(k1, (B, 7), minval=lo, maxval=hi)
        g = jax.random.uniform(k2, (B, 1))
        s = step(s, jnp.concatenate([q, g], axis=1))
    for leaf in jax.tree.leaves((s.obs, s.reward, s.metrics)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float32)))
    assert np.all(np.asarray(s.info["step"]) == 8)
    assert not np.any(np.asarray(s.done))


def _hold(s):
    """Action that keeps the arm where it is, gripper open."""
    return jnp.concatenate([s.obs["qpos"], jnp.zeros((B, 1))], axis=1)


def _no_change(info):
    return dict(info, change_step=jnp.full_like(info["change_step"], core.NO_CHANGE))


def test_success_on_hand_made_states(scene):
    env, _, step, s = scene
    info = _no_change(s.info)
    qpos = s.data.qpos
    if env.name == "reach":
        ee = s.obs["ee_pos"]
        goals = jnp.stack([ee[0], ee[1] + jnp.array([0.03, 0, 0]), ee[2] + jnp.array([0, 0, -0.025]), ee[3]])
        goals = goals.at[3].add(jnp.array([0.011, 0.011, 0.0]))  # 1.6 cm: inside 2 cm
        info = dict(info, goal_0=goals, goal_1=goals)
        expect = [True, False, False, True]
    elif env.name == "pick_place":
        target = info["goal_0"]
        adr = env.block_qadr
        block = target.at[:, 2].set(0.0249)
        block = block.at[1, 0].add(0.05)                          # 5 cm away
        block = block.at[2, 2].set(0.15)                          # in the air: falling
        qpos = qpos.at[:, adr:adr + 3].set(block).at[:, adr + 3:adr + 7].set(jnp.array([1.0, 0, 0, 0]))
        qpos = qpos.at[3, env.finger_qadr].set(0.0)               # fingers closed: not released
        expect = [True, False, False, False]
    else:
        b = s.data.qpos[:, env.b_qadr:env.b_qadr + 3].at[:, 2].set(0.0249)
        a = b + jnp.array([0.0, 0.0, 0.0489])
        a = a.at[1, 0].add(0.03)                                   # off the top (3 cm in x)
        a = a.at[2].set(b[2] + jnp.array([0.15, 0.0, 0.0]))       # on the table beside it
        qpos = qpos.at[:, env.a_qadr:env.a_qadr + 3].set(a).at[:, env.a_qadr + 3:env.a_qadr + 7].set(jnp.array([1.0, 0, 0, 0]))
        qpos = qpos.at[:, env.b_qadr:env.b_qadr + 3].set(b).at[:, env.b_qadr + 3:env.b_qadr + 7].set(jnp.array([1.0, 0, 0, 0]))
        qpos = qpos.at[3, env.finger_qadr].set(0.0)
        a = a.at[2].set(a[2].at[2].set(0.0249))
        qpos = qpos.at[2, env.a_qadr:env.a_qadr + 3].set(a[2])
        expect = [True, False, False, False]
    s2 = s.replace(data=s.data.replace(qpos=qpos, qvel=jnp.zeros_like(s.data.qvel)), info=info)
    action = _hold(s2)
    if env.name != "reach":
        action = action.at[3, 7].set(1.0)  # keep the closed fingers closed
    out = step(s2, action)
    assert list(np.asarray(out.metrics["success"])) == expect, {k: np.asarray(v) for k, v in out.metrics.items()}


def test_goal_schedule_applied_in_step(scene):
    env, _, step, s = scene
    change = jnp.array([1, 2, core.NO_CHANGE, 0], jnp.int32)
    g0 = s.info["goal_0"]
    g1 = g0 + jnp.array([0.0, 0.05, 0.0])
    info = dict(s.info, change_step=change, goal_0=g0, goal_1=g1)
    s = s.replace(info=info)
    for t in (1, 2):
        s = step(s, _hold(s))
        want = np.where((np.asarray(change) <= t)[:, None], np.asarray(g1), np.asarray(g0))
        np.testing.assert_allclose(np.asarray(s.info["goal"]), want)
        if env.name != "stack":  # the goal is part of phi
            np.testing.assert_allclose(np.asarray(s.obs["phi"][:, 3 * env.n_phi_points - 3:3 * env.n_phi_points]),
                                       want, atol=1e-6)


def test_schedule_sampling_statistics():
    env = envs.make("reach", impl="warp", goal_change_prob=0.5, goal_change_time=(1.0, 2.0))
    sched = jax.vmap(lambda k: env.sample_schedule(k, jnp.zeros(3), jnp.ones(3)))(jax.random.split(jax.random.key(3), 2000))
    cs = np.asarray(sched["change_step"])
    changed = cs < core.NO_CHANGE
    assert abs(changed.mean() - 0.5) < 0.05
    assert cs[changed].min() >= 40 and cs[changed].max() <= 80  # 1..2 s at 25 ms


def test_make_validates():
    with pytest.raises(ValueError, match="name"):
        envs.make("juggle")
    with pytest.raises(ValueError, match="unknown config fields"):
        envs.make("reach", horizn=10)
    with pytest.raises(ValueError, match="impl"):
        envs.make("reach", impl="cuda")
    with pytest.raises(ValueError, match="ctrl_dt"):
        envs.make("reach", ctrl_dt=0.012)
    assert envs.make("reach", impl="auto").impl == envs.default_impl()
    assert envs.default_config("stack").horizon == envs.make("stack").config.horizon


def test_named_physics_sets_its_fields_under_the_overrides():
    """`physics=` applies envs.PHYSICS[name] over the protocol's preset, explicit overrides win
    over it, "reference" changes nothing, and an unknown name is refused."""
    ref = envs.make("stack", protocol="paper").config
    fast = envs.make("stack", protocol="paper", physics="fast").config
    assert fast.n_substeps == 3 and (fast.solver_iterations, fast.ls_iterations, fast.joint_friction) == (3, 4, 0.0)
    assert envs.make("stack", protocol="paper", physics="fastest").config.n_substeps == 2
    assert dataclasses.replace(fast, **{k: getattr(ref, k) for k in envs.PHYSICS["fast"]}) == ref
    assert envs.make("stack", physics="fast", joint_friction=0.5).config.joint_friction == 0.5
    assert envs.make("stack", physics="reference").config == envs.make("stack").config
    with pytest.raises(ValueError, match=r"physics: expected one of \('reference', 'fast', 'fastest'\)"):
        envs.make("stack", physics="quick")


@pytest.mark.slow
def test_same_scene_code_on_both_backends():
    """pick_place through envs.make with impl='jax' and impl='warp': same obs after 3 steps.

    Small target offsets keep every servo below its force limit (test_backends.py: MJX-JAX
    departs from C MuJoCo and Warp while a servo saturates)."""
    out = {}
    for impl in ("jax", "warp"):
        env = envs.make("pick_place", impl=impl, max_batch=2)
        s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(5), 2))
        step = jax.jit(jax.vmap(env.step))
        a = jnp.concatenate([s.obs["qpos"] + 0.01, jnp.full((2, 1), 0.5)], axis=1)
        for _ in range(3):
            s = step(s, a)
        out[impl] = s
    for k in ("qpos", "qvel", "gripper", "ee_pos", "phi"):
        np.testing.assert_allclose(np.asarray(out["jax"].obs[k]), np.asarray(out["warp"].obs[k]), atol=2e-4, err_msg=k)
    np.testing.assert_array_equal(np.asarray(out["jax"].metrics["success"]), np.asarray(out["warp"].metrics["success"]))


def test_physics_settings_reach_the_simulator():
    """sim_dt, the solver's limits and tolerance and the joint friction scale land in the model
    (checked against the model file), bad values are refused, and a warp env with non-default
    physics steps as C MuJoCo with the same settings set by hand does (and not as the default)."""
    file = sawyer.load_model("pick_place")
    ov = {"sim_dt": 0.0125, "solver_iterations": 3, "ls_iterations": 4, "solver_tolerance": 1e-6, "joint_friction": 0.0}
    env = envs.make("pick_place", impl="warp", max_batch=1, **ov)
    m = env.mj_model
    assert (m.opt.timestep, m.opt.iterations, m.opt.ls_iterations, m.opt.tolerance) == (0.0125, 3, 4, 1e-6)
    assert env.config.n_substeps == 2 and np.all(m.dof_frictionloss == 0) and np.any(file.dof_frictionloss > 0)
    half = envs.make("pick_place", impl="warp", max_batch=1, joint_friction=0.5).mj_model
    np.testing.assert_allclose(half.dof_frictionloss, 0.5 * file.dof_frictionloss)
    ref = envs.make("pick_place", impl="warp", max_batch=1).mj_model
    assert (ref.opt.timestep, ref.opt.iterations, ref.opt.ls_iterations, ref.opt.tolerance) == \
        (file.opt.timestep, file.opt.iterations, file.opt.ls_iterations, file.opt.tolerance)
    np.testing.assert_array_equal(ref.dof_frictionloss, file.dof_frictionloss)
    for bad in ({"solver_iterations": -1}, {"ls_iterations": 2.5}, {"solver_tolerance": float("nan")},
                {"joint_friction": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            envs.make("pick_place", **bad)

    s = s0 = jax.jit(env.reset)(jax.random.key(2))
    # small target offsets: no servo saturates (test_same_scene_code_on_both_backends)
    action = np.concatenate([np.asarray(s.obs["qpos"]) + 0.01 * np.array([1, -1, 1, 1, -1, 1, 1]), [0.3]])
    step = jax.jit(env.step)
    for _ in range(4):
        s = step(s, jnp.asarray(action, jnp.float32))

    def c_mujoco(m):
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(s0.data.qpos)
        mujoco.mj_forward(m, d)
        f = sawyer.FINGER_OPEN * (1.0 - action[7])
        d.ctrl[:] = np.concatenate([np.clip(action[:7], env.ctrl_lo, env.ctrl_hi), [f, f]])
        for _ in range(4 * int(round(0.025 / m.opt.timestep))):
            mujoco.mj_step(m, d)
        return d.qpos[env.arm_qadr]

    by_hand = sawyer.load_model("pick_place")
    by_hand.opt.timestep, by_hand.opt.iterations, by_hand.opt.ls_iterations, by_hand.opt.tolerance = 0.0125, 3, 4, 1e-6
    by_hand.dof_frictionloss[:] = 0.0
    got = np.asarray(s.obs["qpos"])
    np.testing.assert_allclose(got, c_mujoco(by_hand), atol=1e-5)
    assert np.abs(got - c_mujoco(sawyer.load_model("pick_place"))).max() > 1e-4
