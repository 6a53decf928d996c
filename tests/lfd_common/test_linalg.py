"""lfd_common.linalg against numpy / scipy, and the property it exists for: no custom call."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from lfd_common import linalg

SIZES = (1, 2, 3, 5, 7, 11, 12, 14)  # 14 > MAX_UNROLLED: the jnp.linalg path


def _spd(rng, batch, n):
    m = rng.normal(size=batch + (n, n))
    return m @ np.swapaxes(m, -1, -2) + n * np.eye(n)


@pytest.mark.parametrize("n", SIZES)
def test_cholesky_matches_numpy(n):
    rng = np.random.default_rng(n)
    a = _spd(rng, (4, 3), n)
    got = np.asarray(jax.jit(linalg.cholesky)(jnp.asarray(a, jnp.float64 if jax.config.x64_enabled else jnp.float32)))
    want = np.linalg.cholesky(a)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5 * np.abs(want).max())
    assert np.all(np.triu(got, 1) == 0)


def test_cholesky_symmetrises_and_marks_indefinite():
    rng = np.random.default_rng(0)
    a = _spd(rng, (), 4)
    skew = np.triu(rng.normal(size=(4, 4)), 1)
    np.testing.assert_allclose(linalg.cholesky(jnp.asarray(a + skew - skew.T, jnp.float32)),
                               np.linalg.cholesky(a), rtol=1e-5, atol=1e-5)
    indefinite = np.diag([1.0, -1.0, 2.0])
    assert np.isnan(np.asarray(linalg.cholesky(jnp.asarray(indefinite, jnp.float32)))[1:, 1:]).any()


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("lower,trans", [(True, False), (True, True), (False, False), (False, True)])
def test_solve_triangular_matches_scipy(n, lower, trans):
    rng = np.random.default_rng(10 * n + 2 * lower + trans)
    t = rng.normal(size=(5, n, n)) + 3 * np.eye(n)
    t = np.tril(t) if lower else np.triu(t)
    bv = rng.normal(size=(5, n))
    bm = rng.normal(size=(5, n, 3))
    for b in (bv, bm):
        got = np.asarray(linalg.solve_triangular(jnp.asarray(t, jnp.float32), jnp.asarray(b, jnp.float32),
                                                 lower=lower, trans=trans))
        want = np.stack([scipy.linalg.solve_triangular(t[i], b[i], lower=lower, trans=1 if trans else 0)
                         for i in range(5)])
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


@pytest.mark.parametrize("n", SIZES)
def test_cho_solve_spd_solve_and_inverse(n):
    rng = np.random.default_rng(100 + n)
    a = _spd(rng, (6,), n)
    b = rng.normal(size=(6, n, 2))
    l = np.linalg.cholesky(a)
    want = np.stack([scipy.linalg.cho_solve((l[i], True), b[i]) for i in range(6)])
    a32, b32 = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    np.testing.assert_allclose(linalg.cho_solve(jnp.asarray(l, jnp.float32), b32), want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(linalg.spd_solve(a32, b32), want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(linalg.spd_inverse(a32), np.linalg.inv(a), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("n", SIZES)
def test_solve_matches_numpy_with_pivoting(n):
    rng = np.random.default_rng(200 + n)
    a = rng.normal(size=(8, n, n))
    a[0] = np.eye(n)[rng.permutation(n)]  # a permutation: every elimination step must pivot (zero diagonal)
    if n > 1:
        a[1, 0, 0] = 0.0  # a zero leading entry in a general matrix
    b = rng.normal(size=(8, n))
    got = np.asarray(linalg.solve(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    want = np.linalg.solve(a, b[..., None])[..., 0]
    cond = np.linalg.cond(a)
    for i in range(8):
        np.testing.assert_allclose(got[i], want[i], rtol=0, atol=1e-5 * cond[i] * max(1.0, np.abs(want[i]).max()))


def test_solve_broadcasts_a_over_the_right_hand_sides():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 4)) + 4 * np.eye(4)
    b = rng.normal(size=(7, 4, 2))
    np.testing.assert_allclose(linalg.solve(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)),
                               np.linalg.solve(a, b), rtol=1e-4, atol=1e-5)


def test_gradients_match_jnp_linalg():
    rng = np.random.default_rng(4)
    a = jnp.asarray(_spd(rng, (), 5), jnp.float32)
    b = jnp.asarray(rng.normal(size=(5,)), jnp.float32)
    ours = jax.grad(lambda a, b: jnp.sum(linalg.spd_solve(a, b) ** 2), argnums=(0, 1))(a, b)
    # spd_solve reads the symmetrised a, so its gradient in a is the symmetrised one
    ref = jax.grad(lambda a, b: jnp.sum(jnp.linalg.solve(0.5 * (a + a.T), b) ** 2), argnums=(0, 1))(a, b)
    for g, r in zip(ours, ref):
        np.testing.assert_allclose(g, r, rtol=1e-3, atol=1e-5)


def test_no_custom_call_up_to_max_unrolled():
    """The point of the module: a batched program of these solves holds no LAPACK custom call."""
    n = linalg.MAX_UNROLLED
    a = jnp.asarray(_spd(np.random.default_rng(5), (250,), n), jnp.float32)

    def program(a):
        l = linalg.cholesky(a)
        return linalg.cho_solve(l, a[..., 0]) + linalg.solve(a, a[..., 1]) + linalg.spd_inverse(a)[..., 2]

    hlo = jax.jit(program).lower(a).as_text()
    assert "custom_call" not in hlo
    assert "custom_call" in jax.jit(jnp.linalg.cholesky).lower(a).as_text()  # what the module avoids
