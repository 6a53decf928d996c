"""Mixture head: densities vs scipy, sample moments, extreme-input gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from armdn import mdn


def _random_mixture(rng, batch, M, D, diagonal):
    logits = rng.normal(size=batch + (M,))
    means = rng.normal(size=batch + (M, D)) * 2
    ls = rng.normal(size=batch + ((M, D) if diagonal else (M,))) * 0.5
    return mdn.Mixture(logits, means, ls)


def _scipy_logpdf(mix, x):
    """log sum_i alpha_i N(x; mu_i, diag sigma_i^2) with scipy.stats, one point."""
    alpha = np.exp(mix.logits - np.logaddexp.reduce(mix.logits))
    M, D = mix.means.shape
    p = 0.0
    for i in range(M):
        sig = np.exp(mix.log_scales[i]) * np.ones(D)
        p += alpha[i] * stats.multivariate_normal(mix.means[i], np.diag(sig ** 2)).pdf(x)
    return np.log(p)


@pytest.mark.parametrize("diagonal", [False, True])
def test_log_prob_matches_scipy(x64, diagonal):
    rng = np.random.default_rng(0)
    mix = _random_mixture(rng, (4,), 3, 5, diagonal)
    x = rng.normal(size=(4, 5))
    got = np.asarray(mdn.log_prob(mdn.Mixture(*map(jnp.asarray, mix)), jnp.asarray(x)))
    want = [_scipy_logpdf(mdn.Mixture(*(a[b] for a in mix)), x[b]) for b in range(4)]
    np.testing.assert_allclose(got, want, rtol=1e-10)


@pytest.mark.parametrize("diagonal", [False, True])
def test_sample_moments(diagonal):
    rng = np.random.default_rng(1)
    M, D = 3, 2
    mix = mdn.Mixture(*(jnp.asarray(a, jnp.float32) for a in _random_mixture(rng, (), M, D, diagonal)))
    n = 200_000
    xs = np.asarray(jax.vmap(lambda k: mdn.sample(k, mix))(jax.random.split(jax.random.key(0), n)))
    alpha = np.asarray(mdn.weights(mix))
    mu = np.asarray(mix.means)
    var = np.exp(2 * np.asarray(mix.log_scales))
    var = var if diagonal else np.repeat(var[:, None], D, 1)
    m = alpha @ mu
    cov = sum(alpha[i] * (np.diag(var[i]) + np.outer(mu[i], mu[i])) for i in range(M)) - np.outer(m, m)
    np.testing.assert_allclose(np.asarray(mdn.mean(mix)), m, rtol=1e-5, atol=1e-6)
    se = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(xs.mean(0) - m) < 5 * se)
    np.testing.assert_allclose(np.cov(xs.T), cov, rtol=0.03, atol=0.03)


def test_mode_is_most_probable_component_and_zero_temperature():
    mix = mdn.Mixture(jnp.array([0.1, 2.0, -1.0]), jnp.arange(6.0).reshape(3, 2), jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(mdn.mode(mix)), [2.0, 3.0])
    np.testing.assert_array_equal(np.asarray(mdn.sample(jax.random.key(0), mix, temperature=0.0)), [2.0, 3.0])
    # small temperature concentrates on the mode
    xs = jax.vmap(lambda k: mdn.sample(k, mix, temperature=1e-4))(jax.random.split(jax.random.key(1), 100))
    np.testing.assert_allclose(np.asarray(xs), np.broadcast_to([2.0, 3.0], (100, 2)), atol=0.1)


_X = jnp.array([1.0, -2.0, 3e3])


@jax.jit
def _raw_value_and_grad(logits, means, raw_scales):
    f = lambda *a: mdn.log_prob(mdn.from_raw(*a, min_scale=1e-3), _X)  # noqa: E731
    return jax.value_and_grad(f, argnums=(0, 1, 2))(logits, means, raw_scales)


@jax.jit
def _direct_grad(logits, means, log_scales):
    return jax.grad(lambda l: mdn.log_prob(mdn.Mixture(logits, means, l), _X))(log_scales)


@pytest.mark.parametrize("diagonal", [False, True])
@pytest.mark.parametrize("raw", [-1e4, -30.0, 0.0, 30.0, 1e4])
def test_gradients_finite_for_extreme_scales(diagonal, raw):
    M, D = 4, 3
    shape = (M, D) if diagonal else (M,)
    args = (jnp.array([1e4, -1e4, 0.0, 3.0]), jnp.ones((M, D)), jnp.full(shape, raw))
    val, grads = _raw_value_and_grad(*args)
    assert np.isfinite(float(val))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    # direct extreme log-scales too (beyond the clip range)
    for ls in (-200.0, 200.0):
        g = _direct_grad(args[0], args[1], jnp.full(shape, ls))
        assert np.all(np.isfinite(np.asarray(g)))


def test_min_scale_bounds_sigma():
    mix = mdn.from_raw(jnp.zeros(2), jnp.zeros((2, 1)), jnp.array([-1e4, 5.0]), min_scale=0.01)
    s = np.exp(np.asarray(mix.log_scales))
    assert s[0] >= 0.01 * (1 - 1e-6) and s[1] > 5.0
