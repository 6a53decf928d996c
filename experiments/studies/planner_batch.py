"""Study: the hsmm scene planner's program at growing batches (compile, run, LAPACK calls left).

    python -m experiments hsmm-scenes --scenes stack --n-episodes 8 --batch 8 --out runs/skills
    python -m experiments.studies.planner_batch --skills runs/skills/skills_stack.npz --batches 64 250

For each batch B: `hsmm.scene_planner.plan_batch` of B reset states of the scene (`--backend`
physics for the resets), timed as its first call (compile + run) and the median of `--runs`
later calls, and the LAPACK custom calls its compiled program holds, by target. On a 2-core CPU
this program hung at B = 250 while its Gaussians went through `jnp.linalg` (`lfd_common.linalg`
says why); each case is written to the JSON before the next starts, so a hang leaves the cases
before it. Writes experiments/results/studies/planner_batch_<device>.json.
"""

from __future__ import annotations

import argparse
import re
import time
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import bench_harness
from hsmm import scene_planner, scenes
from lfd_common.io import write_json_atomic

OUT_DIR = Path(__file__).resolve().parents[1] / "results" / "studies"


def lapack_calls(hlo_text: str) -> dict[str, int]:
    """{custom-call target: count} of the LAPACK calls in an HLO or StableHLO text."""
    return dict(Counter(re.findall(r'(?:custom_call_target="|custom_call @)(lapack_[a-z0-9_]+)', hlo_text)))


def run(skills: Path, batches: list[int], n_runs: int = 3, backend: str = "auto", out_dir: Path = OUT_DIR) -> dict:
    if not skills.is_file():
        raise ValueError(f"--skills: no skill file at {skills} (`python -m experiments hsmm-scenes` writes one)")
    if not batches or min(batches) < 1:
        raise ValueError(f"--batches: expected positive batch sizes, got {batches}")
    if n_runs < 1:
        raise ValueError(f"--runs: expected >= 1, got {n_runs}")
    model = scenes.load_model(skills)
    device = bench_harness.device_info()
    out = out_dir / f"planner_batch_{device['backend']}.json"
    record = {"study": "planner_batch", "device": device, "skills": str(skills), "scene": model.scene, "cases": []}
    for b in batches:
        env = scene_planner.make_env(model.scene, b, backend, 0.0, "random")
        init = jax.block_until_ready(scene_planner.initial_conditions(env, jax.random.split(jax.random.key(0), b)))
        casc, allowed, rot, static = scene_planner._planner_args(model, env, "plan", 1.0, 1e-2, 0)
        hlo = scene_planner._plan_kernel.lower(casc, allowed, rot, init["frames_A"], init["frames_b"], init["qpos"],
                                               jnp.asarray(init["grasp_mode"], jnp.int32), **static).as_text()
        times = []
        for _ in range(n_runs + 1):
            t0 = time.perf_counter()
            jax.block_until_ready(scene_planner.plan_batch(model, env, init, "plan"))
            times.append(time.perf_counter() - t0)
        case = {"batch": b, "first_call_s": times[0], "median_s": float(np.median(times[1:])), "runs_s": times[1:],
                "plans_per_s": b / float(np.median(times[1:])), "lapack_calls": lapack_calls(hlo)}
        record["cases"].append(case)
        write_json_atomic(out, record)
        print(f"B = {b}: first call {times[0]:.1f} s, then {case['median_s']:.2f} s "
              f"({case['plans_per_s']:.0f} plans/s); LAPACK calls {case['lapack_calls']}", flush=True)
    print(f"wrote {out}")
    return record


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skills", type=Path, required=True, help="a skill file (hsmm.scenes.save_model)")
    parser.add_argument("--batches", type=int, nargs="+", default=[64, 250])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--backend", default="auto", choices=("auto", "jax", "warp"))
    parser.add_argument("--out", type=Path, default=OUT_DIR)
    args = parser.parse_args(argv)
    run(args.skills, args.batches, n_runs=args.runs, backend=args.backend, out_dir=args.out)


if __name__ == "__main__":
    main()
