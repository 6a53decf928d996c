"""Benchmark: closed-loop evaluation throughput (env-steps/s): policy + physics vs physics alone.

    python -m experiments.bench_closed_loop --suite cpu
    python -m experiments.bench_closed_loop --suite gpu --checkpoints pick_place=CKPT ... \
        --hsmm-skills pick_place=skills_pick_place.npz stack=skills_stack.npz [--resume]

For each scene and batch size (gpu: 1, 64, 1024, 8192; cpu: 1, 64, 512) it times one jitted
program of `horizon` steps of reset + (policy -> env.step) per episode (`envs.run.run_episodes`),
compile apart. Episode i is the same episode at every batch size (`episode_keys`).

- "raw MJX": the home joint targets held (no computation): the physics limit of this design,
  the baseline of `fraction_of_raw` = throughput / raw throughput;
- "armdn": the auto-conditioned LSTM-MDN policy adapter, sampling, with the scene's checkpoint
  (`--checkpoints`) or fresh weights (3 x 64 LSTM, 5 components, the sweep's size);
- "armdn's actions replayed": each episode replays, open loop from the same reset, the actions
  armdn sent in it: the closed loop's physics (same states, same contacts) without the policy.
  `fraction_of_same_physics` = armdn / this is the policy's own cost; the rest of armdn's gap
  to raw MJX is physics that costs more when the arm moves and touches;
- "hsmm plan replayed" (pick_place, stack; skills from `--hsmm-skills`): the sequenced TP-HSMM
  plan of each episode (cascade + modified Viterbi + LQT + IK, `hsmm.scene_planner.plan_batch`)
  replayed by step index, in the same replay program; the planning itself is timed apart, once
  per scene at the largest batch ("hsmm plan: ...", plans/s).

C MuJoCo baseline (CPU, one thread, batch 1): the same armdn policy as a jitted JAX call per
step, then `n_substeps` `mujoco.mj_step`s, and C MuJoCo with fixed targets. Results:
`<out>/closed_loop_<suite>.json` (experiments/bench_harness.py format), rewritten after every case;
`--resume` keeps the cases already there (same device kind) and runs the others, so a long
suite can be run in pieces.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import envs
import hsmm.scenes
from armdn import model
from armdn.checkpoint import restore_checkpoint
from armdn.policy import make_policy, policy_params
from armdn.scenes import Hyper, train_config
from envs.core import MANIPULATION, TASKS, replay_policy
from envs.run import run_episodes
from experiments.bench_harness import RESULTS_DIR, device_info, markdown_table, skipped, time_fn, write_json
from hsmm import scene_planner

SUITES = {  # suite -> (MJX backend, batch sizes, horizon)
    "gpu": ("jax", (1, 64, 1024, 8192), 100),
    "cpu": ("warp", (1, 64, 512), 50),
    "smoke": ("warp", (2,), 5),
}


def parse_scene_paths(items, what: str) -> dict[str, str]:
    """["reach=PATH", ...] -> {"reach": "PATH"}; ValueError for a malformed item or unknown scene."""
    out = {}
    for item in items or ():
        scene, sep, path = str(item).partition("=")
        if not sep or scene not in TASKS or not path:
            raise ValueError(f"{what}: expected SCENE=PATH with SCENE one of {TASKS}, got {item!r}")
        out[scene] = path
    return out


def hold_policy(env):
    """The raw-physics policy: the home joint targets, gripper open, every step (no computation)."""
    home = jnp.concatenate([jnp.asarray(env.home_qpos[:7]), jnp.zeros(1)]).astype(jnp.float32)
    return envs.Policy(lambda p, o, k: jnp.zeros((), jnp.int32), lambda p, o, c, k: (p, c)), home


def armdn_policy(env, checkpoint: str = ""):
    """(Policy, params, weights): the auto-conditioned LSTM-MDN policy adapter, sampling, from a
    checkpoint of this scene, or freshly initialised (3 x 64 LSTM, 5 components, the sweep's size)."""
    if checkpoint:
        state, tcfg = restore_checkpoint(checkpoint)
        if tcfg.model.n_phi != env.n_phi:
            raise ValueError(f"checkpoint {checkpoint}: a model with n_phi = {tcfg.model.n_phi}, the {env.name} "
                             f"scene has n_phi = {env.n_phi} (a checkpoint of another scene?)")
        params = policy_params(state.params, state.norm)
    else:
        tcfg = train_config("ac_lstm_mdn", env.name, Hyper())
        params = policy_params(model.init(jax.random.key(0), tcfg.model), model.identity_normalizer(tcfg.model))
    return make_policy(tcfg.model, how="sample"), params, checkpoint or "freshly initialised"


def episode_keys(n: int, seed: int = 0) -> jax.Array:
    """[n] episode keys: episode i of every batch size is the same episode (the first n of 8192)."""
    return jax.random.split(jax.random.key(seed), max(n, 8192))[:n]


# On the CPU, XLA never returned (idle, no error) from one plan_batch of 512 episodes; 64 at a
# time works (hsmm-scenes also plans in chunks of 64 there). The GPU plans 8192 at once.
CPU_PLAN_CHUNK = 64


def hsmm_plans(env, model, keys: jax.Array, n_runs: int) -> tuple[dict, jax.Array]:
    """Time the hsmm planner for the episodes of `keys` and return (record, actions [n, horizon, 8]).

    What is timed: the batched `hsmm.scene_planner.plan_batch` (cascade + modified Viterbi
    per grasp mode, LQT, grasp orientation, IK over the episode's steps) from the reset states of
    the episodes (`envs.run.episode`'s reset key), the step before the plan is replayed; on the
    CPU for the first CPU_PLAN_CHUNK episodes (the batch is planned in such chunks)."""
    init = scene_planner.initial_conditions(env, jax.vmap(lambda k: jax.random.split(k, 3)[0])(keys))
    n = int(keys.shape[0])
    chunk = min(n, CPU_PLAN_CHUNK) if jax.default_backend() == "cpu" else n
    part = lambda lo: jax.tree.map(lambda a: a[lo:lo + chunk], init)  # noqa: E731
    first = part(0)
    rec = time_fn(f"{env.name} hsmm plan: cascade + Viterbi + LQT + IK",
                  lambda: scene_planner.plan_batch(model, env, first).actions, n_runs=n_runs, n_warmup=1,
                  sizes={"batch": chunk, "plan_T": scene_planner.plan_horizon(model),
                         "horizon": int(env.config.horizon)},
                  scene=env.name, backend="jax", policy="hsmm plan (planning)")
    rec["plans_per_s"] = chunk / rec["median_s"]
    acts = [scene_planner.plan_batch(model, env, part(lo)).actions for lo in range(0, n - n % chunk, chunk)]
    if n % chunk:  # the last, partial chunk padded to the compiled size
        tail = jax.tree.map(lambda a: jnp.concatenate([a[n - n % chunk:], a[:chunk - n % chunk]]), init)
        acts.append(scene_planner.plan_batch(model, env, tail).actions[:n % chunk])
    return rec, jnp.concatenate(acts)


def bench_scene(env, batch: int, horizon: int, n_runs: int, armdn, plan_actions=None, hsmm_reason: str = "") -> list[dict]:
    """One scene at one batch size: raw MJX, armdn in the loop, and the replays (same program).

    armdn: (Policy, params, weights) from `armdn_policy`; plan_actions: the hsmm plans [>= batch,
    horizon, 8] of the first episodes, or None (then the hsmm row is skipped with `hsmm_reason`)."""
    scene, backend = env.name, f"mjx-{env.impl}"
    keys = episode_keys(batch)
    sizes = {"batch": batch, "horizon": horizon}

    def timed(name, policy, params, params_axis=None):
        # the program timed: the episodes, reduced to their final success and joint positions
        fn = jax.jit(lambda p, k: (lambda t: (t.success[:, -1], t.final_obs["qpos"]))(
            run_episodes(env, policy, p, k, horizon, params_axis=params_axis)))
        rec = time_fn(f"{scene} {name} {backend}", fn, params, keys, n_runs=n_runs, n_warmup=1, sizes=sizes,
                      scene=scene, backend=backend, policy=name)
        rec["env_steps_per_s"] = batch * horizon / rec["median_s"]
        return rec

    hold, home = hold_policy(env)
    pol, params, weights = armdn
    raw, arm = timed("raw MJX", hold, home), timed("armdn", pol, params)
    arm["weights"] = weights
    # The same physics without the policy: every episode replays the actions armdn sent in it,
    # from the same reset, so the states (contacts included) are those of the closed loop.
    sent = run_episodes(env, pol, params, keys, horizon).action
    same = timed("armdn's actions replayed", replay_policy(), {"actions": sent}, "episode")
    recs = [raw, arm, same]
    if plan_actions is not None:
        recs.append(timed("hsmm plan replayed", replay_policy(), {"actions": plan_actions[:batch, :horizon]},
                          "episode"))
    else:
        recs.append(skipped(f"{scene} hsmm plan replayed {backend}", hsmm_reason, sizes))
    for r in recs[1:]:
        if "skipped" not in r:
            r["fraction_of_raw"] = r["env_steps_per_s"] / raw["env_steps_per_s"]
            r["baseline"] = raw["name"]
    arm["fraction_of_same_physics"] = arm["env_steps_per_s"] / same["env_steps_per_s"]
    for r in recs:
        r["case"] = case_key(scene, backend, batch, horizon)
    return recs


def case_key(scene: str, backend: str, batch: int, horizon: int) -> str:
    return f"{scene}/{backend}/batch {batch}/horizon {horizon}"


def bench_c(scene: str, horizon: int, n_runs: int, checkpoint: str = "") -> list[dict]:
    """C MuJoCo, one thread, batch 1: fixed targets, and the armdn policy called per step."""
    env = envs.make(scene, impl="warp" if jax.default_backend() == "cpu" else "jax", max_batch=1, horizon=horizon)
    m, d = env.mj_model, mujoco.MjData(env.mj_model)
    pol, params, _ = armdn_policy(env, checkpoint)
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
        rec["case"] = case_key(scene, "c-mujoco", 1, horizon)
        recs.append(rec)
    return recs


def load_done(path: Path, resume: bool) -> list[dict]:
    """The records of an earlier run to keep (`resume`), after checking they come from this device."""
    if not resume or not path.exists():
        return []
    try:
        doc = json.loads(path.read_text())
        kind, records = doc["device"]["device_kind"], list(doc["records"])
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: cannot resume from it, not a benchmark JSON ({type(e).__name__}: {e})") from None
    here = device_info()["device_kind"]
    if kind != here:
        raise ValueError(f"{path}: measured on {kind}, this is {here}; resume on the same device kind or "
                         f"use another --out (the file is left as it is)")
    return [r for r in records if "case" in r]


def run(suite: str = "cpu", out_dir: str | None = None, scenes=TASKS, batches=None, checkpoints=None,
        hsmm_skills=None, resume: bool = False) -> list[dict]:
    """Run the suite's cases (scene x batch) and write `<out>/closed_loop_<suite>.json` after each.

    checkpoints / hsmm_skills: {scene: path} of armdn checkpoints / `hsmm.scenes.save_model` files
    (a scene without a checkpoint uses fresh weights; without skills its hsmm rows are skipped).
    resume: keep the cases already in the JSON (same device kind) and run only the others."""
    if suite not in SUITES:
        raise ValueError(f"suite: expected one of {sorted(SUITES)}, got {suite!r}")
    checkpoints, hsmm_skills = dict(checkpoints or {}), dict(hsmm_skills or {})
    impl, default_batches, horizon = SUITES[suite]
    batches = tuple(int(b) for b in (batches or default_batches))
    if min(batches) < 1:
        raise ValueError(f"batches: expected sizes >= 1, got {batches}")
    for what, paths in (("checkpoints", checkpoints), ("hsmm_skills", hsmm_skills)):
        bad = {s: p for s, p in paths.items() if s not in TASKS or not Path(p).exists()}
        if bad:
            raise ValueError(f"{what}: unknown scene or missing path: {bad}")
    if set(hsmm_skills) - set(MANIPULATION):
        raise ValueError(f"hsmm_skills: the hsmm skills exist for {MANIPULATION}, got {sorted(hsmm_skills)}")
    models = {s: hsmm.scenes.load_model(p) for s, p in hsmm_skills.items()}  # a corrupt file fails here, before any run
    for s, m in models.items():
        if m.scene != s:
            raise ValueError(f"hsmm_skills: {hsmm_skills[s]} holds {m.scene} skills, given for {s}")
    path = Path(out_dir if out_dir is not None else RESULTS_DIR) / f"closed_loop_{suite}.json"
    records: list[dict[str, Any]] = load_done(path, resume)
    done = {r["case"] for r in records}
    n_runs = 2 if suite == "smoke" else 3
    c_horizon = 5 if suite == "smoke" else 50
    for scene in scenes:
        todo = [b for b in batches if case_key(scene, f"mjx-{impl}", b, horizon) not in done]
        if case_key(scene, "c-mujoco", 1, c_horizon) not in done:
            records += bench_c(scene, c_horizon, n_runs, checkpoints.get(scene, ""))
            write_json(f"closed_loop_{suite}", records, path.parent)
        if not todo:
            print(f"{scene}: all cases already in {path}", flush=True)
            continue
        env = envs.make(scene, impl=impl, max_batch=max(todo), horizon=horizon)
        armdn = armdn_policy(env, checkpoints.get(scene, ""))
        plans, reason = None, ("the hsmm skills are object-centric (pick_place, stack)" if scene not in MANIPULATION
                               else f"no hsmm skills file for {scene} (--hsmm-skills {scene}=PATH)")
        if scene in models:
            t0 = time.perf_counter()
            rec, plans = hsmm_plans(env, models[scene], episode_keys(max(todo)), n_runs)
            rec["case"] = f"{scene}/hsmm-plan/batch {max(todo)}"
            records = [r for r in records if r["case"] != rec["case"]] + [rec]
            print(f"{scene} hsmm plans for {max(todo)} episodes: {rec['plans_per_s']:.0f} plans/s "
                  f"(compile {rec['compile_s']:.0f} s) [{time.perf_counter() - t0:.0f} s]", flush=True)
        for batch in todo:
            t0 = time.perf_counter()
            recs = bench_scene(env, batch, horizon, n_runs, armdn, plans, reason)
            records += recs
            print(f"{scene} mjx-{impl} batch {batch}: " + ", ".join(
                f"{r['policy']} {r['env_steps_per_s']:.0f}/s" + (f" ({100 * r['fraction_of_raw']:.0f}% of raw)"
                                                                   if "fraction_of_raw" in r else "")
                for r in recs if "skipped" not in r) + f"; armdn {100 * recs[1]['fraction_of_same_physics']:.0f}% "
                f"of its own actions replayed [{time.perf_counter() - t0:.0f} s]", flush=True)
            write_json(f"closed_loop_{suite}", records, path.parent)  # a run cut short keeps what it measured
    path = write_json(f"closed_loop_{suite}", records, path.parent)
    print(markdown_table(records))
    print(f"wrote {path}")
    return records


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="cpu", choices=sorted(SUITES))
    p.add_argument("--out", default=None, help="output folder (default experiments/results/bench)")
    p.add_argument("--scenes", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--batches", nargs="+", type=int, default=None, help="override the suite's batch sizes")
    p.add_argument("--checkpoints", nargs="+", default=(), metavar="SCENE=PATH",
                   help="armdn checkpoints per scene (default: freshly initialised weights)")
    p.add_argument("--hsmm-skills", nargs="+", default=(), metavar="SCENE=PATH",
                   help="learned skills per scene (skills_<scene>.npz of `python -m experiments hsmm-scenes`)")
    p.add_argument("--resume", action="store_true", help="keep the cases already in the output JSON, run the rest")
    a = p.parse_args(argv)
    try:
        run(a.suite, a.out, tuple(a.scenes), tuple(a.batches) if a.batches else None,
            parse_scene_paths(a.checkpoints, "checkpoints"), parse_scene_paths(a.hsmm_skills, "hsmm_skills"), a.resume)
    except ValueError as e:
        p.error(str(e))


if __name__ == "__main__":
    main()
