"""hsmm.lqt: the Riccati solution equals a dense least-squares solve of the same problem."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import block_diag, expm

from hsmm import lqt


def _dense_lqt(means, precs, x0, A, B, C, r):
    """argmin_u sum_t ||C x_t - mu_t||^2_{Q_t} + r ||u||^2 with x stacked as S_x x0 + S_u u."""
    T, d = means.shape
    nx, nu = A.shape[0], B.shape[1]
    Sx = np.zeros((T * nx, nx))
    Su = np.zeros((T * nx, (T - 1) * nu))
    Ak = np.eye(nx)
    for t in range(T):
        Sx[t * nx:(t + 1) * nx] = Ak
        Ak = A @ Ak
    for t in range(1, T):
        for s in range(t):
            Su[t * nx:(t + 1) * nx, s * nu:(s + 1) * nu] = np.linalg.matrix_power(A, t - 1 - s) @ B
    Cb = np.kron(np.eye(T), C)
    Qb = block_diag(*precs)
    H = Su.T @ Cb.T @ Qb @ Cb @ Su + r * np.eye((T - 1) * nu)
    g = Su.T @ Cb.T @ Qb @ (means.reshape(-1) - Cb @ Sx @ x0)
    u = np.linalg.solve(H, g)
    x = (Sx @ x0 + Su @ u).reshape(T, nx)
    e = x @ C.T - means
    cost = np.einsum("ti,tij,tj->", e, precs, e) + r * u @ u
    return u.reshape(T - 1, nu), x, cost


def test_integrator_is_exact_discretisation(x64):
    for order in (1, 2, 3):
        sys = lqt.integrator(2, order, 0.1, jnp.float64)
        n = order * 2
        # continuous chain: d/dt [y, y', ...] = shift, control enters the last derivative
        Ac = np.kron(np.eye(order, k=1), np.eye(2))
        Bc = np.kron(np.eye(order)[:, -1:], np.eye(2))
        M = expm(np.block([[Ac, Bc], [np.zeros((2, n + 2))]]) * 0.1)  # zero-order hold
        np.testing.assert_allclose(sys.A, M[:n, :n], atol=1e-12)
        np.testing.assert_allclose(sys.B, M[:n, n:], atol=1e-12)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_riccati_equals_dense_least_squares(x64, order):
    rng = np.random.default_rng(order)
    T, d, dt, r = 25, 3, 0.05, 1e-2
    means = np.cumsum(rng.normal(size=(T, d)) * 0.2, axis=0)
    covs = []
    for _ in range(T):
        m = rng.normal(size=(d, d)) * 0.3
        covs.append(m @ m.T + 0.05 * np.eye(d))
    covs = np.stack(covs)
    x0 = rng.normal(size=order * d)
    res = lqt.track(means, covs, x0, order=order, dt=dt, r=r)
    sys = lqt.integrator(d, order, dt, jnp.float64)
    u, x, cost = _dense_lqt(means, np.linalg.inv(covs), x0, *map(np.asarray, sys), r)
    np.testing.assert_allclose(res.u, u, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(res.x, x, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(res.y, x @ np.asarray(sys.C).T, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(res.cost, cost, rtol=1e-8)
    # the feedback law is optimal from a perturbed state at t = 5 as well (principle of optimality)
    x5 = x[5] + rng.normal(size=order * d) * 0.1
    u_fb, x_fb, _ = _dense_lqt(means[5:], np.linalg.inv(covs[5:]), x5, *map(np.asarray, sys), r)
    np.testing.assert_allclose(-np.asarray(res.K[5]) @ x5 + np.asarray(res.k[5]), u_fb[0], rtol=1e-6, atol=1e-8)


def test_float32_tracks_and_zero_precision_steps():
    T, d = 60, 2
    t = np.linspace(0, 1, T)
    means = np.stack([np.sin(3 * t), t], 1).astype(np.float32)
    covs = np.tile(np.eye(d, dtype=np.float32) * 1e-4, (T, 1, 1))
    res = lqt.track(means, covs, order=2, dt=1.0 / T, r=1e-6)
    assert res.y.dtype == jnp.float32
    assert np.max(np.abs(np.asarray(res.y) - means)) < 0.05  # tight covariances: close tracking
    # via-points only: precision 0 except at the end, so the path moves smoothly to the last mean
    precs = np.zeros((T, d, d), np.float32)
    precs[-1] = np.eye(d) * 1e4
    x0 = np.zeros(2 * d, np.float32)
    res2 = lqt.track_precision(jnp.asarray(means), jnp.asarray(precs), jnp.asarray(x0), order=2, dt=1.0 / T, r=1e-6)
    assert np.linalg.norm(np.asarray(res2.y[-1]) - means[-1]) < 0.01
    assert np.all(np.isfinite(np.asarray(res2.y)))


def test_bad_input():
    means = np.zeros((10, 2))
    covs = np.tile(np.eye(2), (10, 1, 1))
    with pytest.raises(ValueError, match="covs"):
        lqt.track(means, covs[:, :1], order=2)
    with pytest.raises(ValueError, match="x0"):
        lqt.track(means, covs, np.zeros(3), order=2)
    with pytest.raises(ValueError, match="means"):
        lqt.track(np.full((10, 2), np.nan), covs)
    with pytest.raises(ValueError, match="order"):
        lqt.track(means, covs, order=0)
    with pytest.raises(ValueError, match="at least 2"):
        lqt.track(means[:1], covs[:1])


def test_batched_lqt_and_gaussians_hold_no_custom_call():
    """The batched LQT and Gaussian maps lower to plain XLA ops (`lfd_common.linalg`): jaxlib's
    batched LAPACK calls, several at once on a 2-core CPU, hung the planner at 250 episodes."""
    import jax

    from hsmm import gaussian

    rng = np.random.default_rng(0)
    m = rng.normal(size=(250, 30, 5, 5))
    covs = jnp.asarray(m @ np.swapaxes(m, -1, -2) + 5 * np.eye(5), jnp.float32)
    means = jnp.asarray(rng.normal(size=(250, 30, 5)), jnp.float32)
    frames_A = jnp.asarray(rng.normal(size=(250, 5, 5)) + 3 * np.eye(5), jnp.float32)

    def program(means, covs, A):
        y = jax.vmap(lambda mu, c: lqt.track(mu, c).y)(means, covs)
        prod = jax.vmap(lambda mu, c: gaussian.product(mu[:3], c[:3]).mean)(means, covs)
        local = jax.vmap(lambda x, a: gaussian.to_frame(x, a, x[0]))(means, A)
        lp = jax.vmap(lambda x, mu, c: gaussian.log_pdf_many(x, mu[:4], c[:4]))(means, means, covs)
        kl = jax.vmap(lambda mu, c: gaussian.kl(mu[0], c[0], mu[1], c[1]))(means, covs)
        return y, prod, local, lp, kl

    assert "custom_call" not in jax.jit(program).lower(means, covs, frames_A).as_text()
