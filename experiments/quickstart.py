"""`python -m experiments quickstart`: the main job on a CPU laptop.

Runs each stage of the pipeline that the library provides and prints what it did, with
timings, into a results table; writes `config.json` and `metrics.json` to a run folder.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from rich.console import Console
from rich.table import Table

from experiments import bench
from experiments.runs import make_run_dir, write_json_atomic


@dataclasses.dataclass(frozen=True)
class Config:
    out: str = dataclasses.field(default="runs", metadata={"help": "folder for the run folder"})
    seed: int = dataclasses.field(default=0, metadata={"help": "PRNG seed"})


def stage_device(config: Config) -> dict[str, Any]:
    """Which device JAX runs on, and a jitted matmul timed by the benchmark harness."""
    x = jax.random.normal(jax.random.key(config.seed), (256, 256))
    rec = bench.time_fn("matmul 256", jax.jit(lambda a: a @ a), x, n_runs=5)
    return {"device": rec["device"]["device_kind"], "backend": rec["device"]["backend"],
            "matmul_256_ms": 1e3 * rec["median_s"], "compile_s": rec["compile_s"]}


STAGES: list[tuple[str, Callable[[Config], dict[str, Any]]]] = [
    ("device and harness check", stage_device),
]


def run(config: Config) -> dict[str, Any]:
    console = Console()
    run_dir = make_run_dir(config.out, "quickstart")
    write_json_atomic(run_dir / "config.json", config)
    results: dict[str, Any] = {}
    table = Table(title="quickstart")
    table.add_column("stage")
    table.add_column("result")
    table.add_column("time (s)", justify="right")
    for name, stage in STAGES:
        with console.status(f"{name} ..."):
            t0 = time.perf_counter()
            out = stage(config)
            dt = time.perf_counter() - t0
        results[name] = {**out, "wall_s": dt}
        table.add_row(name, ", ".join(f"{k}={_short(v)}" for k, v in out.items()), f"{dt:.1f}")
        write_json_atomic(run_dir / "metrics.json", results)
    console.print(table)
    console.print(f"wrote {run_dir / 'config.json'} and {run_dir / 'metrics.json'}")
    return results


def _short(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)
