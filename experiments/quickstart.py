"""`python -m experiments quickstart`: the main job, end to end, on a CPU laptop (minutes).

1. Scripted-expert demonstrations of the reach scene (MJX, Warp backend on CPUs), with goal
   changes mid-episode.
2. Trains the auto-conditioned LSTM-MDN (armdn) on them, the whole loop under one jit.
3. Evaluates it closed-loop in a batch of fresh episodes with mid-episode goal changes,
   longer than every demonstration, and reports the success rate (end effector within 2 cm of
   the current goal at the end).
4. Smooths one generated joint trajectory with the trajectory optimiser.
5. Learns two TP-HSMM skills (hsmm) from 2-D demonstrations, sequences them with the KL-based
   cascade and the modified Viterbi at new task parameters, retrieves the path by LQT.
6. The same in the MJX pick-and-place scene (`experiments.hsmm_scenes`' settings, fewer episodes):
   expert demonstrations, the five skills learned separately, sequenced and executed through
   IK at unseen block and target poses; success rate and the block's final distance to the target.

Prints a results table and the paths of the plots; writes config.json, metrics.json and the
plots to a new run folder. On the Warp backend, each stage also reports how often MJX-Warp's
constraint solver and line search stopped at their iteration limits (`experiments.logs`; counted,
not printed one by one; also in metrics.json as "mjx_warp_limit_hits").
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console
from rich.table import Table

import armdn
import envs
from armdn import train
from armdn.checkpoint import save_checkpoint
from armdn.policy import make_policy, policy_params
from armdn.scenes import Hyper, train_config
from envs import data, render
from envs.core import resolve_impl
from experiments import demos as demos_cmd
from experiments import hsmm_scenes, hsmm_skills, logs
from experiments.runs import make_run_dir
from hsmm import scene_planner, scenes
from lfd_common.io import write_json_atomic


@dataclasses.dataclass(frozen=True)
class Config:
    out: str = dataclasses.field(default="runs", metadata={"help": "folder in which the run folder is made"})
    seed: int = dataclasses.field(default=0, metadata={"help": "PRNG seed"})
    n_demos: int = dataclasses.field(default=200, metadata={"help": "reach demonstrations"})
    train_steps: int = dataclasses.field(default=1500, metadata={"help": "armdn optimiser steps"})
    hidden: int = dataclasses.field(default=64, metadata={"help": "LSTM hidden units per layer (3 layers)"})
    n_eval: int = dataclasses.field(default=64, metadata={"help": "evaluation episodes"})
    eval_horizon: int = dataclasses.field(default=160, metadata={"help": "evaluation steps (demos: 120)"})
    hsmm_demos: int = dataclasses.field(default=scenes.N_DEMOS, metadata={
        "help": f"pick_place demonstrations for the hsmm skills (at most {scenes.MAX_DEMOS})"})
    hsmm_eval: int = dataclasses.field(default=32, metadata={"help": "unseen pick_place episodes for the hsmm plan"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})

    def __post_init__(self):
        if not 1 <= self.hsmm_demos <= scenes.MAX_DEMOS:
            raise ValueError(f"hsmm_demos: expected 1..{scenes.MAX_DEMOS}, got {self.hsmm_demos}")
        for name in ("n_demos", "train_steps", "hidden", "n_eval", "eval_horizon", "hsmm_eval"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")


def stage_demos(config: Config, run_dir: Path, ctx: dict) -> dict[str, Any]:
    """Expert demonstrations of `reach` (with goal changes), saved as a dataset."""
    cfg = demos_cmd.Config(task="reach", n=config.n_demos, out=str(run_dir / "reach_demos.npz"), seed=config.seed,
                           backend=config.backend, batch=min(64, config.n_demos), plot=0,
                           goal_change_prob=1.0)
    demos, summary = demos_cmd.generate(cfg)

    data.save(cfg.out, demos)
    ctx["demos"] = demos
    lengths = np.asarray(demos.lengths)
    return {"n": int(len(lengths)), "expert_success": summary["success_rate"], "max_length": int(lengths.max()),
            "dataset": cfg.out}


def stage_train(config: Config, run_dir: Path, ctx: dict) -> dict[str, Any]:
    """Auto-conditioned LSTM-MDN (u = 5, v = 10) trained on the demonstrations with the table's
    reach recipe: Adam at 3e-3 on a cosine schedule, a sample fed back, sigma >= 0.3, the sequences
    held at rest to the evaluation horizon (or the longest demonstration, if longer).
    `experiments/results/quickstart/reach_study.sh` measures it against the plain setting."""
    hyper = Hyper(hidden=config.hidden, n_steps=config.train_steps, learning_rate=3e-3, lr_schedule="cosine",
                  feedback="sample", min_scale=0.3,
                  hold_to=max(config.eval_horizon, int(np.max(ctx["demos"].lengths))))
    tcfg = train_config("ac_lstm_mdn", "reach", hyper)
    train_data = train.data_from_demos(ctx["demos"], tcfg.model)
    result = jax.jit(train.make_train(tcfg))(jax.random.key(config.seed), train_data)
    loss = np.asarray(result.metrics["loss"])
    ckpt = save_checkpoint(run_dir / "armdn_checkpoint", result.state, tcfg)
    ctx["train"] = (tcfg, result.state)
    k = max(1, len(loss) // 20)
    return {"nll_first": float(loss[:k].mean()), "nll_last": float(loss[-k:].mean()), "checkpoint": str(ckpt)}


def stage_eval(config: Config, run_dir: Path, ctx: dict) -> dict[str, Any]:
    """Closed-loop rollouts in fresh reach episodes with goal changes, longer than the demos."""
    tcfg, state = ctx["train"]
    env = envs.make("reach", impl=config.backend, goal_change_prob=1.0, horizon=config.eval_horizon,
                    max_batch=config.n_eval)
    policy = make_policy(tcfg.model, how="mean")
    traj, metrics = envs.rollout(env, policy, policy_params(state.params, state.norm),
                                 jax.random.key(config.seed + 1), config.n_eval, config.eval_horizon)
    ee = np.asarray(traj.final_obs["ee_pos"])
    goal = np.asarray(traj.goal[:, -1])
    dist = np.linalg.norm(ee - goal, axis=-1)
    ctx["traj"] = traj

    png = render.plot_ee_path(np.asarray(traj.obs["ee_pos"][:4]), np.asarray(traj.goal[:4]), run_dir / "armdn_reach_paths.png",
                              title="armdn (auto-conditioned LSTM-MDN): end-effector paths, goal changed mid-episode",
                              length=config.eval_horizon)
    return {"episodes": config.n_eval, "success_rate": float(metrics["success_rate"]),
            "median_final_dist_cm": float(100 * np.median(dist)), "plot": str(png)}


def stage_smooth(config: Config, run_dir: Path, ctx: dict) -> dict[str, Any]:
    """The trajectory optimiser on one generated joint trajectory (first point pinned)."""
    q = np.asarray(ctx["traj"].obs["qpos"][0])
    qs = np.asarray(armdn.smooth(q, 10.0, q_start=q[0]))
    rough = lambda x: float(np.sum(np.diff(x, 2, axis=0) ** 2))
    return {"gamma": 10.0, "roughness_before": rough(q), "roughness_after": rough(qs),
            "max_deviation_rad": float(np.abs(qs - q).max())}


def stage_hsmm(config: Config, run_dir: Path, ctx: dict) -> dict[str, Any]:
    """TP-HSMM skills learned separately, cascaded, planned start-to-goal, retrieved by LQT."""
    res = hsmm_skills.run(hsmm_skills.Config(compare_sgd=False, out=str(run_dir / "hsmm_sequencing.png")))
    out = {}
    for slot in ("left", "right"):
        out[f"{slot}_goal_plan_error"] = res[f"goal_{slot}"]["plan_final_error"]
        out[f"{slot}_goal_independent_error"] = res[f"goal_{slot}"]["independent_final_error"]
    return {**out, "plot": str(run_dir / "hsmm_sequencing.png")}


def stage_hsmm_scene(config: Config, run_dir: Path, ctx: dict) -> dict[str, Any]:
    """TP-HSMM skills of pick_place from expert demos, sequenced and executed at unseen poses."""
    demos = hsmm_scenes.load_or_generate_demos("pick_place", "", config.hsmm_demos, seed=config.seed)
    model = scenes.learn_skills("pick_place", demos, hsmm_scenes.Config.n_states, n_iter=hsmm_scenes.Config.n_iter, n_init=hsmm_scenes.Config.n_init,
                           key=jax.random.key(config.seed))
    batch = min(32, config.hsmm_eval)
    env = scene_planner.make_env("pick_place", batch, config.backend)
    keys = jax.random.split(jax.random.key(config.seed + 1), config.hsmm_eval)  # not the demos' seed
    ev = scene_planner.evaluate(env, model, keys, "plan", batch=batch)
    init = scene_planner.initial_conditions(env, keys[:4])
    png = hsmm_scenes.plot_paths(run_dir / "hsmm_pick_place_paths.png", "pick_place", init, {"plan": ev}, 4)
    return {"demos": config.hsmm_demos, "episodes": config.hsmm_eval, "success_rate": float(np.mean(ev.success)),
            "final_dist_mm_median": float(1e3 * np.median(ev.final_dist)), "plot": str(png)}


STAGES: list[tuple[str, Callable[[Config, Path, dict], dict[str, Any]]]] = [
    ("reach demonstrations (expert)", stage_demos),
    ("armdn training", stage_train),
    ("armdn closed-loop evaluation", stage_eval),
    ("trajectory smoothing", stage_smooth),
    ("hsmm skill sequencing (2-D)", stage_hsmm),
    ("hsmm pick-and-place (MJX)", stage_hsmm_scene),
]


def run(config: Config) -> dict[str, Any]:
    with logs.filtering() as stdout_filter:
        return _run(config, stdout_filter)


def _run(config: Config, stdout_filter: logs.StdoutFilter) -> dict[str, Any]:
    console = Console()
    warp = resolve_impl(config.backend) == "warp"
    any_hits = False
    run_dir = make_run_dir(config.out, "quickstart")
    write_json_atomic(run_dir / "config.json", config)
    console.print(f"quickstart: JAX on {jax.default_backend()}, run folder {run_dir}")
    results: dict[str, Any] = {}
    ctx: dict[str, Any] = {}
    table = Table(title="quickstart results")
    table.add_column("stage")
    table.add_column("result")
    table.add_column("time (s)", justify="right")
    stdout_filter.take()  # count from the first stage on
    for i, (name, stage) in enumerate(STAGES):
        with console.status(f"[{i + 1}/{len(STAGES)}] {name} ..."):
            t0 = time.perf_counter()
            out = stage(config, run_dir, ctx)
            dt = time.perf_counter() - t0
        hits = stdout_filter.take()
        console.print(f"[{i + 1}/{len(STAGES)}] {name}: done in {dt:.0f} s")
        if hits:
            console.print(f"  {logs.describe(hits)}", highlight=False)
            any_hits = True
        results[name] = {**out, "wall_s": dt, **({"mjx_warp_limit_hits": hits.as_dict()} if warp else {})}
        table.add_row(name, ", ".join(f"{k}={_short(v)}" for k, v in out.items() if k not in ("plot", "dataset", "checkpoint")),
                      f"{dt:.0f}")
        write_json_atomic(run_dir / "metrics.json", results)
    console.print(table)
    if any_hits:
        console.print(f"Note on solver limits: {logs.NOTE}", highlight=False)
    for r in results.values():
        for k in ("plot", "dataset", "checkpoint"):
            if k in r:
                console.print(f"{k}: {r[k]}")
    console.print(f"metrics: {run_dir / 'metrics.json'}")
    return results


def _short(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)
