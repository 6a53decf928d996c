"""Mixture density head: a mixture of Gaussians with isotropic or diagonal kernels.

The paper's MDN (Zhang et al. 2019, Sec. III-A) models the next state as

    p(s | x) = sum_i alpha_i(x) N(s; mu_i(x), sigma_i(x)^2 I),

with the kernel normaliser of a D-dimensional isotropic Gaussian, (2 pi sigma_i^2)^(-D/2).
(The paper prints 1 / (sqrt(2 pi) sigma_i), the one-dimensional constant; the correct D-dim
normaliser is used here, so the NLL is a proper density.) A diagonal variant gives every
dimension its own sigma_{i,d}.

Everything is computed in log space: log alpha = log_softmax(logits) and
log p = logsumexp_i(log alpha_i + log N_i) (distrax `MixtureSameFamily`), so extreme logits,
means or scales give finite values and gradients. Scales are kept in [SCALE_MIN, SCALE_MAX]
inside `log_prob`; heads should build mixtures with `from_raw`, which puts a smooth lower
bound `min_scale` on sigma.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

LOG_SCALE_MIN = math.log(1e-6)
LOG_SCALE_MAX = math.log(1e6)


class Mixture(NamedTuple):
    """A batch of Gaussian mixtures (leading batch dims `..`).

    Fields:
      logits: [.., M] unnormalised log mixing weights; alpha = softmax(logits).
      means: [.., M, D] component means mu_i.
      log_scales: [.., M] (isotropic: sigma_i shared by all D dims) or [.., M, D] (diagonal:
        sigma_{i,d}); log of the standard deviations.
    """

    logits: jax.Array
    means: jax.Array
    log_scales: jax.Array


def is_diagonal(mixture: Mixture) -> bool:
    """True when `log_scales` has one entry per dimension ([.., M, D])."""
    return mixture.log_scales.ndim == mixture.means.ndim


def from_raw(logits: jax.Array, means: jax.Array, raw_scales: jax.Array, *, min_scale: float = 1e-3) -> Mixture:
    """Build a mixture from unconstrained head outputs.

    sigma = min_scale + softplus(raw_scales), so sigma >= min_scale smoothly and the gradient
    stays finite for any raw value; log_scales = log(sigma).
    """
    scale = min_scale + jax.nn.softplus(raw_scales)
    return Mixture(logits, means, jnp.log(scale))


def _clipped_log_scales(mixture: Mixture) -> jax.Array:
    return jnp.clip(mixture.log_scales, LOG_SCALE_MIN, LOG_SCALE_MAX)


def component_log_prob(mixture: Mixture, x: jax.Array) -> jax.Array:
    """log N(x; mu_i, Sigma_i) for every component: [.., M] for x [.., D].

    Isotropic: -||x - mu_i||^2 / (2 sigma_i^2) - D log sigma_i - D/2 log(2 pi).
    Diagonal:  -sum_d (x_d - mu_id)^2 / (2 sigma_id^2) - sum_d log sigma_id - D/2 log(2 pi).
    """
    d = mixture.means.shape[-1]
    ls = _clipped_log_scales(mixture)
    diff = x[..., None, :] - mixture.means  # [.., M, D]
    if is_diagonal(mixture):
        z = diff * jnp.exp(-ls)
        return -0.5 * jnp.sum(z * z, axis=-1) - jnp.sum(ls, axis=-1) - 0.5 * d * math.log(2 * math.pi)
    z = diff * jnp.exp(-ls)[..., None]
    return -0.5 * jnp.sum(z * z, axis=-1) - d * ls - 0.5 * d * math.log(2 * math.pi)


def log_prob(mixture: Mixture, x: jax.Array) -> jax.Array:
    """log p(x) = logsumexp_i(log_softmax(logits)_i + log N(x; mu_i, Sigma_i)): [..] for x [.., D]."""
    return jax.nn.logsumexp(jax.nn.log_softmax(mixture.logits, axis=-1) + component_log_prob(mixture, x), axis=-1)


def mean_variance(mixture: Mixture) -> jax.Array:
    """sum_i alpha_i sigma_i^2 (diagonal kernels: averaged over the D dimensions): [..]."""
    var = jnp.exp(2 * _clipped_log_scales(mixture))
    if is_diagonal(mixture):
        var = jnp.mean(var, axis=-1)
    return jnp.sum(weights(mixture) * var, axis=-1)


def weights(mixture: Mixture) -> jax.Array:
    """alpha = softmax(logits): [.., M]."""
    return jax.nn.softmax(mixture.logits, axis=-1)


def mean(mixture: Mixture) -> jax.Array:
    """E[x] = sum_i alpha_i mu_i: [.., D]."""
    return jnp.sum(weights(mixture)[..., None] * mixture.means, axis=-2)


def mode(mixture: Mixture) -> jax.Array:
    """The mean of the most probable component, mu_{argmax alpha}: [.., D] (one-hot select)."""
    onehot = jax.nn.one_hot(jnp.argmax(mixture.logits, axis=-1), mixture.logits.shape[-1], dtype=mixture.means.dtype)
    return jnp.sum(onehot[..., None] * mixture.means, axis=-2)


def sample(key: jax.Array, mixture: Mixture, *, temperature: float = 1.0) -> jax.Array:
    """Draw x ~ p at a temperature tau: [.., D].

    The component is drawn from softmax(logits / tau) and the kernel's sigma is scaled by
    sqrt(tau) (sketch-rnn's convention): tau = 1 samples the model, tau -> 0 approaches `mode`.
    A Python `temperature == 0` returns `mode(mixture)` exactly.
    """
    if isinstance(temperature, (int, float)) and temperature == 0:
        return mode(mixture)
    k_comp, k_noise = jax.random.split(key)
    m = mixture.logits.shape[-1]
    comp = jax.random.categorical(k_comp, mixture.logits / temperature, axis=-1)
    onehot = jax.nn.one_hot(comp, m, dtype=mixture.means.dtype)  # [.., M]
    mu = jnp.sum(onehot[..., None] * mixture.means, axis=-2)
    ls = _clipped_log_scales(mixture)
    if is_diagonal(mixture):
        sigma = jnp.sum(onehot[..., None] * jnp.exp(ls), axis=-2)
    else:
        sigma = jnp.sum(onehot * jnp.exp(ls), axis=-1)[..., None]
    noise = jax.random.normal(k_noise, mu.shape, mu.dtype)
    return mu + jnp.sqrt(temperature) * sigma * noise
