"""Benchmark: env-steps/s of the Sawyer scenes by backend and batch size, compile time apart.

    python -m experiments.bench_envs --suite cpu --out experiments/results/bench     # CPU
    python -m experiments.bench_envs --suite gpu --out experiments/results/bench     # on a GPU

An env-step is one control step (`ctrl_dt / sim_dt` = 5 physics steps). Each record times a
jitted `lax.scan` of `n_steps` vmapped `env.step`s over a batch (a moving joint-target sweep
with the gripper closing, so servos, contacts and the block are all exercised), reports
`compile_s` apart, the median over runs, and `env_steps_per_s = batch * n_steps / median`.
The baseline is C MuJoCo (`mujoco.mj_step`, one thread) on the same scene and controls in the
same process; `speedup_vs_c_mujoco` is the ratio of env-steps/s.

Suites: "cpu" = MJX-Warp for batch 1..4096, MJX-JAX at batch 4, C MuJoCo; "gpu" = MJX-JAX for
batch 1..8192 and MJX-Warp for batch >= 512 (a failure is recorded, not fatal), C MuJoCo;
"smoke" = a seconds-long check of the script. Results go to
`<out>/envs_<suite>.json` (experiments/bench_harness.py format).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
from envs.core import TASKS
from experiments.bench_harness import markdown_table, skipped, time_fn, write_json


def _actions(env, n_steps: int) -> np.ndarray:
    """[n_steps, 8]: joint targets sweeping 0.3 rad around home, gripper closing."""
    t = np.arange(n_steps)[:, None] / max(n_steps - 1, 1)
    q = env.home_qpos[:7] + 0.3 * np.sin(2 * np.pi * t) * np.array([1, -1, 1, 1, -1, 1, 1])
    return np.concatenate([q, t], axis=1).astype(np.float32)


def bench_mjx(scene: str, impl: str, batch: int, n_steps: int, n_runs: int, **overrides) -> dict[str, Any]:
    """env-steps/s of `batch` vmapped envs stepping `n_steps` (`overrides`: config fields, e.g. physics)."""
    env = envs.make(scene, impl=impl, max_batch=max(batch, 1), **overrides)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    acts = jnp.asarray(_actions(env, n_steps))

    @jax.jit
    def run(s):
        def body(s, a):
            s = jax.vmap(env.step, in_axes=(0, None))(s, a)
            return s, None
        s, _ = jax.lax.scan(body, s, acts)
        return s.obs["qpos"]

    rec = time_fn(f"{scene} mjx-{impl}", run, states, n_runs=n_runs, n_warmup=1,
                  sizes={"batch": batch, "n_steps": n_steps}, scene=scene, backend=f"mjx-{impl}")
    rec["env_steps_per_s"] = batch * n_steps / rec["median_s"]
    return rec


def bench_c(scene: str, n_steps: int, n_runs: int) -> dict[str, Any]:
    env = envs.make(scene, impl="warp" if jax.default_backend() == "cpu" else "jax", max_batch=1)
    m = env.mj_model
    d = mujoco.MjData(m)
    acts = _actions(env, n_steps)
    n_sub = env.config.n_substeps

    def run():
        mujoco.mj_resetDataKeyframe(m, d, 0)
        for a in acts:
            d.ctrl[:7] = a[:7]
            d.ctrl[7:] = 0.04 * (1 - a[7])
            for _ in range(n_sub):
                mujoco.mj_step(m, d)
        return d.qpos.copy()

    rec = time_fn(f"{scene} C MuJoCo (1 thread)", run, jit=False, n_runs=n_runs, n_warmup=1,
                  sizes={"batch": 1, "n_steps": n_steps}, scene=scene, backend="c-mujoco")
    rec["env_steps_per_s"] = n_steps / rec["median_s"]
    return rec


def run(suite: str = "cpu", out_dir: str | None = None, scenes=TASKS, batches=None) -> list[dict[str, Any]]:
    """Run a suite; write `<out_dir>/envs_<suite>.json`; return the records."""
    if suite not in ("cpu", "gpu", "smoke"):
        raise ValueError(f"suite: expected 'cpu', 'gpu' or 'smoke', got {suite!r}")
    if suite == "gpu":
        sizes = batches or (1, 64, 512, 2048, 4096, 8192)
        plan = [("jax", b, 100) for b in sizes] + [("warp", b, 100) for b in sizes if b >= 512]
    elif suite == "cpu":
        # fewer steps at large batches keep a CPU run within minutes (>= 16k env-steps per timing)
        plan = [("warp", b, max(4, min(20, 16384 // b))) for b in (batches or (1, 16, 256, 1024, 4096))]
        plan += [("jax", 4, 4)]
    else:  # a seconds-long check that the script works
        plan = [("warp", b, 4) for b in (batches or (1, 4))]
    records = []
    for scene in scenes:
        base = bench_c(scene, 50 if suite != "smoke" else 5, n_runs=5 if suite != "smoke" else 2)
        records.append(base)
        print(f"{base['name']}: {base['env_steps_per_s']:.0f} env-steps/s", flush=True)
        for impl, batch, n_steps in plan:
            t0 = time.perf_counter()
            try:
                rec = bench_mjx(scene, impl, batch, n_steps, n_runs=3 if suite != "smoke" else 2)
            except Exception as e:  # e.g. Warp without a usable device: record it, go on
                records.append(dict(skipped(f"{scene} mjx-{impl}", repr(e)[:300], {"batch": batch, "n_steps": n_steps}),
                                    scene=scene, backend=f"mjx-{impl}"))
                print(f"{scene} mjx-{impl} batch {batch}: failed: {e!r}"[:300], flush=True)
                continue
            rec["speedup_vs_c_mujoco"] = rec["env_steps_per_s"] / base["env_steps_per_s"]
            rec["baseline"] = base["name"]
            records.append(rec)
            print(f"{rec['name']} batch {batch}: {rec['env_steps_per_s']:.0f} env-steps/s "
                  f"(compile {rec['compile_s']:.1f} s, x{rec['speedup_vs_c_mujoco']:.2f} vs C; "
                  f"{time.perf_counter() - t0:.0f} s)", flush=True)
    path = write_json(f"envs_{suite}", records, out_dir)
    print(markdown_table(records))
    print(f"wrote {path}")
    return records


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="cpu", choices=("cpu", "gpu", "smoke"))
    p.add_argument("--out", default=None, help="output folder (default experiments/results/bench)")
    p.add_argument("--scenes", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--batches", nargs="+", type=int, default=None, help="override the suite's batch sizes")
    a = p.parse_args(argv)
    run(a.suite, a.out, tuple(a.scenes), tuple(a.batches) if a.batches else None)


if __name__ == "__main__":
    main()
