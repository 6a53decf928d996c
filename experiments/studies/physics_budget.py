"""Study: what the contact scenes' physics can shed, measured against what the experiments need.

    python -m experiments.studies.physics_budget --scenes pick_place stack --episodes 200     # CPU
    python -m experiments.studies.physics_budget --episodes 1000 --speed true                 # a GPU

For each candidate physics setting (`CANDIDATES`: `envs.EnvConfig`'s sim_dt, solver_iterations,
ls_iterations, solver_tolerance, joint_friction and matmul_precision; "reference" is the model
file's, which every result of the project uses) and scene it measures:

* fidelity: the scripted expert's success on `--episodes` episodes of the random protocol
  (target change on; Wilson interval), and the state difference to C MuJoCo: the first
  `--replay` of those demonstrations, their actions replayed from the same reset state in C
  MuJoCo (float64) with the reference settings, the largest block-position and arm-joint gap
  over each demonstration (median and maximum over demonstrations);
* with `--hsmm-episodes N`: the TP-HSMM plan's success (`hsmm.scene_planner.evaluate`,
  replanned when the target moves, `--hsmm-batch` episodes at a time) on N episodes of the
  candidate's physics, the skills learned
  once per scene from the first 50 reference demonstrations (`hsmm.scenes.learn_skills`);
* the solver's work: C MuJoCo's iteration count per physics step on those replays with the
  candidate's settings (islands off, as MJX solves), the episode mean and the maximum over the
  replayed episodes, which a vmapped batch pays;
* with `--speed true` (on a GPU): env-steps/s of the scene at each of `--speed-batches` (1024
  and 8192) (`experiments.bench_envs.bench_mjx`, the same moving-arm sweep as `envs_gpu.json`)
  and, unless `--speed-expert false`, of the expert's closed loop, compile time apart; name
  "reference" among the candidates to have it in the same process.

Writes `experiments/results/studies/physics_budget_<device>.json` after every stage (an
interrupted run keeps what it finished); the candidates of an earlier run on the same kind of
device that this run does not name are kept, each with the arguments it ran with, and so are
the scenes of a named candidate that this run does not measure. With
`--speed-only true` the fidelity runs are skipped and the file is
`physics_budget_<device>_speed.json`, so that a speed-only run never replaces measured fidelity.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path
from typing import Any

import jax
import mujoco
import numpy as np

import envs
from envs import data, expert, sawyer
from envs.core import apply_physics
from experiments import logs
from experiments.bench_envs import bench_mjx
from experiments.bench_harness import device_info, device_tag, time_fn
from experiments.cli import parse_bool
from experiments.studies.solver_iterations import ctrl_of
from hsmm import scene_planner
from hsmm import scenes as hsmm_scenes
from lfd_common import stats
from lfd_common.io import write_json_atomic

OUT = Path(__file__).resolve().parents[1] / "results" / "studies"

CANDIDATES: dict[str, dict[str, Any]] = {
    "reference": {},
    "tolerance 1e-6": {"solver_tolerance": 1e-6},
    "3 solver iterations": {"solver_iterations": 3},
    "4 line-search iterations": {"ls_iterations": 4},
    "no joint friction": {"joint_friction": 0.0},
    "3 physics steps per control step": {"sim_dt": 0.025 / 3},
    "2 physics steps per control step": {"sim_dt": 0.0125},
    "solver limits": {"solver_tolerance": 1e-6, "solver_iterations": 3, "ls_iterations": 4},
    "solver limits, no joint friction": {"solver_tolerance": 1e-6, "solver_iterations": 3, "ls_iterations": 4,
                                         "joint_friction": 0.0},
    "3 physics steps, solver limits, no joint friction": envs.PHYSICS["fast"],
    "2 physics steps, solver limits, no joint friction": envs.PHYSICS["fastest"],
    # The same physics with its matrix products in full float32 (on a GPU, instead of TF32).
    "full float32 matmuls": {"matmul_precision": "highest"},
    "2 physics steps, solver limits, no joint friction, full float32 matmuls": {**envs.PHYSICS["fastest"],
                                                                                "matmul_precision": "highest"},
}


def replay_in_c(m: mujoco.MjModel, env, demo: dict[str, np.ndarray], i: int) -> tuple[np.ndarray, np.ndarray]:
    """(qpos [length, nq] before each action, solver iterations [length * substeps]) of
    demonstration i's actions replayed in C MuJoCo model `m` from the demonstration's first
    state (at rest), `env.config.ctrl_dt` per action."""
    m = copy.copy(m)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
    d = mujoco.MjData(m)
    length = int(demo["length"][i])
    sub = max(1, int(round(env.config.ctrl_dt / m.opt.timestep)))
    d.qpos[:] = demo["sim_qpos"][i, 0]
    mujoco.mj_forward(m, d)
    qpos, iters = np.zeros((length, m.nq)), np.zeros(length * sub, np.int32)
    for t in range(length):
        qpos[t] = d.qpos
        d.ctrl[:] = ctrl_of(env, demo["action"][i, t])
        for s in range(sub):
            mujoco.mj_step(m, d)
            iters[t * sub + s] = d.solver_niter[0]
    return qpos, iters


def study_env(scene: str, batch: int, overrides: dict[str, Any]):
    """The scene under the random protocol, the target moved in every pick_place episode (stack
    has no target move), with the candidate's physics `overrides`."""
    change = {} if scene == "stack" else {"goal_change_prob": 1.0}
    return envs.make(scene, protocol="random", max_batch=batch, **change, **overrides)


def fidelity(scene: str, overrides: dict[str, Any], episodes: int, replay: int, batch: int, seed: int) -> dict[str, Any]:
    """The expert's success and the gap to reference C MuJoCo under `overrides` (module docstring)."""
    env = study_env(scene, batch, overrides)
    key, success, first = jax.random.key(seed), [], None
    t0 = time.perf_counter()
    for _ in range(-(-episodes // batch)):
        key, sub = jax.random.split(key)
        demo = expert.to_numpy(expert.demonstrations(env, sub, batch))
        success.append(demo["success"])
        first = demo if first is None else first
    expert_s = time.perf_counter() - t0
    success = np.concatenate(success)[:episodes]
    reference = apply_physics(sawyer.load_model(scene), envs.default_config(scene))
    cand = env.mj_model
    free = np.flatnonzero(cand.jnt_type == mujoco.mjtJoint.mjJNT_FREE)
    block = (cand.jnt_qposadr[free][:, None] + np.arange(3)).ravel()  # every block's position
    arm = env.arm_qadr
    gaps_block, gaps_arm, iters = [], [], []
    for i in range(min(replay, len(first["length"]))):
        q_ref, _ = replay_in_c(reference, env, first, i)
        _, it = replay_in_c(cand, env, first, i)
        q_env = first["sim_qpos"][i, : len(q_ref)]
        gaps_block.append(np.abs(q_env[:, block] - q_ref[:, block]).max())
        gaps_arm.append(np.abs(q_env[:, arm] - q_ref[:, arm]).max())
        iters.append(it)
    longest = max(len(x) for x in iters)
    padded = np.stack([np.pad(x, (0, longest - len(x))) for x in iters])
    return {"expert_success": stats.success_summary(success),
            "expert_seconds": expert_s,
            "gap_to_c_mujoco": {"n_demos": len(gaps_block),
                                "block_m_median": float(np.median(gaps_block)), "block_m_max": float(np.max(gaps_block)),
                                "arm_rad_median": float(np.median(gaps_arm)), "arm_rad_max": float(np.max(gaps_arm))},
            "c_solver_iterations": {"limit": int(cand.opt.iterations),
                                    "mean_per_step": float(np.concatenate(iters).mean()),
                                    "batch_max_per_step": float(padded.max(0).mean())},
            "n_substeps": int(env.config.n_substeps), "backend": env.impl}


def reference_skills(scene: str, n_demos: int = 50, seed: int = 0):
    """TP-HSMM skills of `scene` learned from `n_demos` successful reference-physics demonstrations."""
    demos, _ = data.generate(scene, n_demos, protocol="random", seed=seed, batch=n_demos, only_success=True,
                             goal_change_prob=1.0 if scene != "stack" else -1.0)
    return hsmm_scenes.learn_skills(scene, demos)


def hsmm_success(scene: str, overrides: dict[str, Any], skills, episodes: int, batch: int, seed: int) -> dict[str, Any]:
    """The hsmm plan's success on `episodes` random-protocol episodes under `overrides`."""
    keys = jax.random.split(jax.random.key(seed + 1), episodes)
    return stats.success_summary(scene_planner.evaluate(study_env(scene, batch, overrides), skills, keys, "plan",
                                                        batch=batch).success)


def expert_speed(scene: str, overrides: dict[str, Any], batch: int, n_runs: int = 3) -> dict[str, Any]:
    """env-steps/s of the expert's closed loop (plan, IK, physics) at `batch`, compile apart."""
    env = study_env(scene, batch, overrides)
    rec = time_fn(f"{scene} expert", lambda k: expert.demonstrations(env, k, batch).qpos, jax.random.key(0),
                  n_runs=n_runs, n_warmup=1, jit=False,
                  sizes={"batch": batch, "horizon": int(env.config.horizon)})
    rec["env_steps_per_s"] = batch * int(env.config.horizon) / rec["median_s"]
    return rec


def kept_scenes(previous: dict[str, Any] | None, overrides: dict[str, Any], scenes: list[str]) -> dict[str, Any]:
    """The scenes of a candidate's earlier row that this run does not measure, each with the
    arguments it ran with; {} when there is no earlier row or its overrides were others."""
    if not previous or previous.get("overrides") != overrides:
        return {}
    return {sc: {**r, "args": r.get("args", previous.get("args"))} for sc, r in previous.get("scenes", {}).items()
            if sc not in scenes}


def previous_candidates(path: Path, device: dict[str, Any]) -> dict[str, Any]:
    """The candidates of an earlier run in `path` on the same kind of device under the same
    default matmul precision (a file that names none ran under JAX's default, None), each with
    the arguments it ran with (a rerun replaces the candidates it names and keeps the others);
    {} when there is no such file or it cannot be read."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    before = doc.get("device", {})
    if (before.get("device_kind") != device["device_kind"]
            or before.get("default_matmul_precision") != device.get("default_matmul_precision")):
        return {}
    return {name: {**row, "args": row.get("args", doc.get("args"))} for name, row in doc.get("candidates", {}).items()}


def main(argv=None) -> dict[str, Any]:
    """The command line; MJX-Warp's solver-limit warnings counted and reported once (`experiments.logs`)."""
    logs.quiet_third_party()
    with logs.filtering() as stdout_filter:
        res = study(argv)
        hits = stdout_filter.take()
    if hits:
        print(logs.describe(hits, "physics_budget"))
    return res


def study(argv=None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", nargs="+", default=["pick_place", "stack"], choices=envs.core.MANIPULATION)
    p.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES))
    p.add_argument("--episodes", type=int, default=200, help="expert episodes per scene and candidate")
    p.add_argument("--replay", type=int, default=8, help="demonstrations replayed in C MuJoCo")
    p.add_argument("--batch", type=int, default=200, help="expert episodes simulated together")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hsmm-episodes", type=int, default=0, help="episodes of the hsmm plan per candidate (0: none)")
    p.add_argument("--hsmm-batch", type=int, default=100,
                   help="hsmm episodes simulated together (on the CPU's MJX-Warp, a batch of 200 replanned episodes once stalled)")
    p.add_argument("--speed", type=parse_bool, default=False, help="also time the scenes (a GPU)")
    p.add_argument("--speed-batches", type=int, nargs="+", default=[1024, 8192], help="batches timed with --speed")
    p.add_argument("--speed-expert", type=parse_bool, default=True,
                   help="with --speed: time the expert's closed loop too, not only the sweep")
    p.add_argument("--speed-only", type=parse_bool, default=False,
                   help="time the scenes only (implies --speed), no fidelity; writes physics_budget_<device>_speed.json")
    p.add_argument("--backend", default="auto", choices=("auto", "jax", "warp"),
                   help="MJX backend of the fidelity and hsmm rows (auto: Warp on CPUs, JAX on GPUs); the speed rows "
                        "always run the JAX backend. Other than auto, the file's name ends in it. JAX on a "
                        "2-core CPU: keep --batch small (10 ran; 100 hung, `envs.core.JAX_ON_CPU_WARNING`)")
    p.add_argument("--out", default=str(OUT))
    a = p.parse_args(argv)
    if a.episodes < 1 or a.replay < 1 or a.batch < 1 or a.hsmm_episodes < 0 or a.hsmm_batch < 1:
        p.error(f"--episodes, --replay, --batch, --hsmm-episodes, --hsmm-batch: expected >= 1, >= 1, >= 1, >= 0, >= 1, "
                f"got {a.episodes}, {a.replay}, {a.batch}, {a.hsmm_episodes}, {a.hsmm_batch}")
    if min(a.speed_batches) < 1:
        p.error(f"--speed-batches: expected batches >= 1, got {a.speed_batches}")
    a.speed = a.speed or a.speed_only
    dev = device_info()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = device_tag(dev)
    backend = "" if a.backend == "auto" else f"_{a.backend}"
    path = out / f"physics_budget_{tag}{backend}{'_speed' if a.speed_only else ''}.json"
    impl = {} if a.backend == "auto" else {"impl": a.backend}
    res: dict[str, Any] = {"device": dev, "args": vars(a), "candidates": previous_candidates(path, dev)}
    skills = {scene: reference_skills(scene) for scene in a.scenes} if a.hsmm_episodes and not a.speed_only else {}
    clock = time.perf_counter()

    def saved(stage: str) -> None:
        """Write the file after every stage, so a run stopped at a time limit keeps what it finished."""
        write_json_atomic(path, res)
        print(f"  {stage}: done at {time.perf_counter() - clock:.0f} s", flush=True)

    for name in a.candidates:
        ov = CANDIDATES[name]
        res["candidates"][name] = row = {"overrides": ov, "args": vars(a),
                                         "scenes": kept_scenes(res["candidates"].get(name), ov, a.scenes)}
        for scene in a.scenes:
            row["scenes"][scene] = r = {} if a.speed_only else fidelity(scene, {**ov, **impl}, a.episodes, a.replay,
                                                                        a.batch, a.seed)
            if not a.speed_only:
                saved(f"{name}, {scene}, fidelity")
            if skills:
                r["hsmm_plan_success"] = hsmm_success(scene, {**ov, **impl}, skills[scene], a.hsmm_episodes,
                                                      min(a.hsmm_batch, a.hsmm_episodes), a.seed)
                saved(f"{name}, {scene}, hsmm plan")
            if a.speed:
                r["speed"] = {}
                for b in a.speed_batches:
                    r["speed"][str(b)] = {"sweep": bench_mjx(scene, "jax", b, 100, 5, **ov)["env_steps_per_s"]}
                    saved(f"{name}, {scene}, sweep at batch {b}")
                    if a.speed_expert:
                        r["speed"][str(b)]["expert"] = expert_speed(scene, ov, b)["env_steps_per_s"]
                        saved(f"{name}, {scene}, expert at batch {b}")
            if a.speed_only:
                print(f"{name:34s} {scene:10s} speed {r['speed']}", flush=True)
                continue
            e, g, it = r["expert_success"], r["gap_to_c_mujoco"], r["c_solver_iterations"]
            print(f"{name:34s} {scene:10s} expert {100 * e['rate']:5.1f}% [{100 * e['ci95'][0]:.1f}, "
                  f"{100 * e['ci95'][1]:.1f}]  gap to C MuJoCo: block {1e3 * g['block_m_median']:.2f} mm median "
                  f"({1e3 * g['block_m_max']:.2f} max), arm {g['arm_rad_median']:.2e} rad  C iterations "
                  f"{it['mean_per_step']:.2f} mean, {it['batch_max_per_step']:.2f} batch max"
                  + (f"  hsmm plan {100 * r['hsmm_plan_success']['rate']:.1f}%" if skills else "")
                  + (f"  speed {r['speed']}" if a.speed else ""), flush=True)
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
