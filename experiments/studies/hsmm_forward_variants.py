"""Study: formulations of the HSMM forward recursion, timed against the kernels in one process.

    python -m experiments.studies.hsmm_forward_variants               # a GPU: B = 4096
    python -m experiments.studies.hsmm_forward_variants --batch 8     # a CPU check

Every variant computes `hsmm.forward`'s log alpha and log occupancy of B sequences at
(T, K, D) = (500, 20, 100) (the problem of `experiments/bench_hsmm.py`), as
`jax.jit(jax.vmap(variant))`. Variants:

* "ring": `hsmm.kernels`' ring layout (the GPU default, the baseline), its messages
  state-major, [K, D], so the reductions over durations run along the minor axis;
* "ring_dk": the same ring with duration-major [D, K] messages, the kernels' layout before;
* "ring_online": the ring with each log-sum-exp as one variadic reduction carrying
  (max, scaled sum) pairs, so the messages are read once per weight instead of twice;
* "shifted", "shifted_dk": the shifted layout (the CPU default), [K, D] and [D, K];
* "viterbi_ring", "viterbi_ring_dk": the max-product pass of `hsmm.viterbi` (delta, without the
  backtracking) in the ring, [K, D] and [D, K]; its gap is to float64 max-product (the same
  kernel pass with x64 on).
* "blocked_8", "blocked_16", "blocked_32": `hsmm.kernels`' blocked layout with blocks of 8, 16
  (the kernels' `BLOCK`) and 32 steps: the older messages reduced once per block, the steps
  carrying [K, L]; "blocked_online_8", "blocked_online_16": the same with the one-pass
  log-sum-exp of "ring_online"; "viterbi_blocked": the max-product pass in it (blocks of 16);
* "blocked_matmul_8", "blocked_matmul_16", "blocked_matmul_32": the blocked layout with each
  block's window reduction in the linear domain (`hsmm.kernels._window_product`; at L = 16 the
  kernels' layout "blocked_product"), G_i(k) = h_k + w_ik + log sum_e
  e^(H(k, e) - h_k) e^(weights(k, e + i + 1) - w_ik) (h_k = max_e H, w_ik the largest weight):
  one exponential per message and block, and the sum a matrix product per state,
  [B, D] x [D, n L], in full float32 (the weights are the same for every sequence). Inexact
  where a term the sum needs falls below float32's range (H or the weight ~87 nats under its
  maximum, together); its gap to float64 is recorded;
* "linear": the shifted recursion in the linear domain, messages [K, D] scaled per state
  (sigma_k: M(k, d) = sigma_k * M_lin(k, d), max_d M_lin = 1 after each step), duration weights
  exp(log p): one exponential per state and step instead of two per message. Inexact where a
  weight or message falls below float32's range while it matters; its gap to float64 is recorded.

Each record has the median time (compile apart), the work instructions of each loop step
(`bench_harness.loop_bodies`; `--hlo-dir` writes the optimised HLO), the largest |difference| (absolute, and
relative to max(1, |value|)) of the finite log alpha / occupancy entries to float64
(`bench_hsmm.numpy_forward_vectorised`, on 8 of the sequences), and the ratio to the ring
(Viterbi: viterbi_ring) in the same run. `--options` compiles every variant under each of
`OPTION_SETS` (XLA compiler options passed to `jax.jit`, so all of them run in one process):
"default", "graphs" (XLA's command buffers, CUDA graphs on a GPU, for every run of kernels, not
only runs of five or more) and "graphs_while" (the same with the scan's while loop and its
conditionals inside the graph, so a whole recursion is one graph launch); "default" is always
compiled first, and each record of another set has the ratio to its variant under it. Writes
experiments/results/studies/hsmm_forward_variants_<device>.json after each variant.
"""

from __future__ import annotations

import argparse
import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

import hsmm
from experiments import bench_harness, bench_hsmm
from hsmm import kernels
from lfd_common.io import write_json_atomic

OUT_DIR = Path(__file__).resolve().parents[1] / "results" / "studies"
VARIANTS = ("ring", "ring_dk", "ring_online", "shifted", "shifted_dk", "blocked_8", "blocked_16", "blocked_32",
            "blocked_online_8", "blocked_online_16", "blocked_matmul_8", "blocked_matmul_16", "blocked_matmul_32",
            "linear")
# Viterbi's max-product pass (delta_t(k) before the backtracking), in the two ring layouts and blocked.
VITERBI_VARIANTS = ("viterbi_ring", "viterbi_ring_dk", "viterbi_blocked")
# XLA compiler options per jit: command buffers (CUDA graphs) for every run of thunks ("graphs"),
# and around the while loops and conditionals too ("graphs_while"). Ignored on a CPU.
_GRAPH_THUNKS = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN"
OPTION_SETS: dict[str, dict[str, Any]] = {
    "default": {},
    "graphs": {"xla_gpu_enable_command_buffer": _GRAPH_THUNKS, "xla_gpu_graph_min_graph_size": 1},
    "graphs_while": {"xla_gpu_enable_command_buffer": _GRAPH_THUNKS + ",WHILE,CONDITIONAL",
                     "xla_gpu_graph_min_graph_size": 1},
}


def _lse_online(x: jax.Array, axis: int) -> jax.Array:
    """log sum exp along `axis` in one pass: a reduction of (m, s) pairs meaning s * e^m,
    combined as (max, s1 e^(m1 - max) + s2 e^(m2 - max)); -inf for an all -inf slice."""
    def combine(a, b):
        (m1, s1), (m2, s2) = a, b
        m = jnp.maximum(m1, m2)
        safe = jnp.where(m == -jnp.inf, jnp.zeros_like(m), m)
        return m, s1 * jnp.exp(m1 - safe) + s2 * jnp.exp(m2 - safe)

    m, s = lax.reduce((x, jnp.ones_like(x)), (jnp.array(-jnp.inf, x.dtype), jnp.array(0, x.dtype)),
                      combine, (axis,))
    return jnp.where(s > 0, m + jnp.log(jnp.where(s > 0, s, 1)), -jnp.inf)


def _ring_dk(p: kernels._Prepared, weights: jax.Array, reduce) -> tuple[jax.Array, jax.Array]:
    """`kernels._ring_scan` with duration-major [D, K] messages (the kernels' layout before they
    became state-major); returns (red [T, n, K], c [T])."""
    K, D = p.log_dur.shape
    T = p.ll.shape[0]
    dtype = p.ll.dtype
    n_chunks = -(-T // D)
    P = -(-T // n_chunks)
    ll = jnp.concatenate([p.ll, jnp.zeros((n_chunks * P - T, K), dtype)]).reshape(n_chunks, P, K)
    ts = jnp.arange(n_chunks * P, dtype=jnp.int32).reshape(n_chunks, P)
    rev = jnp.swapaxes(weights, 1, 2)[:, ::-1]  # [n, D, K] reversed in d
    window = jnp.concatenate([rev, rev], axis=1)  # [n, 2D, K]
    slots = jnp.arange(D, dtype=jnp.int32)

    def step(carry, xs):
        W, A, start, c_prev, tau = carry
        t, ll_t = xs
        r = t % D
        W = lax.dynamic_update_slice(W, (start - A)[None], (r, jnp.int32(0)))
        dead = ll_t == -jnp.inf
        A = jnp.where(dead, jnp.zeros_like(A), A + ll_t - c_prev)
        tau = jnp.where(dead, t, tau)
        s = t - (t - slots) % D
        M = jnp.where(s[:, None] <= tau[None, :], -jnp.inf, W + A[None])
        w = lax.dynamic_slice_in_dim(window, jnp.int32(D - 1) - r, D, axis=1)
        red = reduce(M[None] + w, 1)
        nxt = reduce(red[0][:, None] + p.log_trans, 0)
        c = lax.stop_gradient(kernels._finite_or_zero(jnp.max(nxt)))
        return (W, A, nxt, c, tau), (red, c)

    def chunk(carry, xs):
        W, A, start, c_prev, tau = carry
        return lax.scan(step, (W + A[None], jnp.zeros_like(A), start, c_prev, tau), xs, unroll=2)

    init = (jnp.full((D, K), -jnp.inf, dtype), jnp.zeros((K,), dtype), p.log_init, jnp.zeros((), dtype),
            jnp.full((K,), -1, jnp.int32))
    _, (red, c) = lax.scan(chunk, init, (ts, ll))
    flat = lambda x: x.reshape((n_chunks * P,) + x.shape[2:])[:T]
    return flat(red), flat(c)


def _shifted_dk(p: kernels._Prepared, weights: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`kernels._shifted_scan` with duration-major [D, K] messages; returns (red [T, n, K], c [T])."""
    K, D = p.log_dur.shape
    w = jnp.swapaxes(weights, 1, 2)  # [n, D, K]

    def step(carry, ll_t):
        M, start, c_prev = carry
        M = jnp.concatenate([start[None], M[:-1]], axis=0) + (ll_t - c_prev)[None]
        red = kernels._lse(M[None] + w, 1)
        nxt = kernels._lse(red[0][:, None] + p.log_trans, 0)
        c = lax.stop_gradient(kernels._finite_or_zero(jnp.max(nxt)))
        return (M, nxt, c), (red, c)

    init = (jnp.full((D, K), -jnp.inf, p.ll.dtype), p.log_init, jnp.zeros((), p.ll.dtype))
    _, (red, c) = lax.scan(step, init, p.ll, unroll=2)
    return red, c


def _linear(p: kernels._Prepared) -> tuple[jax.Array, jax.Array]:
    """The shifted recursion in the linear domain with per-state scales; returns
    (red [T, 2, K] = log alpha, log occupancy scaled by c, c [T])."""
    K, D = p.log_dur.shape
    dtype = p.ll.dtype
    pw = jnp.exp(jnp.stack([p.log_dur, p.log_surv]))  # [2, K, D]

    def step(carry, ll_t):
        M, sigma, start, c_prev = carry  # M [K, D] linear, sigma [K] log scale, start [K] log
        kept = sigma + ll_t - c_prev  # the row's scale after this step's emission
        first = start + ll_t - c_prev  # log of the new segment's message, start_t b_t
        top = jnp.maximum(kept, first)
        safe = jnp.where(top == -jnp.inf, jnp.zeros_like(top), top)
        M = jnp.concatenate([jnp.exp(first - safe)[:, None], M[:, :-1] * jnp.exp(kept - safe)[:, None]], axis=1)
        mu = jnp.max(M, axis=1)
        ok = mu > 0
        M = M / jnp.where(ok, mu, 1)[:, None]
        sigma = jnp.where(ok, safe + jnp.log(jnp.where(ok, mu, 1)), safe)
        s = jnp.sum(M[None] * pw, axis=2)  # [2, K]
        red = jnp.where(s > 0, sigma[None] + jnp.log(jnp.where(s > 0, s, 1)), -jnp.inf)
        nxt = kernels._lse(red[0][:, None] + p.log_trans, 0)
        c = lax.stop_gradient(kernels._finite_or_zero(jnp.max(nxt)))
        return (M, sigma, nxt, c), (red, c)

    init = (jnp.zeros((K, D), dtype), jnp.zeros((K,), dtype), p.log_init, jnp.zeros((), dtype))
    _, (red, c) = lax.scan(step, init, p.ll, unroll=2)
    return red, c


def variant_forward(name: str, params: hsmm.HSMMParams, log_lik: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(log alpha [T, K], log occupancy [T, K]) of one complete sequence by variant `name`."""
    T = log_lik.shape[0]
    p = kernels._prepare(params, log_lik, jnp.ones((T,), bool), T)
    if name in VITERBI_VARIANTS:
        w = p.log_dur[None]
        if name == "viterbi_ring_dk":
            red, c = _ring_dk(p, w, kernels._max)
        else:
            scan = kernels._ring_scan if name == "viterbi_ring" else kernels._blocked_scan
            red, c = scan(p, w, kernels._max)[::2]
        delta = red[:, 0] + kernels._exclusive_cumsum(c)[:, None]
        return delta, delta
    if name in ("ring", "shifted"):
        fw = kernels.forward_kernel(params, log_lik, jnp.ones((T,), bool), T, censored=False, layout=name)
        return fw.log_alpha, fw.log_occupancy
    weights = jnp.stack([p.log_dur, p.log_surv])
    if name == "ring_dk":
        red, c = _ring_dk(p, weights, kernels._lse)
    elif name == "ring_online":
        red, _, c, _ = kernels._ring_scan(p, weights, _lse_online)
    elif name.startswith("blocked_matmul_"):
        red, _, c, _ = kernels._blocked_scan(p, weights, kernels._lse, block=int(name.rsplit("_", 1)[1]),
                                             window_reducer=kernels._window_product)
    elif name.startswith("blocked_"):
        reduce = _lse_online if "_online_" in name else kernels._lse
        red, _, c, _ = kernels._blocked_scan(p, weights, reduce, block=int(name.rsplit("_", 1)[1]))
    elif name == "shifted_dk":
        red, c = _shifted_dk(p, weights)
    elif name == "linear":
        red, c = _linear(p)
    else:
        raise ValueError(f"variant: expected one of {VARIANTS + VITERBI_VARIANTS}, got {name!r}")
    o = kernels._exclusive_cumsum(c)
    return red[:, 0] + o[:, None], red[:, 1] + o[:, None]


def _max_gap(a: np.ndarray, b: np.ndarray, relative: bool = False) -> float:
    """Largest |a - b| (relative: / max(1, |b|)) over entries finite in either (inf where one is
    finite and the other not)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    fin = np.isfinite(a) | np.isfinite(b)
    if not fin.any():
        return 0.0
    gap = np.abs(np.where(fin, a - b, 0.0))
    if relative:
        gap = gap / np.maximum(1.0, np.abs(np.where(np.isfinite(b), b, 1.0)))
    return float(np.max(gap))


def run(batch: int = 4096, variants: Sequence[str] = VARIANTS + VITERBI_VARIANTS, size=bench_hsmm.GPU_SIZE, n_runs: int = 10,
        out_dir: Path = OUT_DIR, hlo_dir: Path | None = None,
        options: Sequence[str] = ("default",)) -> list[dict[str, Any]]:
    """Time each variant at `batch` sequences and compare it to float64; write the JSON after each.

    Each record also lists the compiled program's loops (`bench_harness.loop_bodies`: the work
    instructions of each scan step's body, a kernel launch each on a GPU); with `hlo_dir` the
    optimised HLO of each variant is written there too. Every variant is compiled under
    "default" and each other set of `options` (names of `OPTION_SETS`), "default" first: each
    record's `speedup_vs_ring` is against the ring under its own set, `speedup_vs_default_options`
    against its variant under "default"."""
    bad = [v for v in variants if v not in VARIANTS + VITERBI_VARIANTS]
    if bad:
        raise ValueError(f"variants: expected some of {VARIANTS + VITERBI_VARIANTS}, got {bad}")
    bad = [o for o in options if o not in OPTION_SETS]
    if bad or not options:
        raise ValueError(f"options: expected one or more of {tuple(OPTION_SETS)}, got {list(options)}")
    options = ["default"] + [o for o in dict.fromkeys(options) if o != "default"]  # the baseline first
    T, K, D = size
    params, _ = bench_hsmm.make_problem(T, K, D)
    rng = np.random.default_rng(1)
    lls = np.stack([bench_hsmm.make_problem(T, K, D, seed=int(s))[1] for s in rng.integers(0, 1 << 30, size=8)])
    x = jnp.asarray(np.resize(lls, (batch, T, K)))
    jp = jax.tree_util.tree_map(jnp.asarray, params)
    refs = {"forward": [np.stack(a) for a in zip(*(bench_hsmm.numpy_forward_vectorised(params, l)[:2] for l in lls))]}
    if any(v in VITERBI_VARIANTS for v in variants):
        with jax.enable_x64(True):
            p64 = hsmm.HSMMParams(*(jnp.asarray(a, jnp.float64) for a in params))
            refs["viterbi"] = [np.asarray(a) for a in jax.jit(jax.vmap(
                functools.partial(variant_forward, "viterbi_ring", p64)))(jnp.asarray(lls, jnp.float64))]
    path = out_dir / f"hsmm_forward_variants_{jax.default_backend()}.json"
    records: list[dict[str, Any]] = []
    for opt, name in ((o, v) for o in options for v in variants):
        fn = jax.jit(jax.vmap(functools.partial(variant_forward, name, jp)), compiler_options=OPTION_SETS[opt])
        label = name if opt == "default" else f"{name} [{opt}]"
        rec = bench_harness.time_fn(f"forward {label}", fn, x, n_runs=n_runs, n_warmup=2,
                                    sizes=dict(T=T, K=K, D=D, B=batch), variant=name, options=opt,
                                    compiler_options=OPTION_SETS[opt])
        hlo = fn.lower(x).compile().as_text()
        rec["loops"] = bench_harness.loop_bodies(hlo)
        if hlo_dir is not None:
            hlo_dir.mkdir(parents=True, exist_ok=True)
            suffix = "" if opt == "default" else f"_{opt}"
            (hlo_dir / f"{name}{suffix}_{jax.default_backend()}.hlo.txt").write_text(hlo)
        alpha, occ = (np.asarray(a[:8]) for a in fn(x))
        ref = [r[: len(alpha)] for r in refs["viterbi" if name in VITERBI_VARIANTS else "forward"]]
        rec["max_gap_to_float64"] = {"log_alpha": _max_gap(alpha, ref[0]), "log_occupancy": _max_gap(occ, ref[1]),
                                     "log_alpha_relative": _max_gap(alpha, ref[0], True),
                                     "log_occupancy_relative": _max_gap(occ, ref[1], True)}
        ring = "viterbi_ring" if name in VITERBI_VARIANTS else "ring"
        base = next((r for r in records if r["variant"] == ring and r["options"] == opt), None)
        if base is not None:
            bench_harness.add_ratio(rec, base, key="speedup_vs_ring")
        same = next((r for r in records if r["variant"] == name and r["options"] == "default"), None)
        if opt != "default" and same is not None:
            bench_harness.add_ratio(rec, same, key="speedup_vs_default_options")
        records.append(rec)
        print(f"{label}: {1e3 * rec['median_s']:.2f} ms (compile {rec['compile_s']:.1f} s), "
              f"gap {rec['max_gap_to_float64']}, speedup vs ring {rec.get('speedup_vs_ring', 1.0):.2f}, "
              f"vs default options {rec.get('speedup_vs_default_options', 1.0):.2f}, "
              f"work per loop step {[(lp['trip_count'], lp['ops']) for lp in rec['loops']]}", flush=True)
        write_json_atomic(path, {"study": "hsmm_forward_variants", "device": bench_harness.device_info(),
                                 "records": records})
    print(f"wrote {path}")
    return records


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS + VITERBI_VARIANTS))
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--out", type=Path, default=OUT_DIR)
    parser.add_argument("--hlo-dir", type=Path, default=None, help="write each variant's optimised HLO here")
    parser.add_argument("--options", nargs="+", default=["default"], choices=list(OPTION_SETS),
                        help="XLA compiler option sets to compile every variant under (OPTION_SETS)")
    args = parser.parse_args(argv)
    if args.batch < 1:
        raise ValueError(f"--batch: expected >= 1, got {args.batch}")
    run(args.batch, args.variants, n_runs=args.runs, out_dir=args.out, hlo_dir=args.hlo_dir, options=args.options)


if __name__ == "__main__":
    main()
