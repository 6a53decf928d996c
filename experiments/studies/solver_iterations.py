"""Study: constraint-solver iterations of the closed-loop benchmark's episodes, counted in C MuJoCo.

    python -m experiments.studies.solver_iterations --scene pick_place --checkpoint CKPT \
        --skills skills_pick_place.npz [--episodes 64 --horizon 100]

The closed-loop benchmark (`experiments.bench_closed_loop`) finds armdn, the replay of armdn's
own actions and the replay of the hsmm plan all at about 60% of the raw MJX throughput (the arm
holding its home targets), so the gap is the physics. This study counts what the physics does
in those very episodes (the benchmark's reset keys, `episode_keys`): it takes the actions each
row sends (the home targets; armdn's, from its closed loop on MJX-Warp; the hsmm plans), replays
them from the same reset state in C MuJoCo with the scene's solver settings (islands off: MJX
solves the whole system at once) and records `solver_niter` after every physics step.

Under `jax.vmap`, MJX-JAX's solver `while_loop` runs until the last episode of the batch has
converged, so a batch pays, per physics step, the largest iteration count of its episodes: the
study reports that batch maximum (over the episodes given) next to the per-episode mean, and the
share of steps that stop at the iteration limit. C MuJoCo solves in float64, MJX in float32:
the counts are those of the same algorithm (Newton, same tolerance and limit), not MJX's own.
Writes `experiments/results/studies/solver_iterations_<scene>.json`.
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import jax
import mujoco
import numpy as np

import envs
from envs import sawyer
from envs.run import run_episodes
from experiments import bench_closed_loop
from hsmm import scenes

OUT = Path(__file__).resolve().parents[1] / "results" / "studies"


def row_actions(env, keys, checkpoint: str = "", skills: str = "") -> dict[str, np.ndarray]:
    """{row: actions [n, horizon, 8]} for the benchmark's rows in the episodes of `keys`."""
    n, horizon = int(keys.shape[0]), int(env.config.horizon)
    _, home = bench_closed_loop.hold_policy(env)
    pol, params, _ = bench_closed_loop.armdn_policy(env, checkpoint)
    rows = {"raw MJX": np.broadcast_to(np.asarray(home), (n, horizon, 8)),
            "armdn": np.asarray(run_episodes(env, pol, params, keys, horizon).action)}
    if skills:  # the benchmark's planning (in chunks on the CPU)
        rows["hsmm plan"] = np.asarray(bench_closed_loop.hsmm_plans(env, scenes.load_model(skills), keys, n_runs=1)[1])
    return rows


def reset_states(env, keys) -> tuple[np.ndarray, np.ndarray]:
    """(qpos [n, nq], qvel [n, nv]) of each episode's reset (`envs.run.episode`'s reset key)."""
    s = jax.jit(jax.vmap(lambda k: env.reset(jax.random.split(k, 3)[0])))(keys)
    return np.asarray(s.data.qpos, np.float64), np.asarray(s.data.qvel, np.float64)


def ctrl_of(env, action: np.ndarray) -> np.ndarray:
    """`Env.action_to_ctrl` in numpy: clipped joint targets, both fingers at FINGER_OPEN (1 - g)."""
    f = sawyer.FINGER_OPEN * (1.0 - np.clip(action[7], 0.0, 1.0))
    return np.concatenate([np.clip(action[:7], env.ctrl_lo, env.ctrl_hi), [f, f]])


def count_iterations(env, qpos: np.ndarray, qvel: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """[n, horizon * n_substeps] C MuJoCo solver iterations of each physics step of each episode."""
    m = copy.copy(env.mj_model)  # the env's model stays as it is
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
    d = mujoco.MjData(m)
    n, horizon = actions.shape[:2]
    sub = int(env.config.n_substeps)
    out = np.zeros((n, horizon * sub), np.int32)
    for i in range(n):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = qpos[i], qvel[i]
        mujoco.mj_forward(m, d)
        for t in range(horizon):
            d.ctrl[:] = ctrl_of(env, actions[i, t])
            for s in range(sub):
                mujoco.mj_step(m, d)
                out[i, t * sub + s] = d.solver_niter[0]
    return out


def summary(iters: np.ndarray, limit: int) -> dict:
    """Iterations [n episodes, physics steps] -> the episode mean, the batch maximum per step
    (averaged over steps; also for the first 1, 8, 64, ... episodes as batches) and the shares
    of steps at the limit."""
    sizes = [b for b in (1, 8, 64, 512, 4096) if b < iters.shape[0]] + [iters.shape[0]]
    return {"mean_per_episode_step": float(iters.mean()), "batch_max_per_step": float(iters.max(0).mean()),
            "batch_max_by_batch_size": {str(b): float(iters[:b].max(0).mean()) for b in sizes},
            "share_at_limit": float(np.mean(iters >= limit)),
            "batch_share_at_limit": float(np.mean(iters.max(0) >= limit))}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", required=True, choices=envs.TASKS)
    p.add_argument("--checkpoint", default="", help="the scene's armdn checkpoint (default: fresh weights)")
    p.add_argument("--skills", default="", help="the scene's hsmm skills (skills_<scene>.npz); no hsmm row without")
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--horizon", type=int, default=100)
    a = p.parse_args(argv)
    if a.episodes < 1 or a.horizon < 1:
        p.error(f"--episodes, --horizon: expected >= 1, got {a.episodes}, {a.horizon}")
    if a.skills and a.scene not in envs.core.MANIPULATION:
        p.error(f"--skills: the hsmm skills exist for {envs.core.MANIPULATION}, not {a.scene}")
    env = envs.make(a.scene, impl="warp", max_batch=a.episodes, horizon=a.horizon)
    keys = bench_closed_loop.episode_keys(a.episodes)
    qpos, qvel = reset_states(env, keys)
    limit = int(env.mj_model.opt.iterations)
    res = {"scene": a.scene, "episodes": a.episodes, "horizon": a.horizon, "n_substeps": int(env.config.n_substeps),
           "iteration_limit": limit, "tolerance": float(env.mj_model.opt.tolerance),
           "checkpoint": a.checkpoint or "freshly initialised", "skills": a.skills or None, "rows": {}}
    for row, acts in row_actions(env, keys, a.checkpoint, a.skills).items():
        res["rows"][row] = s = summary(count_iterations(env, qpos, qvel, acts), limit)
        print(f"{a.scene} {row}: {s['mean_per_episode_step']:.2f} iterations per physics step (episode mean), "
              f"{s['batch_max_per_step']:.2f} batch maximum (by batch size: " + ", ".join(
                  f"{b}: {v:.2f}" for b, v in s["batch_max_by_batch_size"].items()) + f"); at the limit of {limit}: {100 * s['share_at_limit']:.0f}% "
              f"of episode steps, {100 * s['batch_share_at_limit']:.0f}% of batch steps", flush=True)
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"solver_iterations_{a.scene}.json"
    path.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
