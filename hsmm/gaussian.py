"""Gaussians for task-parameterised models: Cholesky log-density, KL, products, frame maps.

A task frame p is an invertible affine map (A_p, b_p) from frame-local to world coordinates,
x = A_p x^(p) + b_p (Calinon 2016, "A tutorial on task-parameterized movement learning and
retrieval", Sec. 2). A is any invertible matrix (rotation, scaling, shear), not only a rotation.
Data dimensions that no frame moves (a gripper opening) keep an identity block in A and a zero
in b: `make_frames` builds such block-diagonal frames from position-only poses.

All functions act on one Gaussian (or one stack of P frames); batch them with `jax.vmap`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from lfd_common import linalg
from lfd_common.validate import check_array, check_int

LOG_2PI = float(np.log(2.0 * np.pi))


class Frames(NamedTuple):
    """Task parameters: P affine frames, x_world = A[p] @ x_local + b[p].

    Fields:
      A: [P, d, d] invertible linear parts A_p.
      b: [P, d] origins b_p (world coordinates).
    """

    A: jax.Array
    b: jax.Array


class Gaussian(NamedTuple):
    """A (stack of) Gaussian(s) N(mean, cov).

    Fields:
      mean: [..., d] mean mu.
      cov: [..., d, d] symmetric positive-definite covariance Sigma.
    """

    mean: jax.Array
    cov: jax.Array


# --------------------------------------------------------------------------- densities


def log_pdf(x: jax.Array, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """log N(x | mu, Sigma) through the Cholesky factor L (Sigma = L L^T).

    log N = -1/2 ||L^-1 (x - mu)||^2 - sum_i log L_ii - d/2 log 2 pi.

    Args:
      x: [d] point.  mean: [d].  cov: [d, d].
    Returns:
      scalar log-density.
    """
    chol = linalg.cholesky(cov)
    return log_pdf_chol(x, mean, chol)


def log_pdf_chol(x: jax.Array, mean: jax.Array, chol: jax.Array) -> jax.Array:
    """log N(x | mu, L L^T) given the lower Cholesky factor L [d, d]."""
    z = linalg.solve_triangular(chol, x - mean, lower=True)
    d = x.shape[-1]
    return -0.5 * jnp.sum(z * z) - jnp.sum(jnp.log(jnp.diagonal(chol))) - 0.5 * d * LOG_2PI


def log_pdf_many(x: jax.Array, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """log N(x_t | mu_k, Sigma_k) for every point and component: x [T, d], mean [K, d], cov [K, d, d] -> [T, K].

    One Cholesky per component (not per pair).
    """
    chol = linalg.cholesky(cov)

    def one(m, c):
        return jax.vmap(lambda xt: log_pdf_chol(xt, m, c))(x)

    return jax.vmap(one, out_axes=1)(mean, chol)


def kl(mean0: jax.Array, cov0: jax.Array, mean1: jax.Array, cov1: jax.Array) -> jax.Array:
    """KL(N0 || N1) for N0 = N(mu0, Sigma0), N1 = N(mu1, Sigma1), in closed form.

    KL = 1/2 [ tr(Sigma1^-1 Sigma0) + (mu1 - mu0)^T Sigma1^-1 (mu1 - mu0) - d
               + log det Sigma1 - log det Sigma0 ],
    with every inverse and determinant through Cholesky factors.

    Args:
      mean0, mean1: [d].  cov0, cov1: [d, d].
    Returns:
      scalar >= 0.
    """
    l0 = linalg.cholesky(cov0)
    l1 = linalg.cholesky(cov1)
    m = linalg.solve_triangular(l1, l0, lower=True)  # L1^-1 L0: tr(S1^-1 S0) = ||M||_F^2
    z = linalg.solve_triangular(l1, mean1 - mean0, lower=True)
    d = mean0.shape[-1]
    logdet = 2.0 * (jnp.sum(jnp.log(jnp.diagonal(l1))) - jnp.sum(jnp.log(jnp.diagonal(l0))))
    return 0.5 * (jnp.sum(m * m) + jnp.sum(z * z) - d + logdet)


def product(means: jax.Array, covs: jax.Array) -> Gaussian:
    """Product of P Gaussians, renormalised: N(mu, Sigma) proportional to prod_p N(mu_p, Sigma_p).

    Sigma = (sum_p Sigma_p^-1)^-1,  mu = Sigma sum_p Sigma_p^-1 mu_p
    (Calinon 2016, eq. (5)).

    Args:
      means: [P, d].  covs: [P, d, d].
    Returns:
      Gaussian(mean [d], cov [d, d]).
    """
    precs = linalg.spd_inverse(covs)
    prec = jnp.sum(precs, axis=0)
    eta = jnp.sum(jnp.einsum("pij,pj->pi", precs, means), axis=0)
    lp = linalg.cholesky(prec)
    cov = linalg.cho_solve(lp, jnp.eye(means.shape[-1], dtype=means.dtype))
    mean = linalg.cho_solve(lp, eta)
    return Gaussian(mean, _sym(cov))


# --------------------------------------------------------------------------- frame maps


def to_frame(x: jax.Array, A: jax.Array, b: jax.Array) -> jax.Array:
    """World point to frame-local coordinates: x^(p) = A^-1 (x - b).

    Args:
      x: [..., d] points.  A: [d, d] invertible.  b: [d].
    Returns:
      [..., d] local points (a linear solve, no explicit inverse).
    """
    flat = (x - b).reshape(-1, x.shape[-1]).T
    return linalg.solve(A, flat).T.reshape(x.shape)


def from_frame(mean: jax.Array, cov: jax.Array, A: jax.Array, b: jax.Array) -> Gaussian:
    """Frame-local Gaussian to the world: mu = A mu^(p) + b, Sigma = A Sigma^(p) A^T.

    Args:
      mean: [..., d].  cov: [..., d, d].  A: [d, d].  b: [d].
    """
    m = jnp.einsum("ij,...j->...i", A, mean) + b
    c = jnp.einsum("ij,...jk,lk->...il", A, cov, A)
    return Gaussian(m, _sym(c))


def all_frames_local(x: jax.Array, frames: Frames) -> jax.Array:
    """Data seen from every frame: x [T, d] -> [T, P, d] with entry (t, p) = A_p^-1 (x_t - b_p)."""
    return jax.vmap(lambda A, b: to_frame(x, A, b), out_axes=1)(frames.A, frames.b)


def product_in_world(means: jax.Array, covs: jax.Array, frames: Frames) -> Gaussian:
    """Map P frame-local Gaussians to the world and multiply them (Calinon 2016, eqs. (4)-(5)).

    Args:
      means: [P, d] local means mu^(p).  covs: [P, d, d] local covariances.
      frames: Frames with A [P, d, d], b [P, d].
    Returns:
      Gaussian(mean [d], cov [d, d]).
    """
    world = jax.vmap(from_frame)(means, covs, frames.A, frames.b)
    return product(world.mean, world.cov)


def regularize(cov: jax.Array, eps: float) -> jax.Array:
    """Sigma + eps I (symmetrised): keeps covariances of near-degenerate data invertible."""
    d = cov.shape[-1]
    return _sym(cov) + eps * jnp.eye(d, dtype=cov.dtype)


def _sym(m: jax.Array) -> jax.Array:
    return 0.5 * (m + jnp.swapaxes(m, -1, -2))


# --------------------------------------------------------------------------- construction and checks


def make_frames(A_pos, b_pos, n_extra: int = 1) -> Frames:
    """Frames over (position, extra dims) from position-only poses.

    The extra dimensions (a gripper opening) are the same in every frame: A = blockdiag(A_pos, I),
    b = (b_pos, 0).

    Args:
      A_pos: [..., P, q, q] linear parts acting on the position (e.g. a rotation times a scale).
      b_pos: [..., P, q] frame origins.
      n_extra: number of dimensions that no frame moves.
    Returns:
      Frames with A [..., P, q + n_extra, q + n_extra] and b [..., P, q + n_extra].
    """
    A_pos = jnp.asarray(A_pos)
    b_pos = jnp.asarray(b_pos)
    check_int("n_extra", n_extra, low=0)
    q = A_pos.shape[-1]
    d = q + n_extra
    A = jnp.zeros(A_pos.shape[:-2] + (d, d), A_pos.dtype)
    A = A.at[..., :q, :q].set(A_pos)
    A = A.at[..., q:, q:].set(jnp.eye(n_extra, dtype=A_pos.dtype))
    b = jnp.concatenate([b_pos, jnp.zeros(b_pos.shape[:-1] + (n_extra,), b_pos.dtype)], axis=-1)
    return Frames(A, b)


def check_frames(name: str, frames: Frames, shape_prefix: tuple = ("P",), dims: dict | None = None,
                 max_cond: float = 1e8) -> dict:
    """Check frames are finite, shaped [*prefix, d, d] / [*prefix, d], and every A is invertible.

    Raises:
      ValueError: naming `name` and the first singular (or ill-conditioned) A, with its condition number.
    """
    if not isinstance(frames, Frames) and not (isinstance(frames, tuple) and len(frames) == 2):
        raise ValueError(f"{name}: expected Frames(A, b), got {type(frames).__name__}")
    A, b = frames
    dims = {} if dims is None else dims
    check_array(f"{name}.A", A, tuple(shape_prefix) + ("d", "d"), dims=dims)
    check_array(f"{name}.b", b, tuple(shape_prefix) + ("d",), dims=dims)
    if not isinstance(A, jax.core.Tracer):
        a = np.asarray(A, dtype=np.float64).reshape((-1,) + tuple(np.shape(A)[-2:]))
        cond = np.linalg.cond(a) if a.size else np.zeros(0)
        bad = np.flatnonzero(~(cond < max_cond))
        if bad.size:
            idx = np.unravel_index(int(bad[0]), np.shape(A)[:-2])
            raise ValueError(f"{name}.A: expected invertible frame matrices, A{list(idx)} is singular "
                             f"(condition number {cond[bad[0]]:.3g} >= {max_cond:.0e})")
    return dims
