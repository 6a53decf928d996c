"""The MJCF (C MuJoCo), FK against mj_kinematics, IK accuracy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import sawyer


@pytest.mark.parametrize("scene", envs.TASKS)
def test_scene_compiles_with_mjx_friendly_settings(scene):
    m = sawyer.load_model(scene)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.iterations <= 6
    assert m.nu == 9 and m.njnt >= 9
    assert not np.any(m.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER)
    # no geom collides through contype/conaffinity: every contact is an explicit pair
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)
    allowed = {"pad_l", "pad_r", "block", "block_a", "block_b", "table"}
    for g1, g2 in zip(m.pair_geom1, m.pair_geom2):
        assert {m.geom(g1).name, m.geom(g2).name} <= allowed
    # joint ranges and servos as in the facts file
    np.testing.assert_allclose(m.jnt_range[m.joint("right_j1").id], [-3.8095, 2.2736])
    np.testing.assert_allclose(m.actuator_forcerange[:7, 1], [80, 80, 40, 40, 9, 9, 9])


def _run(m, d, seconds):
    for _ in range(int(round(seconds / m.opt.timestep))):
        mujoco.mj_step(m, d)


def test_servos_hold_home_pose():
    m = sawyer.load_model("pick_place")
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    _run(m, d, 2.0)
    assert np.abs(d.qpos[:7] - sawyer.HOME_QPOS).max() < 1e-3
    assert np.abs(d.qvel[:7]).max() < 1e-3


def test_block_stays_grasped_while_lifting():
    """Fingers close on the block at a top grasp; the arm then lifts 15 cm in 1.5 s."""
    m = sawyer.load_model("pick_place")
    d = mujoco.MjData(m)
    kin = sawyer.default_kinematics()
    block = np.array([0.6, 0.0, 0.025])
    rot = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    home = jnp.asarray(sawyer.HOME_QPOS)
    q_grasp = np.asarray(sawyer.ik(kin, jnp.asarray(block + [0, 0, 0.006], jnp.float32), jnp.asarray(rot, jnp.float32), home))
    mujoco.mj_resetDataKeyframe(m, d, 0)
    d.qpos[:7] = q_grasp
    d.qpos[9:12] = block
    d.ctrl[:7] = q_grasp
    _run(m, d, 0.3)
    d.ctrl[7:] = 0.0  # close
    _run(m, d, 0.5)
    assert d.qpos[7] > 0.02, "fingers stopped by the block"
    for s in np.linspace(0, 1, 30):
        target = block + [0, 0, 0.006 + 0.15 * s]
        q = np.asarray(sawyer.ik(kin, jnp.asarray(target, jnp.float32), jnp.asarray(rot, jnp.float32), jnp.asarray(d.ctrl[:7], jnp.float32)))
        d.ctrl[:7] = q
        _run(m, d, 0.05)
    _run(m, d, 1.0)
    assert d.qpos[11] > block[2] + 0.13, f"block at z={d.qpos[11]:.3f}, not lifted"
    assert np.linalg.norm(d.qpos[9:12] - d.site("ee").xpos) < 0.02


@pytest.mark.parametrize("x64_on", [False, True])
def test_fk_matches_mj_kinematics(x64_on):
    from tests.helpers import enable_x64

    m = sawyer.load_model("sawyer")
    d = mujoco.MjData(m)
    kin = sawyer.arm_kinematics(m)
    rng = np.random.default_rng(0)
    with enable_x64(x64_on):
        dtype = jnp.float64 if x64_on else jnp.float32
        f = jax.jit(lambda q: sawyer.fk(kin, q))
        for _ in range(20):
            q = rng.uniform(kin.lower, kin.upper)
            d.qpos[:7] = q
            mujoco.mj_kinematics(m, d)
            p, r = f(jnp.asarray(q, dtype))
            assert p.dtype == dtype
            tol = 1e-10 if x64_on else 2e-6
            np.testing.assert_allclose(np.asarray(p), d.site("ee").xpos, atol=tol)
            np.testing.assert_allclose(np.asarray(r), d.site("ee").xmat.reshape(3, 3), atol=tol)


def test_ik_reaches_random_reachable_targets():
    """Targets = FK of random joint configurations around home; IK from home within 1 mm."""
    kin = sawyer.default_kinematics()
    rng = np.random.default_rng(1)
    qs = np.clip(sawyer.HOME_QPOS + rng.uniform(-0.5, 0.5, (64, 7)), kin.lower + 0.05, kin.upper - 0.05)
    pos, rot = jax.vmap(lambda q: sawyer.fk(kin, q))(jnp.asarray(qs, jnp.float32))
    home = jnp.asarray(sawyer.HOME_QPOS)
    solve = jax.jit(jax.vmap(lambda p: sawyer.ik(kin, p, None, home)))
    q = solve(pos)
    p2 = jax.vmap(lambda q: sawyer.fk(kin, q)[0])(q)
    err = np.linalg.norm(np.asarray(p2 - pos), axis=1)
    assert err.max() < 1e-3, err.max()
    assert np.all(np.asarray(q) >= kin.lower) and np.all(np.asarray(q) <= kin.upper)
    # with orientation, from a perturbed start: position within 1 mm, rotation within 1e-3
    start = jnp.asarray(qs + rng.uniform(-0.2, 0.2, qs.shape), jnp.float32)
    q = jax.jit(jax.vmap(lambda p, r, q0: sawyer.ik(kin, p, r, q0)))(pos, rot, start)
    p2, r2 = jax.vmap(lambda q: sawyer.fk(kin, q))(q)
    assert np.linalg.norm(np.asarray(p2 - pos), axis=1).max() < 1e-3
    assert np.abs(np.asarray(r2 - rot)).max() < 1e-3


def test_ik_respects_joint_limits_for_unreachable_target():
    kin = sawyer.default_kinematics()
    q = sawyer.ik(kin, jnp.array([3.0, 0.0, 0.5]), None, jnp.asarray(sawyer.HOME_QPOS))
    assert np.all(np.isfinite(np.asarray(q)))
    assert np.all(np.asarray(q) >= kin.lower) and np.all(np.asarray(q) <= kin.upper)


def test_load_model_rejects_unknown_scene():
    with pytest.raises(ValueError, match="scene"):
        sawyer.load_model("kitchen")
