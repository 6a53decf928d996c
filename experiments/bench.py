"""`python -m experiments bench`: run every benchmark of the project, one JSON each + a table.

Each benchmark module exposes `run(suite, out_dir) -> list[record]` (records from
`experiments.bench_harness.time_fn`, or `bench_harness.skipped(...)` with the reason where it cannot run on this
device) and writes its own JSON; this command runs them in turn, shows progress, and writes
`BENCHMARKS.md`, a Markdown table of every record, to the output folder.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import traceback
from pathlib import Path

from experiments import bench_harness
from experiments.bench_closed_loop import parse_scene_paths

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
    out: str = dataclasses.field(default=str(bench_harness.RESULTS_DIR), metadata={"help": "folder for the JSON files and BENCHMARKS.md"})
    only: tuple[str, ...] = dataclasses.field(default=(), metadata={"help": f"run only these benchmarks, of {sorted(BENCHMARKS)}"})
    table_only: bool = dataclasses.field(default=False, metadata={
        "help": "run nothing: write BENCHMARKS-<suite>.md from the <name>_<suite>.json files already in --out "
                "(e.g. JSON brought back from a GPU machine)"})
    checkpoints: tuple[str, ...] = dataclasses.field(default=(), metadata={
        "help": "closed-loop benchmark: SCENE=PATH armdn checkpoints (default: freshly initialised weights)"})
    hsmm_skills: tuple[str, ...] = dataclasses.field(default=(), metadata={
        "help": "closed-loop benchmark: SCENE=PATH learned skills (skills_<scene>.npz of hsmm-scenes) for its "
                "hsmm rows (skipped without)"})

    def __post_init__(self):
        parse_scene_paths(self.checkpoints, "checkpoints")
        parse_scene_paths(self.hsmm_skills, "hsmm_skills")


def write_table(out: Path, suite: str, records: list[dict], device: dict) -> Path:
    """Write `<out>/BENCHMARKS-<suite>.md`: the device line and one table of every record."""
    path = out / f"BENCHMARKS-{suite}.md"
    path.write_text(f"# Benchmarks ({suite} suite)\n\nDevice: {device['device_kind']} ({device['backend']}, "
                    f"{device['device_count']} device(s)), jax {device['jax']}.\n\n{bench_harness.markdown_table(records)}\n")
    return path


def table_from_json(out: Path, suite: str, names: list[str]) -> Path:
    """BENCHMARKS-<suite>.md from the saved `<name>_<suite>.json` files (ceilings: `ceilings_<backend>.json`)."""
    if suite == "all":
        raise ValueError("table_only: name one suite (cpu or gpu), not all")
    records, devices = [], []
    for name in names:
        path = out / f"{name}_{suite}.json"
        if not path.exists():
            records.append(bench_harness.skipped(f"{name} ({suite})", f"no {path.name} saved"))
            continue
        try:
            doc = json.loads(path.read_text())
            for r in doc["records"]:
                r.setdefault("device", doc["device"])
                if "error" in r:  # a failed case recorded as "error" is read as skipped
                    r["skipped"] = r.pop("error")
                records.append(r)
            devices.append(doc["device"])
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a benchmark JSON ({type(e).__name__}: {e})") from None
    if not devices:
        raise ValueError(f"table_only: no {suite} benchmark JSON in {out}")
    kinds = {d["device_kind"] for d in devices}
    if len(kinds) > 1:
        raise ValueError(f"{out}: the {suite} JSON files come from different devices {sorted(kinds)}")
    return write_table(out, suite, records, devices[0])


def run(config: Config) -> list[dict]:
    unknown = set(config.only) - set(BENCHMARKS)
    if unknown:
        raise ValueError(f"only: unknown benchmark(s) {sorted(unknown)}; choose from {sorted(BENCHMARKS)}")
    out = Path(config.out)
    names = [n for n in BENCHMARKS if not config.only or n in config.only]
    if config.table_only:
        path = table_from_json(out, config.suite, names)
        print(f"wrote {path}")
        return []
    out.mkdir(parents=True, exist_ok=True)
    suites = ("cpu", "gpu") if config.suite == "all" else (config.suite,)
    records: list[dict] = []
    for i, name in enumerate(names):
        for suite in suites:
            print(f"[{i + 1}/{len(names)}] {name} ({suite} suite) ...", flush=True)
            try:
                module = importlib.import_module(BENCHMARKS[name])
                extra = {}
                if name == "closed_loop":
                    extra = {"checkpoints": parse_scene_paths(config.checkpoints, "checkpoints"),
                             "hsmm_skills": parse_scene_paths(config.hsmm_skills, "hsmm_skills")}
                got = module.run(suite, out, **extra)
            except Exception as e:  # one failing benchmark must not lose the others' results
                traceback.print_exc()
                got = [bench_harness.skipped(f"{name} ({suite})", f"{type(e).__name__}: {e}")]
            records.extend(got)
            print(bench_harness.markdown_table(got), flush=True)
    path = write_table(out, config.suite, records, bench_harness.device_info())
    print(f"wrote {path}")
    return records
