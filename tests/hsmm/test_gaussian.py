"""hsmm.gaussian against closed forms (scipy), Monte Carlo estimates and sampling."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from hsmm import gaussian
from lfd_common.geometry import rotation_2d


def _spd(rng, d, scale=1.0):
    m = rng.normal(size=(d, d))
    return scale * (m @ m.T / d + 0.3 * np.eye(d))


def test_log_pdf_matches_scipy(x64):
    rng = np.random.default_rng(0)
    for d in (1, 3):
        mu, cov = rng.normal(size=d), _spd(rng, d)
        x = rng.normal(size=(5, d))
        ref = stats.multivariate_normal(mu, cov).logpdf(x)
        got = jax.vmap(lambda xi: gaussian.log_pdf(xi, jnp.asarray(mu), jnp.asarray(cov)))(jnp.asarray(x))
        np.testing.assert_allclose(got, ref, rtol=1e-10)
        many = gaussian.log_pdf_many(jnp.asarray(x), jnp.asarray(mu)[None], jnp.asarray(cov)[None])
        np.testing.assert_allclose(many[:, 0], ref, rtol=1e-10)


def test_log_pdf_float32_close_to_scipy():
    rng = np.random.default_rng(1)
    mu, cov = rng.normal(size=3), _spd(rng, 3)
    x = rng.normal(size=3)
    got = gaussian.log_pdf(jnp.asarray(x, jnp.float32), jnp.asarray(mu, jnp.float32), jnp.asarray(cov, jnp.float32))
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, stats.multivariate_normal(mu, cov).logpdf(x), rtol=1e-5)


def test_kl_closed_form_and_monte_carlo(x64):
    rng = np.random.default_rng(2)
    d = 3
    m0, c0, m1, c1 = rng.normal(size=d), _spd(rng, d), rng.normal(size=d), _spd(rng, d, 2.0)
    k = float(gaussian.kl(*map(jnp.asarray, (m0, c0, m1, c1))))
    # Monte Carlo: E_{x ~ N0}[log N0(x) - log N1(x)]
    x = rng.multivariate_normal(m0, c0, size=400_000)
    mc = stats.multivariate_normal(m0, c0).logpdf(x) - stats.multivariate_normal(m1, c1).logpdf(x)
    se = mc.std() / np.sqrt(len(mc))
    assert abs(k - mc.mean()) < 4 * se + 1e-3, (k, mc.mean(), se)
    assert abs(float(gaussian.kl(jnp.asarray(m0), jnp.asarray(c0), jnp.asarray(m0), jnp.asarray(c0)))) < 1e-10
    assert k > 0


def test_product_closed_form_1d_and_density_ratio(x64):
    # 1-D closed form: precision-weighted mean, harmonic variance
    g = gaussian.product(jnp.array([[1.0], [3.0]]), jnp.array([[[1.0]], [[4.0]]]))
    np.testing.assert_allclose(g.cov[0, 0], 1.0 / (1.0 + 0.25))
    np.testing.assert_allclose(g.mean[0], (1.0 * 1.0 + 3.0 * 0.25) / 1.25)
    # d-D: log prod_p N_p(x) - log N(x | mu, Sigma) is the same constant for every x
    rng = np.random.default_rng(3)
    d, P = 3, 3
    means = rng.normal(size=(P, d))
    covs = np.stack([_spd(rng, d) for _ in range(P)])
    g = gaussian.product(jnp.asarray(means), jnp.asarray(covs))
    x = rng.normal(size=(20, d))
    lhs = sum(stats.multivariate_normal(means[p], covs[p]).logpdf(x) for p in range(P))
    rhs = stats.multivariate_normal(np.asarray(g.mean), np.asarray(g.cov)).logpdf(x)
    diff = lhs - rhs
    np.testing.assert_allclose(diff, diff[0], atol=1e-9)


def test_product_against_importance_sampling(x64):
    rng = np.random.default_rng(4)
    d = 2
    m1, c1, m2, c2 = rng.normal(size=d), _spd(rng, d), rng.normal(size=d), _spd(rng, d)
    g = gaussian.product(jnp.asarray(np.stack([m1, m2])), jnp.asarray(np.stack([c1, c2])))
    x = rng.multivariate_normal(m1, c1, size=400_000)
    w = stats.multivariate_normal(m2, c2).pdf(x)
    w /= w.sum()
    mean = w @ x
    cov = (x - mean).T @ ((x - mean) * w[:, None])
    np.testing.assert_allclose(g.mean, mean, atol=0.02)
    np.testing.assert_allclose(g.cov, cov, atol=0.02)


def test_frame_maps_general_invertible_A(x64):
    rng = np.random.default_rng(5)
    d = 3
    A = np.array([[2.0, 0.7, 0.0], [0.0, 0.5, -0.3], [0.1, 0.0, 1.5]])  # shear + scale, not orthonormal
    b = rng.normal(size=d)
    x = rng.normal(size=(4, d))
    loc = gaussian.to_frame(jnp.asarray(x), jnp.asarray(A), jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(loc) @ A.T + b, x, atol=1e-12)  # A x_local + b = x
    np.testing.assert_allclose(loc, np.linalg.solve(A, (x - b).T).T, atol=1e-12)
    # frame-local Gaussian to world vs sampling
    mu, cov = rng.normal(size=d), _spd(rng, d)
    w = gaussian.from_frame(jnp.asarray(mu), jnp.asarray(cov), jnp.asarray(A), jnp.asarray(b))
    s = rng.multivariate_normal(mu, cov, size=300_000) @ A.T + b
    np.testing.assert_allclose(w.mean, s.mean(0), atol=0.02)
    np.testing.assert_allclose(w.cov, np.cov(s.T), atol=0.03)
    # product_in_world == product of mapped Gaussians; for one frame it is the map itself
    fr = gaussian.Frames(jnp.asarray(A)[None], jnp.asarray(b)[None])
    one = gaussian.product_in_world(jnp.asarray(mu)[None], jnp.asarray(cov)[None], fr)
    np.testing.assert_allclose(one.mean, w.mean, atol=1e-10)
    np.testing.assert_allclose(one.cov, w.cov, atol=1e-10)


def test_make_frames_keeps_gripper():
    fr = gaussian.make_frames(rotation_2d(jnp.array([0.0, 0.5])), jnp.array([[0.0, 0.0], [1.0, 2.0]]), n_extra=1)
    assert fr.A.shape == (2, 3, 3) and fr.b.shape == (2, 3)
    x = jnp.array([[1.0, 2.0, 0.7]])
    loc = gaussian.all_frames_local(x, fr)
    assert loc.shape == (1, 2, 3)
    np.testing.assert_allclose(loc[0, :, 2], 0.7, rtol=1e-6)  # gripper coordinate unchanged in every frame
    R = np.asarray(rotation_2d(0.5))
    np.testing.assert_allclose(loc[0, 1, :2], R.T @ (np.array([1.0, 2.0]) - [1.0, 2.0]), atol=1e-6)


def test_check_frames_rejects_singular_and_nan():
    A = np.stack([np.eye(2), np.array([[1.0, 2.0], [2.0, 4.0]])])
    with pytest.raises(ValueError, match=r"frames.A.*singular"):
        gaussian.check_frames("frames", gaussian.Frames(A, np.zeros((2, 2))))
    with pytest.raises(ValueError, match="frames.b"):
        gaussian.check_frames("frames", gaussian.Frames(np.stack([np.eye(2)] * 2), np.array([[0.0, np.nan], [0, 0]])))
    with pytest.raises(ValueError, match="frames.b"):
        gaussian.check_frames("frames", gaussian.Frames(np.stack([np.eye(2)] * 2), np.zeros((2, 3))))
    gaussian.check_frames("frames", gaussian.Frames(np.stack([np.eye(2), [[2.0, 1.0], [0.0, 0.1]]]), np.zeros((2, 2))))
