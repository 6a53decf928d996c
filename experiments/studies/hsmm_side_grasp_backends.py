"""Study: the hsmm plan's side grasps in stacking under MJX's two backends, on one machine.

    python -m experiments.studies.hsmm_side_grasp_backends --episodes 10     # this CPU, ~15 min

On the GPU (MJX's JAX backend) the plan keeps about half of its stacking side grasps, on the
CPU (MJX's Warp backend) nearly all of them. This study runs the same skills in the same
episodes under both backends on one device, so that the backend is the only difference: the
skills are learned once from `--demos` successful random-protocol demonstrations (the default
backend's physics, `hsmm.scenes.learn_skills`), then planned and executed
(`hsmm.scene_planner.evaluate`) in `--episodes` stacking episodes that all ask for a side grasp
(`p_side=1`), the episodes of split(key(seed + 1), n), once per backend in `--backends` and
physics product precision in `--precisions` (`envs.EnvConfig.matmul_precision`; on a GPU
"default" is TF32, "highest" full float32) and solver limit in `--iterations`.
Records per condition (`conditions`) the success (Wilson), the task stages (`envs.stages`)
and the seconds; writes experiments/results/studies/hsmm_side_grasp_backends_<device>.json
after each condition. `--save-skills <file>.npz` writes the skills learned here
(`hsmm.scenes.save_model`), `--skills <file>.npz` runs skills learned elsewhere instead of
learning any (e.g. on another machine: the skills become the same, so the device is the only
difference); the document names the file and its SHA-256.
MJX's JAX backend on a 2-core CPU: keep `--batch` at 10 or below (`envs.core.JAX_ON_CPU_WARNING`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

import envs
from envs import core, data, stages
from experiments import bench_harness
from hsmm import scene_planner
from hsmm import scenes as hsmm_scenes
from lfd_common import stats
from lfd_common.io import file_sha256, write_json_atomic

OUT_DIR = Path(__file__).resolve().parents[1] / "results" / "studies"
BACKENDS = ("warp", "jax")


def side_grasp_env(impl: str, batch: int, matmul_precision: str = "default", iterations: int = 0) -> envs.Env:
    """The stacking scene of the random protocol with every episode asking for a side grasp;
    `iterations` > 0 sets the solver's iteration and line-search limits (0: the model file's)."""
    return envs.make("stack", protocol="random", impl=impl, p_side=1.0, max_batch=batch,
                     matmul_precision=matmul_precision, solver_iterations=iterations, ls_iterations=iterations)


def conditions(backends: Sequence[str], precisions: Sequence[str], iterations: Sequence[int]) -> list[tuple[str, str, int]]:
    """(impl, matmul precision, solver iterations) to run, each once and in order: every
    backend under every precision and limit, but Warp only at "default" (its kernels make no
    XLA products, so a precision would repeat its run)."""
    out = [(i, q, n) for i in backends for q in precisions for n in iterations if i == "jax" or q == "default"]
    return list(dict.fromkeys(out))


def run(episodes: int = 10, batch: int = 10, n_demos: int = 50, seed: int = 0,
        backends: Sequence[str] = BACKENDS, out_dir: Path = OUT_DIR,
        precisions: Sequence[str] = ("default",), iterations: Sequence[int] = (0,),
        skills_path: Path | None = None, save_skills: Path | None = None) -> dict[str, Any]:
    """Learn the skills once (or read them from `skills_path`; `save_skills`: write them there),
    evaluate them under each of `conditions` (the backends, the physics'
    `envs.EnvConfig.matmul_precision` and the solver's iteration limit, also its line-search
    limit; 0: the model file's 5 and 8); the document written after each."""
    if episodes < 1:
        raise ValueError(f"episodes: expected >= 1, got {episodes}")
    if batch < 1:
        raise ValueError(f"batch: expected >= 1, got {batch}")
    if n_demos < 2:
        raise ValueError(f"n_demos: expected >= 2 demonstrations, got {n_demos}")
    bad = [b for b in backends if b not in BACKENDS]
    if bad or not backends:
        raise ValueError(f"backends: expected one or more of {BACKENDS}, got {list(backends)}")
    bad = [q for q in precisions if q not in core.MATMUL_PRECISIONS]
    if bad or not precisions:
        raise ValueError(f"precisions: expected one or more of {core.MATMUL_PRECISIONS}, got {list(precisions)}")
    if not iterations or any(not isinstance(n, int) or n < 0 for n in iterations):
        raise ValueError(f"iterations: expected one or more integers >= 0, got {list(iterations)}")
    if save_skills is not None and Path(save_skills).suffix != ".npz":
        raise ValueError(f"save_skills: expected a .npz file name, got {str(save_skills)!r}")
    if skills_path is not None and save_skills is not None:
        raise ValueError("skills_path, save_skills: give at most one (read skills or learn and write them)")
    given = None
    if skills_path is not None:
        given = hsmm_scenes.load_model(skills_path)  # a ValueError naming the file if it is not one
        if given.scene != "stack":
            raise ValueError(f"skills_path: expected stacking skills, {skills_path} holds {given.scene!r} skills")
    dev = bench_harness.device_info()
    path = out_dir / f"hsmm_side_grasp_backends_{bench_harness.device_tag(dev)}.json"
    out_dir.mkdir(parents=True, exist_ok=True)
    todo = conditions(backends, precisions, iterations)
    t0 = time.perf_counter()
    if given is None:
        demos, _ = data.generate("stack", n_demos, protocol="random", seed=seed, batch=n_demos, only_success=True)
        skills = hsmm_scenes.learn_skills("stack", demos)
        learned = {"n_demos": n_demos, "demo_backend": core.default_impl(),
                   "side_demos": int(np.sum(np.asarray(demos.grasp_mode) == core.SIDE)),
                   "seconds": time.perf_counter() - t0}
        if save_skills is not None:
            hsmm_scenes.save_model(save_skills, skills)
            learned |= {"file": Path(save_skills).name, "sha256": file_sha256(save_skills)}
    else:
        skills = given
        learned = {"file": Path(skills_path).name, "sha256": file_sha256(skills_path), "learned": "elsewhere"}
    doc: dict[str, Any] = {"study": "hsmm_side_grasp_backends", "device": dev,
                           "args": {"episodes": episodes, "batch": batch, "n_demos": n_demos, "seed": seed,
                                    "backends": list(backends), "precisions": list(precisions),
                                    "iterations": list(iterations),
                                    "skills": None if skills_path is None else str(skills_path),
                                    "save_skills": None if save_skills is None else str(save_skills)},
                           "skills": learned,
                           "episodes": f"split(key({seed + 1}), {episodes}), every one a side grasp",
                           "backends": {}}
    keys = jax.random.split(jax.random.key(seed + 1), episodes)
    for impl, precision, n in todo:
        name = (impl + ("" if precision == "default" else f", {precision} matmul precision")
                + ("" if not n else f", {n} solver and line-search iterations"))
        t = time.perf_counter()
        ev = scene_planner.evaluate(side_grasp_env(impl, batch, precision, n), skills, keys, "plan", batch=batch)
        doc["backends"][name] = {"impl": impl, "matmul_precision": precision, "solver_iterations": n,
                                 "success": stats.success_summary(ev.success),
                                 "stages": stages.stage_summary(ev.stages),
                                 "planned_modes": np.bincount(np.asarray(ev.mode), minlength=2).tolist(),
                                 "seconds": time.perf_counter() - t}
        print(f"{name}: side grasps {100 * np.mean(ev.success):.1f}% of {episodes} "
              f"({time.perf_counter() - t:.0f} s); {stages.stage_line(doc['backends'][name]['stages'])}", flush=True)
        write_json_atomic(path, doc)
    print(f"wrote {path}")
    return doc


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--batch", type=int, default=10)
    p.add_argument("--demos", type=int, default=50, help="demonstrations the skills learn from")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=list(BACKENDS))
    p.add_argument("--precisions", nargs="+", default=["default"], choices=list(core.MATMUL_PRECISIONS),
                   help="the physics' float32 product precisions to run each backend under")
    p.add_argument("--iterations", nargs="+", type=int, default=[0],
                   help="the solver's iteration and line-search limits to run each backend under (0: the model file's)")
    p.add_argument("--out", type=Path, default=OUT_DIR)
    p.add_argument("--skills", type=Path, default=None, help="run these skills (.npz, hsmm.scenes.save_model) instead of learning")
    p.add_argument("--save-skills", type=Path, default=None, help="write the skills learned here to this .npz")
    a = p.parse_args(argv)
    run(a.episodes, a.batch, a.demos, a.seed, a.backends, a.out, a.precisions, a.iterations, a.skills, a.save_skills)


if __name__ == "__main__":
    main()
