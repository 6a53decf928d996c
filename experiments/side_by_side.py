"""`python -m experiments side-by-side`: armdn and hsmm on the same pick_place / stack episodes.

    python -m experiments side-by-side --scene pick_place --episodes 1000 --demos demos.npz

Trains the armdn variant (`--variant`, default the best of the reach sweep) on the scene's
demonstrations and rolls it out closed loop in the episodes `env.reset(k)` for k in
split(key(--seed), --episodes), the same episodes (`hsmm.scene_planner.evaluate`) on
which the TP-HSMM plans are executed. No target change (the hsmm plan is made once at reset).
Writes side_by_side_<scene>.json with both methods' success (95% Wilson interval) and final
block distances; the hsmm numbers are read from --hsmm-results (made by `hsmm-scenes` with
the same seed and episodes) or recomputed when that file is absent.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console

from experiments import armdn_paper as A
from experiments.runs import write_json_atomic


@dataclasses.dataclass(frozen=True)
class Config:
    scene: str = dataclasses.field(default="pick_place", metadata={"help": "scene", "choices": ("pick_place", "stack")})
    variant: str = dataclasses.field(default="ac_lstm", metadata={"help": "armdn variant", "choices": tuple(A.VARIANTS)})
    demos: str = dataclasses.field(default="", metadata={"help": "dataset (.npz; empty: generate 50 with the expert)"})
    train_seed: int = dataclasses.field(default=0, metadata={"help": "armdn training seed"})
    n_steps: int = dataclasses.field(default=A.Hyper.n_steps, metadata={"help": "armdn optimiser steps"})
    episodes: int = dataclasses.field(default=1000, metadata={"help": "evaluation episodes"})
    seed: int = dataclasses.field(default=1, metadata={"help": "episodes: split(key(SEED), EPISODES) (hsmm-scenes' default)"})
    batch: int = dataclasses.field(default=64, metadata={"help": "episodes simulated together"})
    hsmm_results: str = dataclasses.field(default="experiments/results/hsmm_scenes/results.json", metadata={
        "help": "hsmm-scenes results.json for the same seed and episodes"})
    out: str = dataclasses.field(default="experiments/results", metadata={"help": "output folder"})

    def __post_init__(self):
        if self.episodes < 1 or self.batch < 1:
            raise ValueError(f"episodes, batch: expected >= 1, got {self.episodes}, {self.batch}")


def armdn_episodes(tcfg, state, scene: str, reset_keys, batch: int):
    """(success [n], final_dist [n]) of the armdn policy in the episodes of reset_keys."""
    from armdn.policy import make_policy, policy_params
    from hsmm import scene_planner

    env = scene_planner.make_env(scene, batch)
    pol = make_policy(tcfg.model, how="mean")
    params = policy_params(state.params, state.norm)
    n = int(reset_keys.shape[0])
    succ, dist = [], []
    for lo in range(0, n, batch):
        keys = reset_keys[lo:lo + batch]
        m = int(keys.shape[0])
        if m < batch and n > batch:
            keys = jax.numpy.concatenate([keys, reset_keys[:batch - m]])
        tiled = jax.tree.map(lambda x: jax.numpy.broadcast_to(x, (keys.shape[0],) + x.shape), params)
        ep = scene_planner.run_episodes(env, pol, tiled, keys)
        succ.append(np.asarray(ep.success)[:m])
        dist.append(np.asarray(ep.final_dist)[:m])
    return np.concatenate(succ), np.concatenate(dist)


def run(config: Config) -> dict[str, Any]:
    from armdn import train as T

    console = Console()
    demos, n = A.load_demos(config.scene, config.demos, 50)
    tcfg = A.train_config(config.variant, config.scene)
    tcfg = dataclasses.replace(tcfg, n_steps=config.n_steps)
    t0 = time.perf_counter()
    with console.status(f"training armdn {config.variant} on {n} {config.scene} demonstrations ..."):
        trained = A.train_seeds(tcfg, T.data_from_demos(demos, tcfg.model), [config.train_seed])
    train_s = time.perf_counter() - t0
    keys = jax.random.split(jax.random.key(config.seed), config.episodes)
    t0 = time.perf_counter()
    with console.status(f"armdn: {config.episodes} episodes ..."):
        succ, dist = armdn_episodes(tcfg, A.seed_state(trained.state, 0), config.scene, keys, config.batch)
    eval_s = time.perf_counter() - t0
    res: dict[str, Any] = {"scene": config.scene, "episodes": f"split(key({config.seed}), {config.episodes})",
                           "armdn": {"variant": config.variant, "success": A.success_summary(succ),
                                     "final_dist_mm_median": float(1e3 * np.median(dist)), "train_s": train_s,
                                     "eval_s": eval_s}}
    hp = Path(config.hsmm_results)
    if hp.exists():
        h = json.loads(hp.read_text())
        same = h.get("config", {}).get("seed") == config.seed and h.get("config", {}).get("n_episodes") == config.episodes
        if same and config.scene in h:
            for method in ("plan", "independent"):
                r = h[config.scene][method]
                res[f"hsmm_{method}"] = {"success": {"rate": r["success_rate"], "ci95": r["success_ci95"],
                                                     "n_episodes": r["episodes"]},
                                         "final_dist_mm_median": 1e3 * r["final_dist_median"]}
    path = write_json_atomic(Path(config.out) / f"side_by_side_{config.scene}.json", res)
    for k, v in res.items():
        if isinstance(v, dict) and "success" in v:
            s = v["success"]
            console.print(f"{config.scene} {k}: success {100 * s['rate']:.1f}% [{100 * s['ci95'][0]:.1f}, "
                          f"{100 * s['ci95'][1]:.1f}], median final block distance {v['final_dist_mm_median']:.1f} mm")
    console.print(f"wrote {path}")
    return res
