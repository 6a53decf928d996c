"""hsmm.tpgmm: EM recovers a known model, monotone likelihood, generalisation to new frames, bad input."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from hsmm import gaussian, tpgmm


def _random_frames(rng, n, P, d):
    A = rng.normal(size=(n, P, d, d)) * 0.4 + np.eye(d) * rng.uniform(0.6, 1.5, size=(n, P, 1, 1))
    b = rng.normal(size=(n, P, d)) * 2.0
    return gaussian.Frames(A, b)


def _best_perm(est, true):
    K = len(true)
    return min(itertools.permutations(range(K)), key=lambda p: np.sum((est[list(p)] - true) ** 2))


def test_em_recovers_known_gmm_in_a_moving_frame(x64):
    """P = 1: points xi = A_n x + b_n with x from a known GMM and general (non-orthonormal) A_n per demo."""
    rng = np.random.default_rng(0)
    K, d, N, T = 3, 2, 40, 60
    means = np.array([[0.0, 0.0], [3.0, 0.5], [0.5, 3.0]])
    covs = np.stack([np.diag([0.2, 0.05]), np.array([[0.1, 0.05], [0.05, 0.2]]), np.diag([0.05, 0.05])])
    weights = np.array([0.5, 0.3, 0.2])
    frames = _random_frames(rng, N, 1, d)
    lengths = rng.integers(30, T + 1, size=N)
    demos = np.full((N, T, d), np.nan)  # padding is NaN: must be ignored
    for n in range(N):
        k = rng.choice(K, size=lengths[n], p=weights)
        x = np.stack([rng.multivariate_normal(means[j], covs[j]) for j in k])
        demos[n, :lengths[n]] = x @ frames.A[n, 0].T + frames.b[n, 0]
    for init in ("kmeans", "kbins"):
        fit = tpgmm.fit(demos, lengths, frames, K, n_iter=60, init=init, reg=1e-8, key=jax.random.key(1))
        ll = np.asarray(fit.log_likelihood)
        assert np.all(np.diff(ll) >= -1e-8 * abs(ll[-1])), f"{init}: EM log-likelihood decreased"
        if init == "kbins":
            continue  # time bins mean nothing for i.i.d. points; only monotonicity is required
        est = np.asarray(fit.params.means[:, 0])
        perm = list(_best_perm(est, means))
        np.testing.assert_allclose(est[perm], means, atol=0.08)
        np.testing.assert_allclose(np.asarray(fit.params.covs[:, 0])[perm], covs, atol=0.04)
        np.testing.assert_allclose(np.exp(fit.params.log_weights)[perm], weights, atol=0.04)
        # the reported likelihood equals an independent scipy evaluation at the fitted parameters
        p = fit.params
        total = 0.0
        for n in range(N):
            x = np.linalg.solve(frames.A[n, 0], (demos[n, :lengths[n]] - frames.b[n, 0]).T).T
            comp = [np.exp(p.log_weights[k]) * stats.multivariate_normal(p.means[k, 0], p.covs[k, 0]).pdf(x)
                    for k in range(K)]
            total += np.sum(np.log(np.sum(comp, axis=0)))
        # ll[-1] is the likelihood before the last M-step; one more E-step changes it negligibly
        np.testing.assert_allclose(ll[-1], total, rtol=1e-6)


def test_tp_gmm_generalises_to_new_frames():
    """Two components, each fixed in a different frame: at new frames each lands on its own frame."""
    rng = np.random.default_rng(1)
    d, N, L = 2, 12, 40
    local = np.array([[0.5, 0.0], [0.0, -0.4]])  # component 0 relative to frame 0, component 1 to frame 1
    rot = lambda a: np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    A = np.stack([np.stack([rot(rng.uniform(-1, 1)), rot(rng.uniform(-1, 1))]) for _ in range(N)])
    b = np.stack([np.stack([rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2) + [4, 0]]) for _ in range(N)])
    demos = np.zeros((N, L, d))
    for n in range(N):
        for t in range(L):
            p = 0 if t < L // 2 else 1
            demos[n, t] = A[n, p] @ (local[p] + 0.02 * rng.normal(size=d)) + b[n, p]
    fit = tpgmm.fit(demos, np.full(N, L), gaussian.Frames(A, b), 2, n_iter=30, init="kbins", reg=1e-5)
    new = gaussian.Frames(jnp.asarray(np.stack([rot(2.5), rot(-2.0)]), jnp.float32), jnp.array([[-3.0, 1.0], [6.0, -2.0]]))
    world = tpgmm.world_gaussians(fit.params, new)
    for p in range(2):
        target = np.asarray(new.A[p]) @ local[p] + np.asarray(new.b[p])
        np.testing.assert_allclose(world.mean[p], target, atol=0.05)
    # sampling from the model at the new frames reproduces the world Gaussians
    pts, comp = tpgmm.sample(jax.random.key(0), fit.params, new, 4000)
    for k in range(2):
        np.testing.assert_allclose(pts[comp == k].mean(0), world.mean[k], atol=0.01)


@pytest.mark.parametrize("case", ["nan", "zero_length", "singular", "long_length", "bad_init"])
def test_bad_input(case):
    rng = np.random.default_rng(2)
    N, T, d = 3, 10, 2
    demos = rng.normal(size=(N, T, d))
    lengths = np.array([10, 8, 5])
    frames = gaussian.Frames(np.tile(np.eye(d), (N, 1, 1, 1)), np.zeros((N, 1, d)))
    kw = {}
    if case == "nan":
        demos[1, 3, 0] = np.nan
        match = r"demos: expected finite.*demo 1, step 3"
    elif case == "zero_length":
        lengths[2] = 0
        match = r"lengths.*lengths\[2\] = 0"
    elif case == "singular":
        frames.A[0, 0] = [[1.0, 1.0], [1.0, 1.0]]
        match = r"frames.A.*singular"
    elif case == "long_length":
        lengths[0] = 11
        match = r"lengths"
    else:
        kw = dict(init="random")
        match = "init"
    with pytest.raises(ValueError, match=match):
        tpgmm.fit(demos, lengths, frames, 2, n_iter=2, **kw)
    # NaN in the padding is allowed
    demos[2, 7] = np.nan
    if case == "nan":
        demos[1, 3, 0] = 0.0
        fit = tpgmm.fit(demos, lengths, frames, 2, n_iter=3)
        assert np.all(np.isfinite(fit.log_likelihood))
