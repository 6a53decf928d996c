"""Task-parameterised Gaussian mixture models (TP-GMM): EM over padded demonstrations.

N demonstrations xi_{n,t} in [d] (end-effector position + gripper), each of length L_n <= T and
seen from P frames (A_{n,p}, b_{n,p}): x^(p)_{n,t} = A_{n,p}^-1 (xi_{n,t} - b_{n,p}). A TP-GMM
{pi_k, {mu_k^(p), Sigma_k^(p)}_p}_k scores a point by the product of its frame-local densities
(Calinon 2016, eq. (3)):

    p(xi_t) = sum_k pi_k prod_p N(x_t^(p) | mu_k^(p), Sigma_k^(p)),

and at new task parameters each component becomes the product of its frames' Gaussians mapped
to the world (`world_gaussians`, eqs. (4)-(5)).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from hsmm import gaussian
from lfd_common import linalg
from lfd_common.masks import valid_mask
from lfd_common.validate import check_array, check_int, check_positive


class TPGMMParams(NamedTuple):
    """TP-GMM parameters.

    Fields:
      log_weights: [K] log pi_k (log-normalised).
      means: [K, P, d] frame-local means mu_k^(p).
      covs: [K, P, d, d] frame-local covariances Sigma_k^(p).
    """

    log_weights: jax.Array
    means: jax.Array
    covs: jax.Array


class TPGMMFit(NamedTuple):
    """Result of `fit`.

    Fields:
      params: the fitted TPGMMParams.
      log_likelihood: [n_iter] sum over valid points of log p(xi_t) before each M-step
        (non-decreasing: EM).
    """

    params: TPGMMParams
    log_likelihood: jax.Array


# --------------------------------------------------------------------------- data


def check_demos(demos, lengths, frames: gaussian.Frames, *, name: str = "demos"):
    """Validate a padded batch of demonstrations and their frames; return cleaned numpy-free arrays.

    Args:
      demos: [N, T, d] world data; steps t >= lengths[n] are padding (any value, NaN included).
      lengths: [N] ints in [1, T].
      frames: Frames with A [N, P, d, d], b [N, P, d] (one set of task parameters per demo).
    Returns:
      (demos with padding zeroed, lengths as int32, frames).
    Raises:
      ValueError: wrong shapes, lengths out of range (zero-length demos), non-finite values in
        the valid part, singular frame matrices.
    """
    dims: dict = {}
    check_array(name, demos, ("N", "T", "d"), finite=False, dims=dims)
    check_array("lengths", lengths, ("N",), dtype="int", dims=dims)
    gaussian.check_frames("frames", frames, ("N", "P"), dims=dims)
    lengths = np.asarray(lengths)
    T = dims["T"]
    if lengths.size and (lengths.min() < 1 or lengths.max() > T):
        bad = int(np.flatnonzero((lengths < 1) | (lengths > T))[0])
        raise ValueError(f"lengths: expected every length in [1, {T}] (no empty demonstrations), "
                         f"got lengths[{bad}] = {lengths[bad]}")
    x = np.asarray(demos)
    valid = np.arange(T)[None, :] < lengths[:, None]
    finite = np.all(np.isfinite(x), axis=-1)
    if not np.all(finite | ~valid):
        n, t = np.argwhere(~finite & valid)[0]
        raise ValueError(f"{name}: expected finite values within each demo's length, got "
                         f"{x[n, t].tolist()} at demo {n}, step {t}")
    x = np.where(valid[..., None], x, 0.0).astype(np.asarray(demos).dtype)
    return jnp.asarray(x), jnp.asarray(lengths, jnp.int32), gaussian.Frames(jnp.asarray(frames.A), jnp.asarray(frames.b))


def local_data(demos: jax.Array, frames: gaussian.Frames) -> jax.Array:
    """Every demo seen from every one of its frames: [N, T, d] -> [N, T, P, d]."""
    return jax.vmap(lambda x, A, b: gaussian.all_frames_local(x, gaussian.Frames(A, b)))(demos, frames.A, frames.b)


# --------------------------------------------------------------------------- model pieces


def component_log_lik(params: TPGMMParams, x_local: jax.Array) -> jax.Array:
    """log prod_p N(x_t^(p) | mu_k^(p), Sigma_k^(p)) for every step and component.

    Args:
      x_local: [T, P, d] one sequence seen from the P frames.
    Returns:
      [T, K] (without the weights pi_k).
    """
    per_frame = jax.vmap(lambda x, m, c: gaussian.log_pdf_many(x, m, c), in_axes=(1, 1, 1))(
        x_local, params.means, params.covs)  # [P, T, K]
    return jnp.sum(per_frame, axis=0)


def world_gaussians(params: TPGMMParams, frames: gaussian.Frames) -> gaussian.Gaussian:
    """Each component at new task parameters: product over p of N(A_p mu_k^(p) + b_p, A_p Sigma_k^(p) A_p^T).

    Args:
      params: TPGMMParams with means [K, P, d].
      frames: Frames with A [P, d, d], b [P, d].
    Returns:
      Gaussian(mean [K, d], cov [K, d, d]).
    """
    return jax.vmap(lambda m, c: gaussian.product_in_world(m, c, frames))(params.means, params.covs)


def m_step(x_local: jax.Array, weights: jax.Array, reg: float) -> TPGMMParams:
    """Weighted maximum-likelihood TP-GMM update (Calinon 2016, eqs. (7)-(9)).

    pi_k = N_k / sum_k N_k, mu_k^(p) = sum_n,t w x^(p) / N_k,
    Sigma_k^(p) = sum_n,t w (x^(p) - mu)(x^(p) - mu)^T / N_k + reg I,  with N_k = sum_n,t w_{n,t,k}.

    Args:
      x_local: [N, T, P, d].  weights: [N, T, K] responsibilities (0 at padding).
    """
    w = weights.reshape(-1, weights.shape[-1])
    x = x_local.reshape(-1, *x_local.shape[2:])  # [M, P, d]
    nk = jnp.sum(w, axis=0)
    safe = jnp.maximum(nk, jnp.finfo(w.dtype).tiny)
    means = jnp.einsum("mk,mpd->kpd", w, x) / safe[:, None, None]
    diff = x[None] - means[:, None]  # [K, M, P, d]
    covs = jnp.einsum("mk,kmpi,kmpj->kpij", w, diff, diff) / safe[:, None, None, None]
    covs = gaussian.regularize(covs, reg)
    log_w = jnp.log(safe) - jnp.log(jnp.sum(safe))
    return TPGMMParams(log_w, means, covs)


def e_step(params: TPGMMParams, x_local: jax.Array, mask: jax.Array):
    """Responsibilities and log-likelihood.

    Returns:
      (weights [N, T, K] = p(k | xi_{n,t}) at valid steps and 0 at padding,
       sum over valid steps of log sum_k pi_k prod_p N(...)).
    """
    ll = jax.vmap(lambda x: component_log_lik(params, x))(x_local) + params.log_weights  # [N, T, K]
    norm = logsumexp(ll, axis=-1)
    w = jnp.where(mask[..., None], jnp.exp(ll - norm[..., None]), 0.0)
    return w, jnp.sum(jnp.where(mask, norm, 0.0))


# --------------------------------------------------------------------------- initialisation


def kbins_weights(lengths: jax.Array, T: int, K: int, dtype=jnp.float32) -> jax.Array:
    """Time-based initialisation: step t of demo n goes to bin floor(K t / L_n); [N, T, K] one-hot (0 at padding)."""
    t = jnp.arange(T)[None, :]
    k = jnp.minimum((K * t) // lengths[:, None], K - 1)
    return jax.nn.one_hot(k, K, dtype=dtype) * valid_mask(lengths, T)[..., None]


def kmeans_weights(x_local: jax.Array, mask: jax.Array, K: int, key: jax.Array, n_iter: int = 20,
                   time_weight: float = 0.0) -> jax.Array:
    """k-means initialisation on the stacked frame-local points [x^(1); ...; x^(P)] (k-means++ seeding, Lloyd steps).

    Every coordinate is standardised (no frame dominates). With `time_weight` > 0 the phase
    t / L_n, standardised and scaled by `time_weight`, is one more feature, so that clusters
    follow the demonstrations' progress as well as their shape (useful for multi-modal skills,
    where time bins alone would merge the modes).

    Returns:
      [N, T, K] one-hot cluster assignments (0 at padding).
    """
    N, T, P, d = x_local.shape
    x = x_local.reshape(N * T, P * d)
    m = mask.reshape(-1)
    if time_weight > 0:
        length = jnp.maximum(jnp.sum(mask, axis=1, keepdims=True), 1)
        phase = (jnp.arange(T)[None, :] / length).astype(x.dtype).reshape(-1, 1)
        x = jnp.concatenate([x, phase], axis=1)
    scale = jnp.sqrt(jnp.sum(jnp.where(m[:, None], (x - _masked_mean(x, m)) ** 2, 0.0), 0) / jnp.sum(m)) + 1e-8
    z = x / scale  # standardise so no frame or coordinate dominates
    if time_weight > 0:
        z = z.at[:, -1].multiply(time_weight)

    def seed(carry, key_k):
        centers, k = carry
        d2 = jnp.min(jnp.where(jnp.arange(K)[None, :] < k, jnp.sum((z[:, None] - centers[None]) ** 2, -1), jnp.inf), -1)
        d2 = jnp.where(k == 0, 1.0, d2)
        p = jnp.where(m, d2, 0.0)
        i = jax.random.choice(key_k, z.shape[0], p=p / jnp.sum(p))
        return (centers.at[k].set(z[i]), k + 1), None

    (centers, _), _ = jax.lax.scan(seed, (jnp.zeros((K, z.shape[1]), z.dtype), 0), jax.random.split(key, K))

    def lloyd(centers, _):
        assign = jnp.argmin(jnp.sum((z[:, None] - centers[None]) ** 2, -1), -1)
        oh = jax.nn.one_hot(assign, K, dtype=z.dtype) * m[:, None]
        cnt = jnp.sum(oh, 0)
        new = (oh.T @ z) / jnp.maximum(cnt, 1.0)[:, None]
        return jnp.where(cnt[:, None] > 0, new, centers), None

    centers, _ = jax.lax.scan(lloyd, centers, None, length=n_iter)
    assign = jnp.argmin(jnp.sum((z[:, None] - centers[None]) ** 2, -1), -1)
    oh = jax.nn.one_hot(assign, K, dtype=x_local.dtype) * m[:, None]
    return oh.reshape(N, T, K)


def _masked_mean(x, m):
    return jnp.sum(jnp.where(m[:, None], x, 0.0), 0) / jnp.sum(m)


# --------------------------------------------------------------------------- EM


def em(x_local: jax.Array, mask: jax.Array, params: TPGMMParams, n_iter: int, reg: float) -> TPGMMFit:
    """`n_iter` EM steps from `params` (a lax.scan over iterations; jit it with n_iter static)."""

    def step(p, _):
        w, ll = e_step(p, x_local, mask)
        return m_step(x_local, w, reg), ll

    params, lls = jax.lax.scan(step, params, None, length=n_iter)
    return TPGMMFit(params, lls)


@functools.partial(jax.jit, static_argnames=("n_components", "n_iter", "init", "reg", "kmeans_iter"))
def _fit(demos, lengths, frames, key, n_components, n_iter, init, reg, kmeans_iter):
    T = demos.shape[1]
    x_local = local_data(demos, frames)
    mask = valid_mask(lengths, T)
    if init == "kbins":
        w0 = kbins_weights(lengths, T, n_components, demos.dtype)
    else:
        w0 = kmeans_weights(x_local, mask, n_components, key, kmeans_iter)
    return em(x_local, mask, m_step(x_local, w0, reg), n_iter, reg)


def fit(demos, lengths, frames: gaussian.Frames, n_components: int, *, n_iter: int = 50, init: str = "kbins",
        reg: float = 1e-4, key: jax.Array | None = None, kmeans_iter: int = 20) -> TPGMMFit:
    """Fit a TP-GMM by EM (validated here, then one jitted call).

    Args:
      demos: [N, T, d] padded world-frame demonstrations.
      lengths: [N] valid lengths, each in [1, T].
      frames: Frames with A [N, P, d, d], b [N, P, d]: each demo's task parameters.
      n_components: K.
      n_iter: EM iterations.
      init: "kbins" (equal time bins per demo) or "kmeans" (k-means++ on stacked local data).
      reg: eps added to every covariance's diagonal.
      key: PRNG key for "kmeans" (default key 0).
    Returns:
      TPGMMFit(params, log_likelihood [n_iter]).
    """
    demos, lengths, frames = check_demos(demos, lengths, frames)
    check_int("n_components", n_components, low=1)
    check_int("n_iter", n_iter, low=1)
    if init not in ("kbins", "kmeans"):
        raise ValueError(f"init: expected 'kbins' or 'kmeans', got {init!r}")
    reg = check_positive("reg", reg, allow_zero=True)
    key = jax.random.key(0) if key is None else key
    return _fit(demos, lengths, frames, key, n_components, n_iter, init, reg, kmeans_iter)


def sample(key: jax.Array, params: TPGMMParams, frames: gaussian.Frames, n: int) -> tuple[jax.Array, jax.Array]:
    """n world points from the TP-GMM at task parameters `frames` (A [P, d, d], b [P, d]).

    Returns:
      (points [n, d], component indices [n]).
    """
    world = world_gaussians(params, frames)
    k1, k2 = jax.random.split(key)
    comp = jax.random.categorical(k1, params.log_weights, shape=(n,))
    z = jax.random.normal(k2, (n, params.means.shape[-1]), params.means.dtype)
    chol = linalg.cholesky(world.cov)[comp]
    return world.mean[comp] + jnp.einsum("nij,nj->ni", chol, z), comp
