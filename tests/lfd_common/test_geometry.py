"""lfd_common.geometry against closed forms and scipy.spatial.transform."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from lfd_common import geometry

YAWS = np.array([-2.5, -0.3, 0.0, 0.7, 3.0])


def test_min_jerk_profile_and_clipping():
    tau = np.linspace(-0.5, 1.5, 21)
    t = np.clip(tau, 0.0, 1.0)
    np.testing.assert_allclose(geometry.min_jerk(tau), 10 * t**3 - 15 * t**4 + 6 * t**5, atol=1e-12)
    ds = jax.vmap(jax.grad(geometry.min_jerk))(jnp.array([0.0, 1.0]))
    np.testing.assert_allclose(ds, [0.0, 0.0], atol=1e-6)
    assert float(geometry.min_jerk(jnp.array(0.5))) == pytest.approx(0.5)


def test_min_jerk_stays_in_unit_interval_in_float32():
    """Every float32 tau near the ends: the rounded polynomial exceeds 1 there unless clipped."""
    tau = jnp.asarray(np.concatenate([np.linspace(0.99, 1.0, 200001), np.linspace(0.0, 0.01, 20001)]), jnp.float32)
    s = np.asarray(jax.jit(geometry.min_jerk)(tau))
    assert s.dtype == np.float32 and s.min() >= 0.0 and s.max() <= 1.0
    assert np.asarray(jax.jit(geometry.min_jerk)(jnp.float32(1.0))) == 1.0


def test_numpy_in_numpy_out_jax_in_jax_out():
    assert isinstance(geometry.yaw_rotation(0.3), np.ndarray)
    assert geometry.yaw_rotation(0.3).dtype == np.float64
    assert isinstance(geometry.yaw_rotation(jnp.array(0.3)), jax.Array)
    np.testing.assert_allclose(geometry.yaw_rotation(jnp.array(0.3)), geometry.yaw_rotation(0.3), atol=1e-6)


def test_rotation_2d_and_yaw_rotation_match_scipy():
    for yaw in YAWS:
        r = Rotation.from_euler("z", yaw).as_matrix()
        np.testing.assert_allclose(geometry.yaw_rotation(yaw), r, atol=1e-12)
        np.testing.assert_allclose(geometry.rotation_2d(yaw), r[:2, :2], atol=1e-12)
    np.testing.assert_allclose(geometry.yaw_rotation(YAWS), Rotation.from_euler("z", YAWS[:, None]).as_matrix(), atol=1e-12)
    assert geometry.rotation_2d(YAWS).shape == (len(YAWS), 2, 2)


def test_quaternions_match_scipy():
    rng = np.random.default_rng(0)
    for r in Rotation.random(5, random_state=1):
        x, y, z, w = r.as_quat()  # scipy: scalar last
        np.testing.assert_allclose(geometry.quat_to_mat(np.array([w, x, y, z])), r.as_matrix(), atol=1e-12)
    for yaw in rng.uniform(-np.pi, np.pi, 5):
        q = geometry.yaw_quat(yaw)
        np.testing.assert_allclose(geometry.quat_to_mat(q), Rotation.from_euler("z", yaw).as_matrix(), atol=1e-12)
        assert geometry.yaw_of(q) == pytest.approx(yaw)
    # the heading of a tilted body: its x axis projected on the xy plane
    r = Rotation.from_euler("zyx", [0.8, 0.3, -0.4])
    x, y, z, w = r.as_quat()
    heading = np.arctan2(r.as_matrix()[1, 0], r.as_matrix()[0, 0])
    assert geometry.yaw_of(np.array([w, x, y, z])) == pytest.approx(heading)


def test_rotation_angle_and_axis_angle_match_scipy():
    r0, r1 = Rotation.random(2, random_state=2)
    assert geometry.rotation_angle(r0.as_matrix(), r1.as_matrix()) == pytest.approx((r0.inv() * r1).magnitude())
    axis, angle = np.array([1.0, 2.0, -2.0]) / 3.0, 1.1
    np.testing.assert_allclose(geometry.axis_angle_rotation(axis, angle),
                               Rotation.from_rotvec(angle * axis).as_matrix(), atol=1e-12)


def test_slerp_matches_scipy_and_stays_a_rotation():
    rots = Rotation.from_euler("zyx", [[0.2, 0.0, 0.0], [1.3, -0.4, 0.5]])
    r0, r1 = rots.as_matrix()
    ref = Slerp([0.0, 1.0], rots)
    for s in (0.0, 0.37, 1.0):
        np.testing.assert_allclose(geometry.slerp(r0, r1, s), ref(s).as_matrix(), atol=1e-12)
    rm = np.asarray(geometry.slerp(jnp.asarray(r0, jnp.float32), jnp.asarray(r1, jnp.float32), 0.37))
    np.testing.assert_allclose(rm @ rm.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(geometry.slerp(r0, r0, 0.5), r0, atol=1e-12)  # no rotation: any axis
