"""Sweeps as one `jax.jit(jax.vmap(fn))`, sharded over every device along the sweep axis.

    keys = jax.random.split(jax.random.key(0), n_seeds)
    metrics = run_sweep(train, keys, data)        # in_axes=(0, None): keys swept, data shared

On one device this is exactly `jax.jit(jax.vmap(train, in_axes))(keys, data)`. With several
devices (GPUs, or CPU devices forced with `XLA_FLAGS=--xla_force_host_platform_device_count=8`)
the swept arguments are padded to a multiple of the device count (by repeating the last entry),
laid out with a `NamedSharding` over a one-axis `Mesh(("sweep",))`, and the padding is dropped
from the result. Arrays are built with `jax.make_array_from_callback` from the full (cheap)
sweep inputs that every process holds, so the same code runs multi-host after
`jax.distributed.initialize()`; results are gathered to every process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

SWEEP_AXIS = "sweep"


def sweep_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A one-dimensional mesh named 'sweep' over `devices` (default: all devices, all hosts)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.array(devices), (SWEEP_AXIS,))


def _pad_leading(x: Any, n: int) -> np.ndarray:
    """Pad axis 0 of `x` to length n by repeating its last entry (PRNG keys included)."""
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = np.asarray(jax.random.key_data(x))
        impl = jax.random.key_impl(x)
        pad = np.concatenate([data, np.repeat(data[-1:], n - data.shape[0], axis=0)])
        return jax.random.wrap_key_data(pad, impl=impl)
    x = np.asarray(x)
    return np.concatenate([x, np.repeat(x[-1:], n - x.shape[0], axis=0)])


def _put(x: Any, sharding: NamedSharding) -> jax.Array:
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        impl = jax.random.key_impl(x)
        data = _put(np.asarray(jax.random.key_data(x)), sharding)
        return jax.random.wrap_key_data(data, impl=impl)
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def run_sweep(
    fn: Callable[..., Any],
    *args: Any,
    in_axes: int | None | Sequence[int | None] = 0,
    mesh: Mesh | None = None,
) -> Any:
    """Evaluate `jax.vmap(fn, in_axes)(*args)` under one jit, sharded over the sweep axis.

    Args:
      fn: the per-sweep-point function (e.g. `make_train(config)`), pure.
      *args: its arguments; those with in_axes 0 carry the sweep on their leading axis
        (pytrees allowed), those with None are shared (replicated).
      in_axes: as for `jax.vmap`, but only 0 or None per argument.
      mesh: a mesh with a 'sweep' axis; default `sweep_mesh()` over all devices.

    Returns:
      fn's outputs stacked along a leading sweep axis, as numpy arrays on every process.
    """
    axes = (in_axes,) * len(args) if not isinstance(in_axes, (tuple, list)) else tuple(in_axes)
    if len(axes) != len(args) or any(a not in (0, None) for a in axes):
        raise ValueError(f"in_axes: expected 0 or None for each of the {len(args)} arguments, got {in_axes!r}")
    swept = [jax.tree_util.tree_leaves(a) for a, ax in zip(args, axes) if ax == 0]
    sizes = {int(leaf.shape[0]) for leaves in swept for leaf in leaves}
    if len(sizes) != 1:
        raise ValueError(f"swept arguments: expected one common leading (sweep) size, got sizes {sorted(sizes)}")
    n = sizes.pop()
    if n < 1:
        raise ValueError("swept arguments: the sweep is empty")
    mesh = sweep_mesh() if mesh is None else mesh
    n_dev = mesh.shape[SWEEP_AXIS]
    vmapped = jax.vmap(fn, in_axes=axes)
    if n_dev == 1 and jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, jax.jit(vmapped)(*args))
    padded_n = -(-n // n_dev) * n_dev
    sharded, replicated = NamedSharding(mesh, P(SWEEP_AXIS)), NamedSharding(mesh, P())
    placed = [
        jax.tree_util.tree_map(lambda x: _put(_pad_leading(x, padded_n), sharded), a) if ax == 0
        else jax.tree_util.tree_map(lambda x: _put(x, replicated), a)
        for a, ax in zip(args, axes)
    ]
    out = jax.jit(vmapped, out_shardings=sharded)(*placed)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], out)
