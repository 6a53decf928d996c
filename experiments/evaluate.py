"""`python -m experiments eval --run DIR`: closed-loop evaluation of a `train` run folder.

    python -m experiments eval --run runs/train-reach-ac_lstm_mdn-<stamp> --episodes 1000

Restores every seed's checkpoint, rolls each policy out on the same randomised episodes
(goal / target changes mid-episode, a horizon longer than every demonstration; batched and
jitted, in chunks of --batch), and writes eval.json (success per seed and pooled, with the 95%
Wilson interval; median final distance; for the manipulation scenes the task stages and success
by grasp mode and target move), examples.npz and adaptation.png into the run folder.
Launched as several processes (`lfd_common.sharding.maybe_initialize`) each process rolls out
its shard of every chunk's episodes, and process 0 alone prints and writes.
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
from rich.progress import Progress

from armdn import evaluation
from armdn.checkpoint import restore_checkpoint
from envs import stages
from experiments.plot import plot_adaptation
from lfd_common import stats
from lfd_common.io import savez_atomic, write_json_atomic
from lfd_common.sharding import is_main_process, maybe_initialize


@dataclasses.dataclass(frozen=True)
class Config:
    run: str = dataclasses.field(default="", metadata={"help": "a run folder written by `train`"})
    episodes: int = dataclasses.field(default=1000, metadata={"help": "evaluation episodes (the same for every seed)"})
    batch: int = dataclasses.field(default=250, metadata={"help": "episodes simulated together"})
    seed: int = dataclasses.field(default=1000, metadata={"help": "seed of the evaluation episodes"})
    horizon: int = dataclasses.field(default=0, metadata={"help": "control steps (0: the scene's evaluation horizon)"})
    how: str = dataclasses.field(default="mean", metadata={"help": "prediction used", "choices": ("mean", "mode", "sample")})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})

    def __post_init__(self):
        if not self.run or not (Path(self.run) / "checkpoints").is_dir():
            raise ValueError(f"run: expected a `train` run folder with checkpoints/, got {self.run!r}")
        if self.episodes < 1 or self.batch < 1 or self.horizon < 0:
            raise ValueError(f"episodes, batch: expected >= 1, horizon >= 0, got {self.episodes}, {self.batch}, {self.horizon}")


def restore_seeds(run_dir: Path):
    """(TrainConfig, seed-stacked TrainState) from run_dir/checkpoints/seed_<i>."""
    paths = sorted((run_dir / "checkpoints").glob("seed_*"), key=lambda p: int(p.name.split("_")[1]))
    if not paths:
        raise ValueError(f"{run_dir}/checkpoints: no seed_<i> checkpoints")
    restored = [restore_checkpoint(p) for p in paths]
    configs = {c for _, c in restored}
    if len(configs) != 1:
        raise ValueError(f"{run_dir}: the checkpoints hold different configs")
    states = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *[s for s, _ in restored])
    return configs.pop(), states


def run(config: Config) -> dict[str, Any]:
    maybe_initialize()
    main = is_main_process()  # only process 0 writes (and prints); the others compute their shards
    console = Console(quiet=not main)
    run_dir = Path(config.run)
    train_cfg = json.loads((run_dir / "config.json").read_text())
    train_metrics = json.loads((run_dir / "metrics.json").read_text()) if (run_dir / "metrics.json").exists() else {}
    scene = train_cfg["scene"]
    protocol = train_cfg.get("protocol", "random")
    tcfg, states = restore_seeds(run_dir)
    n_seeds = int(np.asarray(states.step).shape[0])
    t0 = time.perf_counter()
    with Progress(console=console) as progress:
        task = progress.add_task(f"{scene}: {n_seeds} seeds x {config.episodes} episodes", total=n_seeds * config.episodes)
        ev, kept = evaluation.evaluate(tcfg, states, scene, config.episodes, seed=config.seed, protocol=protocol,
                              backend=config.backend,
                              batch=config.batch, horizon=config.horizon or None, how=config.how, keep=4,
                              progress=lambda k: progress.advance(task, k))
    wall = time.perf_counter() - t0
    summary = {"scene": scene, "protocol": protocol, "variant": train_cfg["variant"], "horizon": ev.horizon,
               "longest_demo": train_metrics.get("longest_demo"), "episodes_per_seed": config.episodes,
               "success": stats.success_summary(ev.success),
               "final_dist_cm_median": float(100 * np.median(ev.final_dist)), "stages": stages.stage_summary(ev.stages),
               "success_by": stages.success_by(ev.success, ev.conditions),
               "eval_s": wall, "config": dataclasses.asdict(config)}
    if not main:
        return summary
    write_json_atomic(run_dir / "eval.json", summary)
    savez_atomic(run_dir / "examples.npz", {"horizon": ev.horizon, **kept})
    png = plot_adaptation(kept["ee_pos"], kept["goal"], run_dir / "adaptation.png",
                          title=f"{scene} {train_cfg['variant']}: gripper path, goal changed mid-episode",
                          longest_demo=summary["longest_demo"], gripper=kept["gripper"])
    s = summary["success"]
    console.print(f"{scene} {train_cfg['variant']}: success {100 * s['rate']:.1f}% [{100 * s['ci95'][0]:.1f}, "
                  f"{100 * s['ci95'][1]:.1f}] over {s['n_episodes']} episodes ({n_seeds} seeds), per seed "
                  f"{np.round(100 * np.array(s['per_seed']), 1).tolist()}; median final distance "
                  f"{summary['final_dist_cm_median']:.1f} cm; {wall:.0f} s")
    if summary["stages"]:
        console.print(f"stages: {stages.stage_line(summary['stages'])}")
    if by := stages.success_by_line(summary["success_by"]):
        console.print(f"success by {by}")
    console.print(f"wrote {run_dir / 'eval.json'} and {png}")
    return summary
