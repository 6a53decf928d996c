"""Sweeps as one `jax.jit(jax.vmap(fn))`, sharded over every device along the sweep axis.

    keys = jax.random.split(jax.random.key(0), n_seeds)
    metrics = run_sweep(train, keys, data)        # in_axes=(0, None): keys swept, data shared

On one device this is exactly `jax.jit(jax.vmap(train, in_axes))(keys, data)`. With several
devices (GPUs, or CPU devices forced with `XLA_FLAGS=--xla_force_host_platform_device_count=8`)
the swept arguments are padded to a multiple of the device count (by repeating the last entry),
laid out with a `NamedSharding` over a one-axis `Mesh(("sweep",))`, and the padding is dropped
from the result. Arrays are built with `jax.make_array_from_callback` from the full (cheap)
sweep inputs that every process holds, so the same code runs multi-process after
`jax.distributed.initialize()` (`maybe_initialize`): every process computes its shard of the
sweep and the results are gathered to every process.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

SWEEP_AXIS = "sweep"
# the variables of a SLURM step that jax.distributed.initialize() reads (jax._src.clusters.slurm_cluster)
SLURM_VARS = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")


def _env_int(environ: Mapping[str, str], name: str) -> int:
    try:
        return int(environ[name])
    except ValueError:
        raise ValueError(f"{name}: expected an integer, got {environ[name]!r}") from None


def distributed_args(environ: Mapping[str, str]) -> dict[str, Any] | None:
    """The arguments of `jax.distributed.initialize` that `environ` asks for; None for one process.

    - JAX_NUM_PROCESSES > 1: explicit arguments from it, JAX_PROCESS_ID and JAX_COORDINATOR_ADDRESS
      ('host:port' of process 0), all three required.
    - a SLURM step of several tasks (srun; the variables of `SLURM_VARS`) or an Open MPI job of
      several ranks (mpirun; OMPI_MCA_orte_hnp_uri and OMPI_COMM_WORLD_SIZE): {} (jax detects
      them; JAX_COORDINATOR_ADDRESS or JAX_COORDINATOR_PORT, when set, override its choice).
    """
    address = environ.get("JAX_COORDINATOR_ADDRESS", "")
    if "JAX_NUM_PROCESSES" in environ or "JAX_PROCESS_ID" in environ:
        missing = [k for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if not environ.get(k)]
        if missing:
            raise ValueError(f"{', '.join(missing)}: not set; several processes need JAX_COORDINATOR_ADDRESS "
                             "(host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID")
        n, pid = _env_int(environ, "JAX_NUM_PROCESSES"), _env_int(environ, "JAX_PROCESS_ID")
        if not 0 <= pid < n:
            raise ValueError(f"JAX_PROCESS_ID: expected 0 .. {n - 1} (JAX_NUM_PROCESSES {n}), got {pid}")
        if address.rpartition(":")[0] == "":
            raise ValueError(f"JAX_COORDINATOR_ADDRESS: expected host:port, got {address!r}")
        return None if n == 1 else {"coordinator_address": address, "num_processes": n, "process_id": pid}
    slurm = all(k in environ for k in SLURM_VARS) and _env_int(environ, "SLURM_NTASKS") > 1
    ompi = "OMPI_MCA_orte_hnp_uri" in environ and _env_int(environ, "OMPI_COMM_WORLD_SIZE") > 1
    if slurm or ompi:
        return {}
    if address:
        raise ValueError("JAX_COORDINATOR_ADDRESS: set, but neither JAX_NUM_PROCESSES / JAX_PROCESS_ID nor a "
                         "SLURM step or Open MPI job of several processes says how many processes there are")
    return None


def maybe_initialize(environ: Mapping[str, str] | None = None) -> bool:
    """Start JAX's multi-process runtime (`jax.distributed.initialize`) when the environment asks
    for several processes (`distributed_args`; default `os.environ`), before any computation.

    CPU devices of different processes talk through gloo (unless jax_cpu_collectives_implementation
    names another). Returns whether jax runs multi-process; a second call changes nothing.
    """
    args = distributed_args(os.environ if environ is None else environ)
    if args is not None and not jax.distributed.is_initialized():
        if jax.config.jax_cpu_collectives_implementation is None:
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(**args)
    return jax.process_count() > 1


def is_main_process() -> bool:
    """Whether this is process 0, the one that writes run folders, checkpoints and plots."""
    return jax.process_index() == 0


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


@functools.lru_cache(maxsize=64)
def _sweep_program(fn: Callable[..., Any], axes: tuple, out_shardings: NamedSharding | None):
    """jit(vmap(fn)), one per (fn, in_axes, output sharding): a sweep run again with the same
    function (e.g. the cached `armdn.train.make_train` of one config) compiles once."""
    vmapped = jax.vmap(fn, in_axes=axes)
    return jax.jit(vmapped) if out_shardings is None else jax.jit(vmapped, out_shardings=out_shardings)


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
    if n_dev == 1 and jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, _sweep_program(fn, axes, None)(*args))
    padded_n = -(-n // n_dev) * n_dev
    sharded, replicated = NamedSharding(mesh, P(SWEEP_AXIS)), NamedSharding(mesh, P())
    placed = [
        jax.tree_util.tree_map(lambda x: _put(_pad_leading(x, padded_n), sharded), a) if ax == 0
        else jax.tree_util.tree_map(lambda x: _put(x, replicated), a)
        for a, ax in zip(args, axes)
    ]
    out = _sweep_program(fn, axes, sharded)(*placed)
    if jax.process_count() > 1:
        out = multihost_utils.process_allgather(out, tiled=True)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], out)
