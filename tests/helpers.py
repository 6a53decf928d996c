"""Helpers for the test suite: float64 context, pytree comparison."""

from __future__ import annotations

import contextlib

import jax
import numpy as np


@contextlib.contextmanager
def enable_x64(on: bool = True):
    """Set `jax_enable_x64` inside the block and restore the previous value after it."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", on)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", previous)


def assert_trees_close(actual, expected, *, rtol: float = 1e-6, atol: float = 0.0, err_msg: str = "") -> None:
    """Assert two pytrees have the same structure and leaves equal within tolerance.

    -inf/inf must match exactly in position and sign; NaN never passes.
    """
    la, ta = jax.tree_util.tree_flatten_with_path(actual)
    le, te = jax.tree_util.tree_flatten_with_path(expected)
    if ta != te:
        raise AssertionError(f"{err_msg} tree structures differ:\n{ta}\n{te}")
    for (path, a), (_, e) in zip(la, le):
        a, e = np.asarray(a), np.asarray(e)
        name = jax.tree_util.keystr(path) or "<leaf>"
        assert not np.isnan(a).any(), f"{err_msg} {name}: actual has NaN"
        np.testing.assert_allclose(a, e, rtol=rtol, atol=atol, err_msg=f"{err_msg} {name}")
