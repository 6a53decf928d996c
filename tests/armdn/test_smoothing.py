"""Trajectory optimiser against scipy.optimize on the same objective."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize, sparse

from armdn.smoothing import objective, smooth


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


# Two-sided limits against scipy's bounded least squares -------------------------------------

def _lsq_ref(qt, gamma, lo, hi, q_start=None, literal=False):
    """The bounded optimum [T, n] by scipy.optimize.lsq_linear on V written as ||M z - c||^2,
    joint by joint, in float64: 'bvls' (an exact active-set method) for short skeletons, 'trf'
    on the sparse M with tight tolerances for long ones, where bvls's dense solves are slow."""
    T, n = qt.shape
    w = np.ones(T)
    if literal:
        w[-1] = 0.0
    D = np.eye(T, k=1)[:-1] - np.eye(T)[:-1]
    M = np.vstack([np.diag(np.sqrt(w)), np.sqrt(gamma) * D])
    out = np.empty((T, n))
    for j in range(n):
        c = np.concatenate([np.sqrt(w) * qt[:, j], np.zeros(T - 1)])
        Mj = M
        if q_start is not None:
            c, Mj = c - M[:, 0] * q_start[j], M[:, 1:]
        if Mj.shape[1] == 0 or lo[j] == hi[j]:  # nothing free (lsq_linear needs lo < hi)
            out[:, j] = q_start[j] if q_start is not None else lo[j]
            continue
        if T <= 100:
            res = optimize.lsq_linear(Mj, c, bounds=(lo[j], hi[j]), method="bvls", tol=1e-14)
        else:
            res = optimize.lsq_linear(sparse.csr_array(Mj), c, bounds=(lo[j], hi[j]), method="trf", tol=1e-14,
                                      lsmr_tol=1e-14, max_iter=2000)
            assert res.status > 0, res.message
        out[:, j] = res.x if q_start is None else np.concatenate([[q_start[j]], res.x])
    return out


def _objective_joints(q, qt, gamma):
    """V per joint [n] in numpy float64."""
    return np.sum((q - qt) ** 2, axis=0) + gamma * np.sum(np.diff(q, axis=0) ** 2, axis=0)


_QUANTILES = [(0.25, 0.75), (0.4, 0.6), (0.45, 0.55), (0.1, 0.9), (0.05, 0.4), (0.6, 0.95), (0.5, 0.5)]


def _random_cases(rng, B, T, n, pinned):
    """B skeletons [B, T, n] with gamma [B] log-uniform in [1e-3, 1e3], limits [B, n] at random
    quantile pairs of each joint's skeleton (so active at the ends and in the middle) and
    q_start [B, n] inside them."""
    qt = np.cumsum(rng.normal(0, 1, (B, T, n)), axis=1) * rng.uniform(0.1, 3.0, (B, 1, n)) + rng.normal(0, 2, (B, 1, n))
    gamma = 10.0 ** rng.uniform(-3, 3, B)
    pick = rng.integers(0, len(_QUANTILES), (B, n))
    qlo = np.array(_QUANTILES)[pick, 0]
    qhi = np.array(_QUANTILES)[pick, 1]
    srt = np.sort(qt, axis=1)
    lo = np.take_along_axis(srt, np.floor(qlo * (T - 1)).astype(int)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(srt, np.ceil(qhi * (T - 1)).astype(int)[:, None], axis=1)[:, 0]
    q_start = np.clip(qt[:, 0] + rng.normal(0, 0.5, (B, n)), lo, hi) if pinned else None
    return qt, gamma, lo, hi, q_start


def _batched_smooth(qt, gamma, lo, hi, q_start, **kw):
    """smooth(..., return_info=True) of every case, in one jit of a vmap."""
    if q_start is None:
        f = jax.jit(jax.vmap(lambda x, g, a, b: smooth(x, g, lower=a, upper=b, return_info=True, **kw)))
        return f(jnp.asarray(qt), jnp.asarray(gamma), jnp.asarray(lo), jnp.asarray(hi))
    f = jax.jit(jax.vmap(lambda x, g, a, b, s: smooth(x, g, q_start=s, lower=a, upper=b, return_info=True, **kw)))
    return f(jnp.asarray(qt), jnp.asarray(gamma), jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(q_start))


# (T, n, cases), each with and without q_start: 300 cases; few long ones, where scipy is slow
_GROUPS = [(2, 3, 30), (6, 7, 40), (20, 1, 40), (60, 4, 30), (200, 1, 10)]


def _check_against_lsq(q, info, qt, gamma, lo, hi, q_start, rtol, tag):
    q = np.asarray(q, np.float64)
    for i in range(len(qt)):
        case = f"{tag} case {i} gamma={gamma[i]:.3g}"
        assert np.all(q[i] >= lo[i]) and np.all(q[i] <= hi[i]), case
        if q_start is not None:
            np.testing.assert_array_equal(q[i, 0], q_start[i], err_msg=case)
        ref = _lsq_ref(qt[i].astype(np.float64), gamma[i], lo[i], hi[i], None if q_start is None else q_start[i])
        v = _objective_joints(q[i], qt[i], gamma[i])
        v_ref = _objective_joints(ref, qt[i], gamma[i])
        assert np.all(np.abs(v - v_ref) <= rtol * v_ref + 1e-12), (case, v / v_ref - 1)
        assert np.all(np.asarray(info.converged[i])), (case, info.residual[i], info.iterations[i])


def test_two_sided_limits_match_lsq_linear(x64):
    rng = np.random.default_rng(7)
    total = 0
    for T, n, B in _GROUPS:
        for pinned in (False, True):
            qt, gamma, lo, hi, q_start = _random_cases(rng, B, T, n, pinned)
            q, info = _batched_smooth(qt, gamma, lo, hi, q_start)
            assert q.dtype == jnp.float64 and info.converged.shape == (B, n)
            _check_against_lsq(q, info, qt, gamma, lo, hi, q_start, 1e-6, f"T={T} n={n} pinned={pinned}")
            total += B
    assert total == 300


def test_two_sided_limits_float32():
    rng = np.random.default_rng(8)
    qt, gamma, lo, hi, q_start = (x.astype(np.float32) for x in _random_cases(rng, 20, 50, 3, True))
    q, info = _batched_smooth(qt, gamma, lo, hi, q_start)
    assert q.dtype == jnp.float32
    _check_against_lsq(q, info, qt, gamma.astype(np.float64), lo, hi, q_start, 1e-4, "float32")


def test_literal_and_one_sided_limits(x64):
    rng = np.random.default_rng(9)
    qt, gamma, lo, hi, _ = _random_cases(rng, 1, 30, 3, False)
    qt, gamma, lo, hi = qt[0], float(gamma[0]) + 1.0, lo[0], hi[0]
    lo[1], hi[2] = -np.inf, np.inf  # joint 1 has only an upper limit, joint 2 only a lower one
    q, info = smooth(jnp.asarray(qt), gamma, lower=jnp.asarray(lo), upper=jnp.asarray(hi), literal=True,
                     return_info=True)
    q = np.asarray(q)
    assert np.all(info.converged) and np.all(q >= lo) and np.all(q <= hi)
    ref = _lsq_ref(qt, gamma, lo, hi, literal=True)
    np.testing.assert_allclose(_objective_np(q, qt, gamma, True), _objective_np(ref, qt, gamma, True), rtol=1e-9)
    # only a lower limit: upper=None
    q1, info1 = smooth(jnp.asarray(qt), gamma, lower=jnp.asarray(lo), return_info=True)
    ref1 = _lsq_ref(qt, gamma, lo, np.full(3, np.inf))
    assert np.all(info1.converged)
    np.testing.assert_allclose(_objective_joints(np.asarray(q1), qt, gamma), _objective_joints(ref1, qt, gamma),
                               rtol=1e-9)


def test_info_without_limits():
    q, info = smooth(jnp.asarray(_qt(), jnp.float32), 3.0, q_start=jnp.zeros(3), return_info=True)
    assert info.converged.shape == (3,) and bool(np.all(info.converged))
    np.testing.assert_array_equal(np.asarray(info.iterations), 1)


def test_too_few_iterations_is_reported(x64):
    rng = np.random.default_rng(1)
    qt = np.cumsum(rng.normal(0, 1, (200, 1)), axis=0)
    lo, hi = np.quantile(qt, 0.45, axis=0), np.quantile(qt, 0.55, axis=0)
    kw = dict(lower=jnp.asarray(lo), upper=jnp.asarray(hi), return_info=True)
    q, info = smooth(jnp.asarray(qt), 300.0, **kw)
    assert bool(info.converged[0]) and int(info.iterations[0]) > 3
    assert float(info.residual[0]) <= 64 * np.finfo(np.float64).eps
    q2, info2 = smooth(jnp.asarray(qt), 300.0, max_iter=3, **kw)
    assert not bool(info2.converged[0]) and int(info2.iterations[0]) == 3
    assert float(info2.residual[0]) > 1e-6
    q2 = np.asarray(q2)  # the last iterate: feasible, but worse than the optimum
    assert np.all(q2 >= lo) and np.all(q2 <= hi)
    assert _objective_np(q2, qt, 300.0, False) > _objective_np(np.asarray(q), qt, 300.0, False) * (1 + 1e-6)
    # a looser tol stops earlier
    _, info3 = smooth(jnp.asarray(qt), 300.0, tol=1e-2, **kw)
    assert bool(info3.converged[0]) and int(info3.iterations[0]) < int(info.iterations[0])


@pytest.mark.parametrize("kw, match", [
    (dict(lower=np.array([np.nan, 0.0]), upper=np.ones(2)), "lower: expected numbers or -inf"),
    (dict(lower=-np.ones(2), upper=np.array([1.0, np.nan])), "upper: expected numbers or inf"),
    (dict(lower=np.array([np.nan, 0.0])), "lower: expected numbers"),
    (dict(lower=np.array([np.inf, 0.0])), "lower: expected numbers"),
    (dict(upper=np.array([0.0, -np.inf])), "upper: expected numbers"),
    (dict(lower=np.array([0.0, 1.0]), upper=np.array([1.0, 0.5])), "lower: expected lower <= upper"),
    (dict(q_start=np.array([0.0, 2.0]), lower=-np.ones(2), upper=np.ones(2)), "q_start: expected q_start within"),
    (dict(q_start=np.array([-2.0, 0.0]), lower=-np.ones(2)), "q_start: expected q_start within"),
    (dict(q_start=np.array([0.0, 2.0]), upper=np.ones(2)), "q_start: expected q_start within"),
    (dict(q_start=np.array([0.0, np.nan])), "q_start: expected finite"),
    (dict(tol=0.0), "tol: expected a finite number > 0"),
    (dict(max_iter=0), "max_iter: expected an integer"),
])
def test_bad_limits_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        smooth(jnp.zeros((5, 2)), 1.0, **{k: v if k in ("tol", "max_iter") else jnp.asarray(v, jnp.float32)
                                          for k, v in kw.items()})


def test_bad_skeleton_and_gamma_raise():
    with pytest.raises(ValueError, match="q_tilde: expected finite"):
        smooth(jnp.zeros((5, 2)).at[3, 1].set(jnp.inf), 1.0)
    for g in (-1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="gamma"):
            smooth(jnp.zeros((5, 2)), g, lower=-jnp.ones(2), upper=jnp.ones(2))
