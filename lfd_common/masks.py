"""Masks of padded batches of sequences."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def valid_mask(lengths: jax.Array, T: int) -> jax.Array:
    """[N, T] bool: step t of sequence n is valid (t < lengths[n]); the rest is padding."""
    return jnp.arange(T)[None, :] < jnp.asarray(lengths)[:, None]
