"""Boundary validation shared by the public entry points of `hsmm`, `armdn` and `envs`.

Public functions check their inputs here, before `jax.jit`, and raise `ValueError` naming the
argument, what was expected and what was given. Shapes are written with symbols that bind
across arguments:

    dims = {}
    check_array("log_lik", log_lik, ("T", "K"), dims=dims)
    check_array("mask", mask, ("T",), dtype="bool", dims=dims)   # T must agree

Value checks (finite entries, ranges) need concrete values and are skipped for tracers, so the
same entry point also works when a caller wraps it in its own `jit` or `vmap`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import numpy as np

Dim = int | str | None
_KINDS = {"float": "f", "int": "iu", "bool": "b", "number": "fiu"}


def is_concrete(x: Any) -> bool:
    """True when `x` holds values (numpy or a committed jax array), False for a tracer."""
    return not isinstance(x, jax.core.Tracer)


def _fmt(shape: Sequence[Dim]) -> str:
    return "[" + ", ".join("*" if d is None else str(d) for d in shape) + "]"


def check_array(
    name: str,
    x: Any,
    shape: Sequence[Dim] | None = None,
    *,
    dtype: str | None = "float",
    finite: bool = True,
    dims: dict[str, int] | None = None,
    min_value: float | None = None,
    max_value: float | None = None,
) -> dict[str, int]:
    """Check one array argument and return the (updated) symbol -> size bindings.

    Args:
      name: the argument's name, used in the message.
      x: the value (numpy, jax array or tracer; lists are converted).
      shape: expected shape; each entry an int (exact), a str (a symbol bound on first use and
        required to agree afterwards, also across arguments sharing `dims`) or None (any).
      dtype: "float", "int", "bool", "number" or None (any).
      finite: require every entry to be finite (concrete values only).
      dims: bindings shared with other calls; updated in place and returned.
      min_value, max_value: inclusive bounds on the entries (concrete values only).

    Raises:
      ValueError: naming `name`, the expected and the actual shape, dtype or values.
    """
    dims = {} if dims is None else dims
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        try:
            x = np.asarray(x)
        except Exception as e:  # ragged lists and the like
            raise ValueError(f"{name}: expected an array, got {type(x).__name__} ({e})") from None
    actual = tuple(int(s) for s in x.shape)
    if shape is not None:
        if len(actual) != len(shape):
            raise ValueError(f"{name}: expected shape {_fmt(shape)} ({len(shape)} dims), got {list(actual)}")
        for axis, (want, got) in enumerate(zip(shape, actual)):
            if want is None:
                continue
            if isinstance(want, str):
                bound = dims.setdefault(want, got)
                if bound != got:
                    raise ValueError(
                        f"{name}: axis {axis} ({want}) has size {got}, but {want} = {bound} elsewhere; "
                        f"expected shape {_fmt([dims.get(d, d) if isinstance(d, str) else d for d in shape])}, got {list(actual)}")
            elif want != got:
                raise ValueError(f"{name}: expected shape {_fmt(shape)}, got {list(actual)}")
    if dtype is not None:
        kind = np.dtype(x.dtype).kind
        if kind not in _KINDS[dtype]:
            raise ValueError(f"{name}: expected a {dtype} array, got dtype {x.dtype}")
    if is_concrete(x) and (finite or min_value is not None or max_value is not None):
        values = np.asarray(x)
        if finite and values.dtype.kind in "fc" and not np.all(np.isfinite(values)):
            bad = np.argwhere(~np.isfinite(values))[0]
            raise ValueError(f"{name}: expected finite values, got {values[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
        if min_value is not None and values.size and values.min() < min_value:
            raise ValueError(f"{name}: expected values >= {min_value}, got minimum {values.min()}")
        if max_value is not None and values.size and values.max() > max_value:
            raise ValueError(f"{name}: expected values <= {max_value}, got maximum {values.max()}")
    return dims


def check_int(name: str, value: Any, *, low: int | None = None, high: int | None = None) -> int:
    """Check a Python integer argument (a static size) lies in [low, high]; return it as int."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: expected an integer, got {value!r}")
    if (low is not None and value < low) or (high is not None and value > high):
        lo = "-inf" if low is None else low
        hi = "inf" if high is None else high
        raise ValueError(f"{name}: expected an integer in [{lo}, {hi}], got {value}")
    return int(value)


def check_positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    """Check a scalar hyper-parameter is finite and > 0 (or >= 0); return it as float."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name}: expected a finite number {'>=' if allow_zero else '>'} 0, got {value!r}")
    return v


def check_keys(name: str, mapping: Mapping[str, Any], required: Sequence[str]) -> None:
    """Check that a mapping (an npz file, a config dict) holds every required key."""
    missing = [k for k in required if k not in mapping]
    if missing:
        raise ValueError(f"{name}: missing {', '.join(repr(k) for k in missing)}; has {sorted(mapping)}")
