"""`python -m experiments bench`: run every benchmark of the project, one JSON each + a table.

Each benchmark module exposes `run(suite, out_dir) -> list[record]` (records from
`experiments.bench.time_fn`, or `bench.skipped(...)` with the reason where it cannot run on this
device) and writes its own JSON; this command runs them in turn, shows progress, and writes
`BENCHMARKS.md`, a Markdown table of every record, to the output folder.
"""

from __future__ import annotations

import dataclasses
import importlib
import traceback
from pathlib import Path

from experiments import bench

BENCHMARKS = {
    "ceilings": "experiments.bench_ceilings",
    "hsmm_kernels": "experiments.bench_hsmm",
    "envs": "experiments.bench_envs",
    "armdn_train_step": "experiments.bench_armdn",
    "closed_loop": "experiments.bench_closed_loop",
}


@dataclasses.dataclass(frozen=True)
class Config:
    suite: str = dataclasses.field(default="cpu", metadata={"help": "which sizes to run", "choices": ("cpu", "gpu", "all")})
    out: str = dataclasses.field(default=str(bench.RESULTS_DIR), metadata={"help": "folder for the JSON files and BENCHMARKS.md"})
    only: tuple[str, ...] = dataclasses.field(default=(), metadata={"help": f"run only these benchmarks, of {sorted(BENCHMARKS)}"})


def run(config: Config) -> list[dict]:
    unknown = set(config.only) - set(BENCHMARKS)
    if unknown:
        raise ValueError(f"only: unknown benchmark(s) {sorted(unknown)}; choose from {sorted(BENCHMARKS)}")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    suites = ("cpu", "gpu") if config.suite == "all" else (config.suite,)
    records: list[dict] = []
    names = [n for n in BENCHMARKS if not config.only or n in config.only]
    for i, name in enumerate(names):
        for suite in suites:
            print(f"[{i + 1}/{len(names)}] {name} ({suite} suite) ...", flush=True)
            try:
                module = importlib.import_module(BENCHMARKS[name])
                got = module.run(suite, out)
            except Exception as e:  # one failing benchmark must not lose the others' results
                traceback.print_exc()
                got = [bench.skipped(f"{name} ({suite})", f"{type(e).__name__}: {e}")]
            records.extend(got)
            print(bench.markdown_table(got), flush=True)
    table = bench.markdown_table(records)
    device = bench.device_info()
    (out / f"BENCHMARKS-{config.suite}.md").write_text(
        f"# Benchmarks ({config.suite} suite)\n\nDevice: {device['device_kind']} ({device['backend']}, "
        f"{device['device_count']} device(s)), jax {device['jax']}.\n\n{table}\n")
    print(f"wrote {out / f'BENCHMARKS-{config.suite}.md'}")
    return records
