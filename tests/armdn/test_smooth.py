"""Trajectory optimiser against scipy.optimize on the same objective."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

from armdn.smooth import objective, smooth


def _objective_np(q, qt, gamma, literal):
    w = np.ones(len(qt))
    if literal:
        w[-1] = 0.0
    return np.sum(w[:, None] * (q - qt) ** 2) + gamma * np.sum((q[1:] - q[:-1]) ** 2)


def _scipy_min(qt, gamma, literal=False, q_start=None, lower=None, upper=None):
    T, n = qt.shape

    def unpack(z):
        q = z.reshape(T, n) if q_start is None else np.concatenate([q_start[None], z.reshape(T - 1, n)])
        return q

    def f(z):
        return _objective_np(unpack(z), qt, gamma, literal)

    def g(z):
        q = unpack(z)
        w = np.ones(T)
        if literal:
            w[-1] = 0.0
        gr = 2 * w[:, None] * (q - qt)
        dq = q[1:] - q[:-1]
        gr[1:] += 2 * gamma * dq
        gr[:-1] -= 2 * gamma * dq
        return (gr if q_start is None else gr[1:]).ravel()

    z0 = (qt if q_start is None else qt[1:]).ravel().copy()
    bounds = None
    if lower is not None:
        m = T if q_start is None else T - 1
        bounds = list(zip(np.tile(lower, m), np.tile(upper, m)))
        z0 = np.clip(z0, np.tile(lower, m), np.tile(upper, m))
    res = optimize.minimize(f, z0, jac=g, method="L-BFGS-B", bounds=bounds,
                            options=dict(maxiter=20000, ftol=1e-15, gtol=1e-12))
    return unpack(res.x)


def _qt(T=30, n=3, seed=0):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.3, (T, n)), axis=0)


@pytest.mark.parametrize("gamma", [0.5, 5.0])
@pytest.mark.parametrize("literal", [False, True])
def test_matches_scipy(x64, gamma, literal):
    qt = _qt()
    q = np.asarray(smooth(jnp.asarray(qt), gamma, literal=literal))
    ref = _scipy_min(qt, gamma, literal)
    np.testing.assert_allclose(q, ref, atol=1e-6)
    assert _objective_np(q, qt, gamma, literal) <= _objective_np(ref, qt, gamma, literal) + 1e-10
    if literal:  # no data term on the last point: it equals its predecessor
        np.testing.assert_allclose(q[-1], q[-2], atol=1e-10)


def test_pinned_start_matches_scipy(x64):
    qt = _qt(seed=1)
    q_start = qt[0] + 0.7
    q = np.asarray(smooth(jnp.asarray(qt), 2.0, q_start=jnp.asarray(q_start)))
    np.testing.assert_array_equal(q[0], q_start)
    np.testing.assert_allclose(q, _scipy_min(qt, 2.0, q_start=q_start), atol=1e-6)


@pytest.mark.parametrize("pin", [False, True])
def test_joint_limits_match_bound_constrained_scipy(x64, pin):
    qt = _qt(T=40, seed=2) * 2
    lo = np.array([-1.0, -0.5, -2.0])
    hi = np.array([1.0, 0.5, 0.3])
    q_start = np.clip(qt[0], lo, hi) if pin else None
    kw = dict(lower=jnp.asarray(lo), upper=jnp.asarray(hi))
    if pin:
        kw["q_start"] = jnp.asarray(q_start)
    q = np.asarray(smooth(jnp.asarray(qt), 3.0, **kw))
    assert np.all(q >= lo - 1e-12) and np.all(q <= hi + 1e-12)
    ref = _scipy_min(qt, 3.0, q_start=q_start, lower=lo, upper=hi)
    np.testing.assert_allclose(q, ref, atol=1e-5)
    # the limits are active somewhere, and clipping the unconstrained optimum is worse
    unc = np.asarray(smooth(jnp.asarray(qt), 3.0, q_start=None if not pin else jnp.asarray(q_start)))
    assert np.any(unc > hi) or np.any(unc < lo)
    assert _objective_np(q, qt, 3.0, False) < _objective_np(np.clip(unc, lo, hi), qt, 3.0, False)


def test_gamma_zero_returns_skeleton_and_literal_is_singular():
    qt = jnp.asarray(_qt(), jnp.float32)
    np.testing.assert_array_equal(np.asarray(smooth(qt, 0.0)), np.asarray(qt))
    with pytest.raises(ValueError, match="singular"):
        smooth(qt, 0.0, literal=True)


def test_vmap_float32_and_objective():
    qts = jnp.asarray(np.stack([_qt(seed=s) for s in range(4)]), jnp.float32)
    qs = jax.jit(jax.vmap(lambda x: smooth(x, 1.0)))(qts)
    assert qs.dtype == jnp.float32
    for i in range(4):
        np.testing.assert_allclose(np.asarray(qs[i]), np.asarray(smooth(qts[i], 1.0)), rtol=1e-5, atol=1e-5)
        # gradient of V vanishes at the optimum
        g = jax.grad(lambda q: objective(q, qts[i], 1.0))(qs[i])
        assert float(jnp.max(jnp.abs(g))) < 1e-3
    # batched limits and start points under vmap: each row as its own solve
    lo, hi = -jnp.ones((4, 3)), jnp.ones((4, 3)) * jnp.arange(1, 5)[:, None] * 0.5
    qb = jax.vmap(lambda x, a, b: smooth(x, 1.0, q_start=jnp.clip(x[0], a, b), lower=a, upper=b))(qts, lo, hi)
    np.testing.assert_allclose(np.asarray(qb[2]), np.asarray(smooth(qts[2], 1.0, q_start=jnp.clip(qts[2, 0], lo[2], hi[2]),
                                                                    lower=lo[2], upper=hi[2])), rtol=1e-5, atol=1e-5)
    assert bool(jnp.all((qb >= lo[:, None] - 1e-6) & (qb <= hi[:, None] + 1e-6)))
    # smoothing lowers the roughness
    assert float(jnp.sum(jnp.diff(qs, axis=1) ** 2)) < float(jnp.sum(jnp.diff(qts, axis=1) ** 2))


def test_bad_input():
    with pytest.raises(ValueError, match="q_tilde"):
        smooth(jnp.zeros(5), 1.0)
    with pytest.raises(ValueError, match="gamma"):
        smooth(jnp.zeros((5, 2)), -1.0)
    with pytest.raises(ValueError, match="q_start"):
        smooth(jnp.zeros((5, 2)), 1.0, q_start=jnp.zeros(3))
    with pytest.raises(ValueError, match="lower"):
        smooth(jnp.zeros((5, 2)), 1.0, lower=jnp.ones(2), upper=jnp.zeros(2))
    with pytest.raises(ValueError, match="q_tilde"):
        smooth(jnp.full((5, 2), jnp.nan), 1.0)
