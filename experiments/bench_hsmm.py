"""Benchmark of the HSMM kernels (`hsmm.forward`, `hsmm.posterior`, `hsmm.viterbi`).

    python -m experiments.bench_hsmm --suite cpu   # -> experiments/results/bench/hsmm_kernels_cpu.json
    python -m experiments.bench_hsmm --suite gpu   # -> experiments/results/bench/hsmm_kernels_gpu.json

CPU suite: one sequence per call at (T, K, D) = (200, 10, 40) and (1000, 20, 100), the jitted
kernels against the explicit numpy recursion of the tests (`tests/hsmm/reference.py`: Python
loops over t and d, numpy over k, float64) and a vectorised numpy forward (a loop over t,
numpy over [D, K]), all on the same inputs; compile time apart. The JSON also holds, under
"external_reference" and apart from the records this script measures, timings of a compiled
Cython/Eigen HSMM implementation (forward-backward messages 1.75 ms and 41 ms, Viterbi 3.2 ms
and 28 ms) that were measured elsewhere, on a 2-core machine of the kind the CPU suite runs on,
and are typed into this script (`REFERENCE_MS`), with the ratio of this run's jitted kernels
to them.

GPU suite: `jax.jit(jax.vmap(kernel))` over B padded sequences at (500, 20, 100), B in
{1, 256, 4096} (posterior also 1024; its O(T K D) memory per sequence), as sequences/s;
with a count of the floating-point operations, transcendentals and bytes of one batch, the
device's measured ceilings (a copy; fused chains of exponentials and of multiply-adds) and the
floor time they imply.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import hsmm
from experiments import bench_harness
from hsmm import kernels
from lfd_common.io import write_json_atomic

CPU_SIZES = ((200, 10, 40), (1000, 20, 100))
# A compiled Cython/Eigen HSMM's timings (forward-backward messages, Viterbi), ms: measured
# outside this script, on a 2-core CPU machine of the kind the CPU suite runs on; copied here.
REFERENCE_MS = {(200, 10, 40): {"posterior": 1.75, "viterbi": 3.2},
                (1000, 20, 100): {"posterior": 41.0, "viterbi": 28.0}}
# What is known of that measurement (written to the JSON with the timings).
REFERENCE_SOURCE = {
    "library": "a compiled Cython/Eigen HSMM implementation (forward-backward messages, Viterbi); "
               "its name is not recorded",
    "version": None,
    "machine": "a 2-core CPU machine of the kind the CPU suite runs on (not this run's host; not recorded further)",
    "measured_by_this_script": False,
    "note": "constants typed into experiments/bench_hsmm.py (REFERENCE_MS); the ratios divide them by this "
            "run's medians, so they mix two machines and two measurement procedures",
}
GPU_SIZE = (500, 20, 100)
GPU_BATCHES = {"forward": (1, 256, 4096), "viterbi": (1, 256, 4096), "posterior": (1, 256, 1024, 4096)}
# The goals at B = 4096 (seconds): forward, Viterbi and posterior.
GPU_GOALS_S = {"forward": 0.025, "viterbi": 0.015, "posterior": 0.1}
# The layout study: the forward and Viterbi kernels with each message layout and scan unroll.
# "blocked_product" only for the forward pass (a Viterbi runs it as "blocked").
LAYOUTS = ("shifted", "ring", "blocked", "blocked_product")
# The layout of the public forward / Viterbi rows (`hsmm.forward(..., layout=...)`; "auto", the
# default callers get, is shifted on CPUs and the ring elsewhere); the posterior always shifts.
PUBLIC_LAYOUT = "auto"
GPU_UNROLLS = (1, 2, 8)
CPU_UNROLLS = (1, 2)


def make_problem(T: int, K: int, D: int, seed: int = 0, dtype=np.float32):
    """Random normalised parameters with Gaussian durations and Gaussian emission log-likelihoods
    of data sampled around state centres (float32 numpy arrays)."""
    rng = np.random.default_rng(seed)
    init = rng.dirichlet(np.ones(K))
    trans = rng.dirichlet(np.ones(K), size=K)
    np.fill_diagonal(trans, 0.0)
    trans /= trans.sum(1, keepdims=True)
    mu = rng.uniform(0.2 * D, 0.6 * D, size=K)
    sigma = rng.uniform(0.05 * D, 0.2 * D, size=K)
    with np.errstate(divide="ignore"):
        params = hsmm.HSMMParams(np.log(init).astype(dtype), np.log(trans).astype(dtype),
                                 np.asarray(hsmm.duration_logpmf(mu, sigma, D), dtype))
    centres = rng.normal(size=K) * 2
    x = centres[rng.integers(0, K, size=T)] + rng.normal(size=T)
    log_lik = (-0.5 * (x[:, None] - centres[None, :]) ** 2).astype(dtype)
    return params, log_lik


# ----------------------------------------------------------------------------------------------
# vectorised numpy baseline

def _np_lse(x: np.ndarray, axis: int) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(np.sum(np.exp(x - m), axis=axis)) + np.squeeze(m, axis)


def numpy_forward_vectorised(params, log_lik):
    """The kernel's in-progress-segment forward recursion, in numpy (loop over t, vectorised
    over [D, K]); returns (log_alpha, log_occupancy, log_likelihood)."""
    log_init, log_trans, log_dur = (np.asarray(p, np.float64) for p in params)
    ll = np.asarray(log_lik, np.float64)
    T, K = ll.shape
    D = log_dur.shape[1]
    A = log_trans.copy()
    np.fill_diagonal(A, -np.inf)
    logp = log_dur.T
    logS = np.stack([_np_lse(log_dur[:, d:], 1) for d in range(D)])  # [D, K]
    M = np.full((D, K), -np.inf)
    start = log_init
    alpha, occ, o = np.empty((T, K)), np.empty((T, K)), 0.0
    for t in range(T):
        M = np.concatenate([start[None], M[:-1]]) + ll[t][None]
        a = _np_lse(M + logp, 0)
        alpha[t] = a + o
        occ[t] = _np_lse(M + logS, 0) + o
        start = _np_lse(a[:, None] + A, 0)
        c = np.max(start)
        c = c if np.isfinite(c) else 0.0
        M, start, o = M - c, start - c, o + c
    return alpha, occ, _np_lse(alpha[-1], 0)


# ----------------------------------------------------------------------------------------------
# suites

def _time(*args: Any, **kwargs: Any) -> dict[str, Any]:
    """`bench.time_fn` plus the host's 1-minute load average right after the timing."""
    rec = bench_harness.time_fn(*args, **kwargs)
    rec["load_avg_1min"] = os.getloadavg()[0]
    return rec


def _public(name: str):
    """The public kernel as callers use it; forward and Viterbi with `layout=PUBLIC_LAYOUT`."""
    if name == "posterior":
        return hsmm.posterior
    return functools.partial({"forward": hsmm.forward, "viterbi": hsmm.viterbi}[name], layout=PUBLIC_LAYOUT)


def _jitted(name: str):
    fn = _public(name)
    return jax.jit(lambda p, x: fn(p, x))


def run_cpu(n_runs: int = 20) -> list[dict[str, Any]]:
    from tests.hsmm import reference as ref  # the tests' numpy recursion; tests/ is not installed with the package

    explicit = {"forward": ref.forward_ref, "posterior": ref.posterior_ref, "viterbi": ref.viterbi_ref}
    records = []
    for T, K, D in CPU_SIZES:
        sizes = dict(T=T, K=K, D=D)
        params, log_lik = make_problem(T, K, D)
        big = T * K * D > 1e6
        base = {}
        for name, fn in explicit.items():
            base[name] = _time(f"{name} numpy explicit (float64)", fn, params, log_lik, jit=False,
                                       n_runs=3 if big else 5, n_warmup=0, sizes=sizes)
            records.append(base[name])
        vec = _time("forward numpy vectorised (float64)", numpy_forward_vectorised, params, log_lik,
                            jit=False, n_runs=5, n_warmup=0, sizes=sizes)
        records.append(bench_harness.add_ratio(vec, base["forward"], key="speedup_vs_numpy_explicit"))
        jp = jax.tree_util.tree_map(jnp.asarray, params)
        jl = jnp.asarray(log_lik)
        for name in ("forward", "posterior", "viterbi"):
            rec = _time(f"{name} jit", _jitted(name), jp, jl, n_runs=n_runs if not big else n_runs // 2,
                                n_warmup=3, sizes=sizes)
            bench_harness.add_ratio(rec, base[name], key="speedup_vs_numpy_explicit")
            if name == "forward":
                rec["speedup_vs_numpy_vectorised"] = vec["median_s"] / rec["median_s"]
            records.append(rec)
        for name, label, layout, u in _layout_cases(CPU_UNROLLS):
            fn = _kernel(name, layout, u)
            rec = _time(f"{label} jit", jax.jit(lambda p, x, fn=fn: fn(p, x)), jp, jl,
                        n_runs=n_runs if not big else n_runs // 2, n_warmup=3, sizes=sizes, layout=layout, unroll=u)
            records.append(bench_harness.add_ratio(rec, base[name], key="speedup_vs_numpy_explicit"))
        # the public call as users make it: validation of concrete inputs, then the jitted kernel
        records.append(_time("forward public call (validation + kernel)", _public("forward"), params, log_lik,
                                     jit=False, n_runs=n_runs, n_warmup=3, sizes=sizes))
    return records


def external_reference(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The JSON's "external_reference": the Cython/Eigen timings of `REFERENCE_MS` with what is
    known of them (`REFERENCE_SOURCE`: not measured by this script), and the ratio of each to
    the median of this run's jitted kernel of the same name and sizes (`records`, those named
    "<kernel> jit"; None where the run has no such record)."""
    measured = {(r.get("name"), tuple(r.get("sizes", {}).get(k) for k in "TKD")): r for r in records}
    timings, ratios = [], []
    for (T, K, D), by_kernel in REFERENCE_MS.items():
        sizes = {"T": T, "K": K, "D": D}
        timings.append({"sizes": sizes, **{f"{k}_ms": v for k, v in by_kernel.items()}})
        for kernel, ms in by_kernel.items():
            rec = measured.get((f"{kernel} jit", (T, K, D)))
            median = rec.get("median_s") if rec is not None and "error" not in rec else None
            ratios.append({"sizes": sizes, "kernel": kernel, "reference_ms": ms,
                           "this_run_median_ms": None if median is None else 1e3 * median,
                           "reference_over_this_run": None if not median else 1e-3 * ms / median})
    return {**REFERENCE_SOURCE, "timings_ms": timings, "ratio_to_this_run": ratios}


def write_results(suite: str, records: Sequence[dict[str, Any]], out_dir: str | None = None):
    """`bench.write_json`'s document (bench, created, device, records), plus for the CPU suite
    the "external_reference" (`external_reference`), written atomically."""
    path = bench_harness.write_json(f"hsmm_kernels_{suite}", records, out_dir)
    if suite != "cpu":
        return path
    doc = json.loads(path.read_text())
    doc["external_reference"] = external_reference(records)
    return write_json_atomic(path, doc)


def _counts(name: str, T: int, K: int, D: int, B: int, dtype_bytes: int = 4,
            layout: str = "shifted") -> dict[str, float]:
    """Operations and bytes of one batch, counted from the recursions (per step and sequence).

    A log-sum-exp over n entries costs ~4n flops (add, max, subtract, sum) and n exponentials;
    the shift-and-add of the [D, K] messages 2DK flops. Bytes: the inputs and outputs (floor),
    and with the [D, K] carry read and written once per step (what a scan without on-chip
    carries moves; the ring layout reads it and writes one [K] row; the blocked layout reads
    and writes it once per block of L = `hsmm.kernels.BLOCK` steps, and [K, L] every step).
    """
    DK, KK = D * K, K * K
    if name == "forward":  # alpha and occupancy lse over [D, K], next starts over [K, K], rescale
        flops, trans = 2 * DK + 2 * 5 * DK + 5 * KK + DK, 2 * DK + KK
        io = T * K * (1 + 2)  # log_lik in, alpha and occupancy out
        carry_io = 2 * DK
    elif name == "viterbi":  # max/argmax over [D, K] and [K, K]
        flops, trans = 2 * DK + 3 * DK + 3 * KK + DK, 0
        io = T * K * (1 + 3) + T  # log_lik in, delta / best-d / pred stored, states out
        carry_io = 2 * DK
    else:  # forward alpha + backward (logaddexp over [D, K], lse over [K, K]) + gamma + counts
        flops = (2 * DK + 5 * DK + 5 * KK + DK) + (DK + 6 * DK + 5 * KK) + 5 * DK + 5 * DK + 5 * KK
        trans = (DK + KK) + (2 * DK + KK) + DK + DK + KK
        io = T * K * (1 + 1) + 2 * T * DK  # log_lik in, gamma out, the stacked [T, D, K] messages
        carry_io = 4 * DK
    return {
        "flops": float(B * T * flops),
        "transcendentals": float(B * T * trans),
        "bytes_floor": float(B * io * dtype_bytes),
        "bytes_with_carry": float(B * (io + T * _carry_bytes(layout if name != "posterior" else "shifted",
                                                             carry_io, D, K)) * dtype_bytes),
    }


def _carry_bytes(layout: str, carry_io: int, D: int, K: int) -> float:
    """Carried message entries read and written per step and sequence, by layout (`_counts`)."""
    L = min(kernels.BLOCK, D)
    blocked = 2 * D * K / L + 2 * K * L
    return {"shifted": carry_io, "ring": D * K + K, "blocked": blocked, "blocked_product": blocked}[layout]


def measure_ceilings(n: int = 1 << 27) -> dict[str, float]:
    """Device ceilings measured here (float32): a copy (bytes/s), a fused chain of 32
    exponentials per element (exp/s) and of 64 multiply-adds per element (flop/s), both
    compute-bound, which is the kind of work the kernels do (no matrix products)."""
    x = jnp.full((n,), 0.5, jnp.float32)
    c = _time("ceiling copy", jax.jit(lambda a: a * 1.0001), x, n_runs=5)
    m = max(n // 8, 1)
    y = x[:m]

    def exp_chain(a):
        return lax.fori_loop(0, 32, lambda i, v: jnp.exp(-v), a, unroll=True)

    def fma_chain(a):
        return lax.fori_loop(0, 64, lambda i, v: v * 0.999 + 0.001, a, unroll=True)

    e = _time("ceiling exp", jax.jit(exp_chain), y, n_runs=5)
    f = _time("ceiling fma", jax.jit(fma_chain), y, n_runs=5)
    del x, y
    return {"bytes_per_s": 2 * 4 * n / c["median_s"], "exp_per_s": 32 * m / e["median_s"],
            "flops_per_s": 2 * 64 * m / f["median_s"]}


def _kernel(name: str, layout: str | None = None, unroll: int | None = None):
    """The public kernel, or (with a layout) the jitted forward / Viterbi kernel of that layout."""
    if layout is None:
        return _public(name)
    k = {"forward": kernels.forward_kernel, "viterbi": kernels.viterbi_kernel}[name]
    return lambda p, x, m=None, n=None: k(p, x, jnp.ones(x.shape[0], bool) if m is None else m,
                                          x.shape[0] if n is None else n, censored=False, layout=layout, unroll=unroll)


def _layout_cases(unrolls: Sequence[int]):
    """(name, label, layout, unroll) of the layout study."""
    return [(name, f"{name} {layout} layout, unroll {u}", layout, u)
            for name in ("forward", "viterbi") for layout in LAYOUTS for u in unrolls
            if not (name == "viterbi" and layout == "blocked_product")]


def run_gpu(n_runs: int = 10, size: tuple[int, int, int] = GPU_SIZE,
            batches_by_kernel: dict[str, tuple[int, ...]] | None = None,
            ceiling_n: int = 1 << 27, layout_batches: Sequence[int] = (4096,),
            unrolls: Sequence[int] = GPU_UNROLLS, on_record=None) -> list[dict[str, Any]]:
    """Batched throughput of the kernels (on whatever device JAX runs; small sizes run on CPUs),
    then the layout study at `layout_batches`. `on_record(records)` is called after each case."""
    T, K, D = size
    params, _ = make_problem(T, K, D)
    jp = jax.tree_util.tree_map(jnp.asarray, params)
    ceilings = measure_ceilings(ceiling_n)
    records: list[dict[str, Any]] = []
    rng = np.random.default_rng(1)
    cases = [(name, f"{name} vmap", None, None, B)
             for name, batches in (batches_by_kernel or GPU_BATCHES).items() for B in batches]
    cases += [(name, label, layout, u, B) for name, label, layout, u in _layout_cases(unrolls) for B in layout_batches]
    for name, label, layout, unroll, B in cases:
        fn = _kernel(name, layout, unroll)
        batched = jax.jit(jax.vmap(lambda x, m, n, fn=fn: fn(jp, x, m, n), in_axes=(0, 0, 0)))
        lls = np.stack([make_problem(T, K, D, seed=int(s))[1] for s in rng.integers(0, 1 << 30, size=min(B, 8))])
        lls = jnp.asarray(np.resize(lls, (B, T, K)))
        masks = jnp.ones((B, T), bool)
        lengths = jnp.full((B,), T, jnp.int32)
        sizes = dict(T=T, K=K, D=D, B=B)
        try:
            rec = _time(label, batched, lls, masks, lengths, n_runs=n_runs, n_warmup=2, sizes=sizes)
        except Exception as e:  # e.g. out of device memory: record it, go on
            records.append({"name": label, "sizes": sizes, "error": f"{type(e).__name__}: {e}"[:300],
                            "device": bench_harness.device_info(), "median_s": float("nan"), "iqr_s": float("nan"),
                            "compile_s": None})
            continue
        layout_used = layout or (PUBLIC_LAYOUT if name != "posterior" else "shifted")
        if layout_used == "auto":  # what `_segment_scan` picks on this platform
            layout_used = kernels.auto_layout(jax.default_backend())
        counts = _counts(name, T, K, D, B, layout=layout_used)
        floor = max(counts["flops"] / ceilings["flops_per_s"], counts["transcendentals"] / ceilings["exp_per_s"],
                    counts["bytes_floor"] / ceilings["bytes_per_s"])
        floor_carry = max(floor, counts["bytes_with_carry"] / ceilings["bytes_per_s"])
        rec.update(counts)
        rec.update(ceilings=ceilings, sequences_per_s=B / rec["median_s"], floor_s=floor, layout=layout_used,
                   unroll=unroll, floor_with_carry_s=floor_carry, fraction_of_floor=floor / rec["median_s"],
                   goal_s=GPU_GOALS_S[name] if B == 4096 else None)
        records.append(rec)
        if on_record is not None:
            on_record(records)
    return records


def run(suite: str = "cpu", out_dir: str | None = None) -> list[dict[str, Any]]:
    """Run one suite ("cpu" or "gpu"), write `hsmm_kernels_<suite>.json`, return the records.

    Each record also holds the host's 1-minute load average when it finished (the CPU suite's
    timings depend on what else runs on the 2 cores)."""
    if suite not in ("cpu", "gpu"):
        raise ValueError(f"suite: expected 'cpu' or 'gpu', got {suite!r}")
    # the JSON is rewritten after each GPU case, so a run cut short keeps what it measured
    save = lambda recs: write_results(suite, recs, out_dir)
    records = run_cpu() if suite == "cpu" else run_gpu(on_record=save)
    path = save(records)
    print(bench_harness.markdown_table([r for r in records if "error" not in r]))
    for r in records:
        extra = {k: round(v, 1) for k, v in r.items() if k.startswith("speedup_vs_") or k == "sequences_per_s"}
        if extra:
            print(f"{r['name']} {r['sizes']}: {extra}")
        if "error" in r:
            print(f"{r['name']} {r['sizes']}: {r['error']}")
    if suite == "cpu":
        for r in external_reference(records)["ratio_to_this_run"]:
            print(f"external Cython/Eigen {r['kernel']} {r['sizes']} (not measured here): {r['reference_ms']} ms; "
                  f"this run's jit {r['this_run_median_ms']} ms")
    print(f"wrote {path}")
    return records


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", choices=("cpu", "gpu"), default="cpu")
    parser.add_argument("--out", default=None, help="output folder (default experiments/results/bench)")
    args = parser.parse_args(argv)
    run(args.suite, args.out)


if __name__ == "__main__":
    main()
