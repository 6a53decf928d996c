"""Measured ceilings of the device: memory bandwidth and matrix-product rate, through JAX.

The floors quoted by the other benchmarks (operations over the arithmetic rate, bytes over the
bandwidth) use these numbers, measured on the same device:
- bandwidth: a device-to-device copy of a large array (`x + 0` materialised), bytes read plus
  bytes written over the median time;
- fp32 and bf16 matrix products (N x N x N, 2 N^3 operations); fp32 uses the default
  precision (TF32 on Hopper GPUs, as XLA's default dot).
`python -m experiments.bench_ceilings [--out DIR]`
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from experiments import bench_harness


def run(suite: str = "gpu", out_dir=None) -> list[dict]:
    gpu = jax.default_backend() == "gpu"
    n_copy = (1 << 28) if gpu else (1 << 24)   # floats: 1 GiB on the GPU, 64 MiB on the CPU
    n_mm = 8192 if gpu else 1024
    records = []
    x = jax.random.normal(jax.random.key(0), (n_copy,), jnp.float32)
    rec = bench_harness.time_fn("copy (read + write)", jax.jit(lambda a: a * 1.0001), x, n_runs=10, sizes={"floats": n_copy})
    rec["GB_per_s"] = 2 * 4 * n_copy / rec["median_s"] / 1e9
    records.append(rec)
    for dtype in (jnp.float32, jnp.bfloat16):
        a = jax.random.normal(jax.random.key(1), (n_mm, n_mm), dtype)
        b = jax.random.normal(jax.random.key(2), (n_mm, n_mm), dtype)
        rec = bench_harness.time_fn(f"matmul {jnp.dtype(dtype).name}", jax.jit(jnp.matmul), a, b, n_runs=10, sizes={"N": n_mm})
        rec["TFLOP_per_s"] = 2 * n_mm**3 / rec["median_s"] / 1e12
        records.append(rec)
    bench_harness.write_json(f"ceilings_{jax.default_backend()}", records, out_dir)
    return records


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=None)
    for r in run(out_dir=parser.parse_args().out):
        print(r["name"], {k: round(v, 3) for k, v in r.items() if k.endswith("_per_s")}, f"median {1e3 * r['median_s']:.3f} ms")
