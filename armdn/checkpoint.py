"""Checkpoints of a TrainState: save, restore, with the saved shapes checked against the config.

A checkpoint is a directory written by orbax: `meta` (JSON: version, the TrainConfig, the float
dtype) and `state` (the TrainState's arrays, keyed by their tree paths). Restoring reads and
checks meta, then the saved arrays' shapes against those the config implies, and only then the
arrays; whatever fails on the way is a ValueError naming the checkpoint. A save writes to a
temporary directory beside the target and renames it, so a failed save leaves an earlier
checkpoint intact.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from armdn.train import TrainConfig, TrainData, TrainState, config_from_dict, config_to_dict, init_state

CHECKPOINT_VERSION = 1


def _template(config: TrainConfig, dtype=jnp.float32) -> TrainState:
    S = config.model.state_dim
    data = TrainData(jnp.zeros((1, 2, S), dtype), jnp.full((1,), 2, jnp.int32))
    return jax.eval_shape(lambda k: init_state(k, data, config), jax.random.key(0))


def _flat(tree) -> tuple[dict[str, Any], list, Any]:
    """{path: leaf} of the non-empty leaves (orbax refuses zero-size arrays, e.g. `w_below` of
    a one-layer model), all leaves, and the tree structure."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    flat = {jax.tree_util.keystr(k): v for k, v in leaves if np.prod(np.shape(v)) > 0}
    return flat, [v for _, v in leaves], treedef


def _checkpointer():
    """A synchronous orbax Checkpointer of the two items; it creates its directories before
    writing (not in the background), so once a save has failed nothing more appears on disk."""
    import orbax.checkpoint as ocp

    # this process alone: no barriers with the others (a multi-process run saves on process 0 only)
    alone = ocp.options.MultiprocessingOptions(primary_host=jax.process_index(), active_processes={jax.process_index()})
    options = ocp.CompositeOptions(async_options=ocp.options.AsyncOptions(create_directories_asynchronously=False),
                                   multiprocessing_options=alone)
    handler = ocp.CompositeCheckpointHandler(state=ocp.StandardCheckpointHandler(multiprocessing_options=alone),
                                             meta=ocp.JsonCheckpointHandler(multiprocessing_options=alone),
                                             composite_options=options)
    return ocp.Checkpointer(handler, multiprocessing_options=alone)


def _is_checkpoint(path: Path) -> bool:
    return path.is_dir() and (path / "meta").is_dir() and (path / "state").is_dir()


def _short(e: BaseException, n: int = 300) -> str:
    """The first line of an exception's message, at most n characters (tensorstore's run long)."""
    text = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {text[:n]}{'...' if len(text) > n else ''}"


def _shape_mismatch(saved: dict[str, tuple[tuple[int, ...], str]], expected: dict[str, Any]) -> list[str]:
    """'leaf: saved [..], config [..]' for every array that is missing, extra, or of another
    shape or kind (float / int) in `saved` ({key: (shape, dtype)}) than in `expected`."""
    fmt = lambda shape: str(list(shape))  # noqa: E731
    out = []
    for k in list(expected) + [k for k in saved if k not in expected]:  # params first
        name = k.lstrip(".")
        if k not in saved:
            out.append(f"{name}: saved none, config {fmt(expected[k].shape)}")
        elif k not in expected:
            out.append(f"{name}: saved {fmt(saved[k][0])}, config none")
        elif tuple(saved[k][0]) != tuple(expected[k].shape):
            out.append(f"{name}: saved {fmt(saved[k][0])}, config {fmt(expected[k].shape)}")
        elif np.dtype(saved[k][1]).kind != np.dtype(expected[k].dtype).kind:
            out.append(f"{name}: saved {saved[k][1]}, config {np.dtype(expected[k].dtype)}")
    return out


def _mismatch_error(path: Path, bad: list[str]) -> ValueError:
    more = f"; and {len(bad) - 3} more" if len(bad) > 3 else ""
    return ValueError(f"checkpoint {path}: the saved arrays do not match the config in meta "
                      f"({'; '.join(bad[:3])}{more})")


def _unreadable(path: Path, e: BaseException) -> ValueError:
    return ValueError(f"checkpoint {path}: the saved arrays cannot be read (a truncated or corrupt file in "
                      f"state/: {_short(e)})")


def _check_meta(path: Path, meta: Any) -> tuple[TrainConfig, Any]:
    """(config, float dtype) of a checkpoint's meta, or a ValueError saying what is wrong."""
    if not isinstance(meta, dict):
        raise ValueError(f"checkpoint {path}: meta is not a JSON object (got {type(meta).__name__})")
    if meta.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint {path}: meta has unknown version {meta.get('version')!r} "
                         f"(expected {CHECKPOINT_VERSION})")
    if not isinstance(meta.get("config"), dict):
        raise ValueError(f"checkpoint {path}: meta has no config object")
    try:
        config = config_from_dict(meta["config"])
    except ValueError as e:  # TrainConfig's own checks and config_from_dict's
        raise ValueError(f"checkpoint {path}: meta holds an invalid config ({e})") from None
    try:
        dtype = jnp.dtype(meta.get("dtype", "float32"))
        ok = jnp.issubdtype(dtype, jnp.floating)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"checkpoint {path}: meta has dtype {meta.get('dtype')!r}, not a float dtype")
    return config, dtype


def save_checkpoint(path: str | os.PathLike, state: TrainState, config: TrainConfig) -> Path:
    """Write params, optimiser state, step, normaliser (orbax) and the config (JSON) to the
    directory `path`, whole or not at all.

    The checkpoint is written to a temporary sibling directory and renamed to `path` once
    complete; an earlier checkpoint at `path` is moved aside only then and deleted after the
    rename, so a save that fails leaves it as it was. (orbax's own `force=True` deletes the
    target before writing; it is not used.) A crash between the two renames leaves the earlier
    checkpoint in the `.<name>.saving-*` sibling.

    Raises:
      ValueError: `state` does not have the arrays `config` implies, or `path` holds something
        other than a checkpoint or an empty directory (it is not replaced).
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    flat, _, _ = _flat(state)
    expected, _, _ = _flat(_template(config))
    bad = _shape_mismatch({k: (np.shape(v), str(jnp.asarray(v).dtype)) for k, v in flat.items()}, expected)
    if bad:
        raise ValueError(f"save_checkpoint {path}: the state's arrays do not match the config "
                         f"({'; '.join(bad[:3])}{'; ...' if len(bad) > 3 else ''})")
    if path.exists() and not _is_checkpoint(path) and not (path.is_dir() and not any(path.iterdir())):
        raise ValueError(f"checkpoint {path}: exists and is not an armdn checkpoint (nor an empty directory); "
                         "not replacing it")
    meta = {"version": CHECKPOINT_VERSION, "config": config_to_dict(config),
            "dtype": str(jnp.asarray(state.params.w_in).dtype)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.saving-", dir=path.parent))
    try:
        new = tmp / "new"
        with _checkpointer() as ckptr:
            # numpy: orbax refuses process-local jax.Arrays once jax runs several processes
            host = {k: np.asarray(v) for k, v in flat.items()}
            ckptr.save(new, ocp.args.Composite(state=ocp.args.StandardSave(host), meta=ocp.args.JsonSave(meta)))
        if path.exists():
            old = tmp / "old"
            os.rename(path, old)
            try:
                os.rename(new, path)
            except BaseException:
                os.rename(old, path)
                raise
        else:
            os.rename(new, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path


def restore_checkpoint(path: str | os.PathLike) -> tuple[TrainState, TrainConfig]:
    """Read a checkpoint written by `save_checkpoint`: (state, config).

    meta is read and checked first (JSON object, version, a valid TrainConfig, a float dtype),
    then the shapes of the saved arrays against those of the config's model, then the arrays.

    Raises:
      ValueError: naming `path`: not a checkpoint; meta unreadable or invalid; no saved arrays;
        arrays that do not match the config in meta (the first mismatching leaves, saved and
        expected shapes); arrays that cannot be read (a truncated or corrupt file).
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not _is_checkpoint(path):
        raise ValueError(f"checkpoint {path}: not an armdn checkpoint (expected 'meta' and 'state' inside)")
    with _checkpointer() as ckptr:
        try:
            meta = ckptr.restore(path, ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax / json: missing file, not JSON, ...
            raise ValueError(f"checkpoint {path}: meta cannot be read ({_short(e)})") from e
        config, dtype = _check_meta(path, meta)
        try:
            saved = ckptr.metadata(path).item_metadata["state"]
        except Exception as e:  # orbax / json / tensorstore: truncated or corrupt tree metadata
            raise _unreadable(path, e) from e
        if not saved:
            raise ValueError(f"checkpoint {path}: state/ holds no saved arrays")
        template = _template(config, dtype)
        # restore onto this process's default device, whichever devices the writer had (a
        # checkpoint trained on a CPU evaluates on a GPU and back)
        here = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        template = jax.tree_util.tree_map(lambda t: jax.ShapeDtypeStruct(t.shape, t.dtype, sharding=here), template)
        flat_t, leaves_t, treedef = _flat(template)
        saved = {k: (tuple(getattr(v, "shape", ())), str(getattr(v, "dtype", "float32"))) for k, v in saved.items()}
        bad = _shape_mismatch(saved, flat_t)
        bad += [f"{k.lstrip('.')}: saved {saved[k][1]}, meta dtype {dtype}" for k in flat_t
                if k.startswith(".params") and k in saved and np.dtype(saved[k][1]) != dtype]
        if bad:
            raise _mismatch_error(path, bad)
        try:
            flat = ckptr.restore(path, ocp.args.Composite(state=ocp.args.StandardRestore(flat_t)))["state"]
        except Exception as e:  # orbax / tensorstore: truncated data, corrupt metadata or manifest
            raise _unreadable(path, e) from e
    keys = [jax.tree_util.keystr(k) for k, _ in jax.tree_util.tree_flatten_with_path(template)[0]]
    leaves = [flat[k] if k in flat else jnp.zeros(t.shape, t.dtype) for k, t in zip(keys, leaves_t)]
    return jax.tree_util.tree_unflatten(treedef, leaves), config
