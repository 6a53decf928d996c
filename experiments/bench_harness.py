"""Benchmark harness: time jitted functions, report compile time apart, write JSON.

    fn = jax.jit(kernel)
    rec = time_fn("forward", fn, params, log_lik, n_runs=20, sizes=dict(T=200, K=10, D=40))
    base = time_fn("numpy recursion", numpy_forward, params_np, log_lik_np, jit=False)
    rec["ratio_vs_baseline"] = base["median_s"] / rec["median_s"]
    write_json("hsmm_kernels", [rec, base])        # -> experiments/results/bench/hsmm_kernels.json

The first call of a jitted function is its compile (plus one run): it is reported as
`compile_s` and never enters the statistics. Then `n_warmup` untimed runs, then `n_runs` timed
runs, each ending in `jax.block_until_ready`, so asynchronous dispatch is not mistaken for speed.
"""

from __future__ import annotations

import os
import platform
import re
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax

from lfd_common.io import write_json_atomic

RESULTS_DIR = Path(__file__).resolve().parent / "results" / "bench"
RECORD_FIELDS = ("name", "device", "compile_s", "median_s", "min_s", "max_s", "iqr_s", "n_runs", "sizes")


def device_info() -> dict[str, Any]:
    """What ran the benchmark: JAX backend, device kind and count, host CPU, versions, and the
    default matmul precision of float32 (None: the platform's, TF32 on recent NVIDIA GPUs)."""
    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "default_matmul_precision": jax.config.jax_default_matmul_precision,
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
    }


def device_tag(info: dict[str, Any] | None = None) -> str:
    """A file-name part for the device of `info` (default: this process's): "cpu", or the
    chip of a GPU's kind in lower case ("NVIDIA H100 80GB HBM3" -> "h100")."""
    info = device_info() if info is None else info
    if info["backend"] == "cpu":
        return "cpu"
    words = info["device_kind"].replace("NVIDIA", "").split()
    return re.sub(r"[^a-z0-9]+", "", words[0].lower()) if words else info["backend"]


def time_fn(
    name: str,
    fn: Callable[..., Any],
    *args: Any,
    n_runs: int = 10,
    n_warmup: int = 2,
    jit: bool = True,
    sizes: dict[str, Any] | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """Time `fn(*args)`; return a record with compile time and run-time statistics.

    Args:
      name: what was timed (goes in the record and the table).
      fn: the function; for `jit=True` a `jax.jit`-compiled one, whose first call is timed
        separately as `compile_s` (trace + compile + one run).
      n_runs: timed repetitions (median, min, max and inter-quartile range over them).
      n_warmup: untimed runs after the first call.
      jit: False for plain numpy baselines (then `compile_s` is None and the first call is a
        warm-up).
      sizes: problem sizes to record (T, K, batch, ...).
      **extra: further fields copied into the record.
    """
    if n_runs < 1:
        raise ValueError(f"n_runs: expected >= 1, got {n_runs}")
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    for _ in range(n_warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(n_runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    q = statistics.quantiles(times, n=4) if len(times) >= 2 else [times[0]] * 3
    return {
        "name": name,
        "device": device_info(),
        "compile_s": first if jit else None,
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "iqr_s": q[2] - q[0],
        "n_runs": n_runs,
        "n_warmup": n_warmup,
        "sizes": dict(sizes or {}),
        **extra,
    }


# HLO instructions that launch no work of their own (views, tuples, the loop's own bookkeeping)
_FREE_OPS = frozenset({"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "call",
                       "conditional", "opt-barrier", "after-all", "partition-id", "replica-id"})


def loop_bodies(hlo_text: str) -> list[dict[str, Any]]:
    """The while loops of an optimised HLO module (`jit(f).lower(x).compile().as_text()`): for each,
    its body's name, the trip count XLA knows (None if it does not) and the instructions of the
    body that do work, by opcode (fusions, custom calls, copies, ...; a kernel each on a GPU).

    A `lax.scan` becomes one while loop; a nested scan adds one loop per level, its instructions
    counted in its own body and not in the parent's."""
    comps: dict[str, list[str]] = {}
    name = None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s+\(.*\{\s*$", line)
        if head:
            name = head.group(1)
            comps[name] = []
        elif line.startswith("}"):
            name = None
        elif name is not None and "=" in line:
            comps[name].append(line)
    loops = []
    for body_lines in comps.values():
        for line in body_lines:
            m = re.search(r"\swhile\(.*body=%?([\w.\-]+)", line)
            if not m:
                continue
            trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
            ops: dict[str, int] = {}
            for inst in comps.get(m.group(1), []):
                op = re.search(r"\s([a-z][a-z0-9\-]*)\(", inst.split("=", 1)[1])
                if op and op.group(1) not in _FREE_OPS:
                    ops[op.group(1)] = ops.get(op.group(1), 0) + 1
            loops.append({"body": m.group(1), "trip_count": int(trip.group(1)) if trip else None,
                          "ops": sum(ops.values()), "by_opcode": dict(sorted(ops.items()))})
    return loops


def add_ratio(record: dict[str, Any], baseline: dict[str, Any], key: str = "speedup_vs_baseline") -> dict[str, Any]:
    """Set record[key] = baseline median / record median (> 1: faster than the baseline)."""
    record[key] = baseline["median_s"] / record["median_s"]
    record["baseline"] = baseline["name"]
    return record


def write_json(bench: str, records: Sequence[dict[str, Any]], out_dir: str | os.PathLike | None = None) -> Path:
    """Write `{bench, created, device, records}` to `<out_dir>/<bench>.json` atomically."""
    out = Path(out_dir) if out_dir is not None else RESULTS_DIR
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{bench}.json"
    doc = {
        "bench": bench,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "device": device_info(),
        "records": list(records),
    }
    write_json_atomic(path, doc)
    return path


def skipped(name: str, reason: str, sizes: dict[str, Any] | None = None) -> dict[str, Any]:
    """A record for a benchmark that cannot run here (no GPU, a missing package), with why."""
    return {"name": name, "device": device_info(), "skipped": reason, "sizes": dict(sizes or {})}


def markdown_table(records: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of records: name, sizes, device, compile, median (spread), ratio."""
    rows = ["| benchmark | sizes | device | compile (s) | median (ms) | IQR (ms) | ratio |",
            "|---|---|---|---|---|---|---|"]
    for r in records:
        sizes = ", ".join(f"{k}={v}" for k, v in r.get("sizes", {}).items())
        if "skipped" in r:
            rows.append(f"| {r['name']} | {sizes} | {r['device']['device_kind']} | skipped: {r['skipped']} | | | |")
            continue
        comp = "-" if r.get("compile_s") is None else f"{r['compile_s']:.2f}"
        ratio = next((f"{v:.1f}x" if k.startswith("speedup") else f"{100 * v:.0f}% of {k.removeprefix('fraction_of_')}"
                      for k, v in r.items() if k.startswith(("speedup", "fraction")) and v is not None), "")
        name = r["name"]
        if r.get("layout") and r["layout"] not in name:  # e.g. the HSMM kernels' message layout
            name = f"{name} ({r['layout']} layout)"
        rows.append(f"| {name} | {sizes} | {r['device']['device_kind']} | {comp} | "
                    f"{1e3 * r['median_s']:.3f} | {1e3 * r['iqr_s']:.3f} | {ratio} |")
    return "\n".join(rows)
