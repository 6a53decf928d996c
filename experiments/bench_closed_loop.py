"""Benchmark: closed-loop evaluation throughput (env-steps/s): policy + physics vs physics alone.

    python -m experiments.bench_closed_loop --suite cpu --out experiments/results/bench
    python -m experiments.bench_closed_loop --suite gpu --out experiments/results/bench   # on a GPU

For each scene and batch size it times one jitted program of `horizon` steps of
reset + vmapped (policy -> env.step) (`envs.core.episode` under `jax.vmap`), compile apart:

- "raw MJX": a policy that holds the home joint targets (no computation): the physics limit of
  this design, the baseline of the ratio `fraction_of_raw` = policy throughput / raw throughput;
- "armdn": the auto-conditioned LSTM-MDN policy adapter (3 x 64 LSTM, 5 components, the sweep's
  size; timing does not depend on the weights, so they are freshly initialised unless --checkpoint);
- "plan replay": an open-loop joint-target plan replayed by step index, as an hsmm plan
  retrieved by LQT and turned into joint targets by IK is executed;
- "armdn's actions replayed": each episode replays, open loop from the same reset, the actions
  the armdn policy sent in it: the physics of the closed loop (same states, same contacts)
  without the policy. `fraction_of_same_physics` = armdn / this is the policy's own cost; the
  rest of armdn's gap to "raw MJX" is physics that costs more when the arm moves and touches.

C MuJoCo baseline (CPU, one thread, batch 1): the same armdn policy as a jitted JAX call per
step, then `n_substeps` `mujoco.mj_step`s, and C MuJoCo with fixed targets. Results:
`<out>/closed_loop_<suite>.json` (experiments/bench.py format).
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from experiments.bench import markdown_table, time_fn, write_json

SCENES = ("reach", "pick_place", "stack")


def policies(env, scene: str, checkpoint: str = ""):
    """{name: (Policy, params)} for the three timed policies."""
    import envs
    from armdn import model as M
    from armdn import train as T
    from armdn.policy import make_policy, policy_params
    from experiments.armdn_paper import Hyper, train_config

    home = jnp.concatenate([jnp.asarray(env.home_qpos[:7]), jnp.zeros(1)]).astype(jnp.float32)
    hold = envs.Policy(lambda p, o, k: jnp.zeros((), jnp.int32), lambda p, o, c, k: (p, c))
    if checkpoint:
        state, tcfg = T.restore_checkpoint(checkpoint)
        params = policy_params(state.params, state.norm)
    else:
        tcfg = train_config("ac_lstm_mdn", env.n_phi, Hyper())
        mp = M.init(jax.random.key(0), tcfg.model)
        params = policy_params(mp, M.identity_normalizer(tcfg.model))
    plan = jnp.tile(home, (1024, 1)) + 0.01 * jnp.sin(jnp.arange(1024.0))[:, None]
    return {"raw MJX": (hold, home), "armdn": (make_policy(tcfg.model, how="sample"), params),
            "plan replay": (_replay_policy(), plan)}


def make_run(env, policy, n: int, horizon: int, *, per_env: bool = False, actions: bool = False):
    """jit(params, key) -> (success, final qpos) of `n` episodes (and the actions [n, horizon, 8]
    with `actions`); `per_env`: params has a leading [n] axis, one per episode."""
    from envs.core import episode

    def run(params, key):
        traj = jax.vmap(lambda p, k: episode(env, policy, p, k, horizon), in_axes=(0 if per_env else None, 0))(
            params, jax.random.split(key, n))
        return traj.success[:, -1], traj.final_obs["qpos"], *((traj.action,) if actions else ())

    return jax.jit(run)


def _replay_policy():
    import envs

    return envs.Policy(lambda p, o, k: jnp.zeros((), jnp.int32),
                       lambda p, o, c, k: (p[jnp.minimum(c, p.shape[0] - 1)], c + 1))


def bench_scene(scene: str, impl: str, batch: int, horizon: int, n_runs: int, checkpoint: str = "") -> list[dict]:
    import envs

    env = envs.make(scene, impl=impl, max_batch=batch, horizon=horizon)
    out, key, pols = [], jax.random.key(0), policies(env, scene, checkpoint)
    for name, (pol, params) in pols.items():
        rec = time_fn(f"{scene} {name} mjx-{impl}", make_run(env, pol, batch, horizon), params, key,
                      n_runs=n_runs, n_warmup=1, sizes={"batch": batch, "horizon": horizon}, scene=scene,
                      backend=f"mjx-{impl}", policy=name)
        rec["env_steps_per_s"] = batch * horizon / rec["median_s"]
        out.append(rec)
    # The same physics without the policy: every episode replays the actions armdn sent in it,
    # from the same reset, so the states (contacts included) are those of the closed loop.
    pol, params = pols["armdn"]
    sent = make_run(env, pol, batch, horizon, actions=True)(params, key)[2]
    rec = time_fn(f"{scene} armdn's actions replayed mjx-{impl}", make_run(env, _replay_policy(), batch, horizon,
                  per_env=True), sent, key, n_runs=n_runs, n_warmup=1, sizes={"batch": batch, "horizon": horizon},
                  scene=scene, backend=f"mjx-{impl}", policy="armdn's actions replayed")
    rec["env_steps_per_s"] = batch * horizon / rec["median_s"]
    out.append(rec)
    raw, armdn, replayed = out[0], out[list(pols).index("armdn")], out[-1]
    for r in out[1:]:
        r["fraction_of_raw"] = r["env_steps_per_s"] / raw["env_steps_per_s"]
        r["baseline"] = raw["name"]
    armdn["fraction_of_same_physics"] = armdn["env_steps_per_s"] / replayed["env_steps_per_s"]
    armdn["weights"] = checkpoint or "freshly initialised"
    return out


def bench_c(scene: str, horizon: int, n_runs: int, checkpoint: str = "") -> list[dict]:
    """C MuJoCo, one thread, batch 1: fixed targets, and the armdn policy called per step."""
    import envs

    env = envs.make(scene, impl="warp" if jax.default_backend() == "cpu" else "jax", max_batch=1, horizon=horizon)
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    pol, params = policies(env, scene, checkpoint)["armdn"]
    state = jax.jit(env.reset)(jax.random.key(0))
    obs0 = jax.tree.map(np.asarray, state.obs)
    apply = jax.jit(pol.apply)
    n_sub = env.config.n_substeps
    keys = jax.random.split(jax.random.key(1), horizon)

    def observe():
        return {"qpos": d.qpos[:7].astype(np.float32), "qvel": d.qvel[:7].astype(np.float32),
                "gripper": obs0["gripper"], "ee_pos": d.site_xpos[env.ee_site].astype(np.float32),
                "phi": obs0["phi"], "psi": obs0["psi"]}

    def loop(with_policy: bool):
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        carry = pol.init(params, observe(), keys[0])
        target = np.asarray(env.home_qpos[:7])
        for t in range(horizon):
            if with_policy:
                action, carry = apply(params, observe(), carry, keys[t])
                target = np.asarray(action[:7])
            d.ctrl[:7] = target
            for _ in range(n_sub):
                mujoco.mj_step(m, d)
        return d.qpos.copy()

    recs = []
    for name, wp in (("C MuJoCo fixed targets", False), ("C MuJoCo + armdn (jitted JAX per step)", True)):
        rec = time_fn(f"{scene} {name}", lambda: loop(wp), jit=False, n_runs=n_runs, n_warmup=1,
                      sizes={"batch": 1, "horizon": horizon}, scene=scene, backend="c-mujoco", policy=name)
        rec["env_steps_per_s"] = horizon / rec["median_s"]
        recs.append(rec)
    return recs


def run(suite: str = "cpu", out_dir: str | None = None, scenes=SCENES, batches=None, checkpoint: str = "") -> list[dict]:
    if suite not in ("cpu", "gpu", "smoke"):
        raise ValueError(f"suite: expected 'cpu', 'gpu' or 'smoke', got {suite!r}")
    if suite == "gpu":
        plan = [("jax", b, 100) for b in (batches or (1, 64, 512, 2048, 8192))]
    elif suite == "cpu":
        plan = [("warp", b, 50) for b in (batches or (1, 64, 512))]
    else:
        plan = [("warp", b, 5) for b in (batches or (2,))]
    n_runs = 2 if suite == "smoke" else 3
    records: list[dict[str, Any]] = []
    for scene in scenes:
        records += bench_c(scene, 50 if suite != "smoke" else 5, n_runs, checkpoint)
        for impl, batch, horizon in plan:
            t0 = time.perf_counter()
            recs = bench_scene(scene, impl, batch, horizon, n_runs, checkpoint)
            records += recs
            same = next(r["fraction_of_same_physics"] for r in recs if "fraction_of_same_physics" in r)
            print(f"{scene} mjx-{impl} batch {batch}: " + ", ".join(
                f"{r['policy']} {r['env_steps_per_s']:.0f}/s" + (f" ({100 * r['fraction_of_raw']:.0f}% of raw)"
                                                                   if "fraction_of_raw" in r else "")
                for r in recs) + f"; armdn {100 * same:.0f}% of its own actions replayed "
                f"[{time.perf_counter() - t0:.0f} s]", flush=True)
            write_json(f"closed_loop_{suite}", records, out_dir)  # a run cut short keeps what it measured
    path = write_json(f"closed_loop_{suite}", records, out_dir)
    print(markdown_table(records))
    print(f"wrote {path}")
    return records


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="cpu", choices=("cpu", "gpu", "smoke"))
    p.add_argument("--out", default=None, help="output folder (default experiments/results/bench)")
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    p.add_argument("--batches", nargs="+", type=int, default=None, help="override the suite's batch sizes")
    p.add_argument("--checkpoint", default="", help="an armdn checkpoint (default: freshly initialised weights)")
    a = p.parse_args(argv)
    run(a.suite, a.out, tuple(a.scenes), tuple(a.batches) if a.batches else None, a.checkpoint)


if __name__ == "__main__":
    main()
