"""`python -m experiments sweep`: the armdn paper table, variants x scenes x seeds (x learning rates).

    python -m experiments sweep --scenes reach pick_place stack --seeds 3 --episodes 334

For each scene it loads (or generates with the scripted expert) at most 50 demonstrations; for
each variant (`experiments.armdn_paper.VARIANTS`) it trains every (seed, learning-rate scale)
pair as one `jax.jit(jax.vmap(train))`, sharded over all local devices by
`experiments.sharding.run_sweep` (a Mesh over the sweep axis; multi-host after
`jax.distributed.initialize`), then evaluates each trained model closed loop on the same
`--episodes` randomised episodes (goal / target changes, horizons longer than every
demonstration). Writes to a new run folder: config.json, results.json (after every cell, so an
interrupted sweep keeps what it finished), results.md (the table with 95% Wilson intervals, and
for the manipulation scenes how far the episodes got: `armdn_paper.task_stages`),
success.png (bars with intervals), examples_<scene>_<variant>.npz (a few trajectories for
`python -m experiments plot`), and checkpoints/<scene>_<variant>_<i> (orbax) per sweep point.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from experiments import armdn_paper as A
from experiments.runs import make_run_dir, write_json_atomic


@dataclasses.dataclass(frozen=True)
class Config:
    scenes: tuple[str, ...] = dataclasses.field(default=("reach", "pick_place", "stack"), metadata={"help": "scenes"})
    variants: tuple[str, ...] = dataclasses.field(default=tuple(A.VARIANTS), metadata={"help": "variants"})
    seeds: int = dataclasses.field(default=3, metadata={"help": "training seeds 0 .. SEEDS-1"})
    lr_scales: tuple[float, ...] = dataclasses.field(default=(1.0,), metadata={
        "help": "learning-rate multipliers swept together with the seeds in one vmap"})
    demos_dir: str = dataclasses.field(default="", metadata={
        "help": "folder with <scene>.npz datasets (empty: generate them with the expert)"})
    n_demos: int = dataclasses.field(default=50, metadata={"help": "demonstrations per scene (at most 50)"})
    hidden: int = dataclasses.field(default=A.Hyper.hidden, metadata={"help": "LSTM hidden units per layer"})
    n_components: int = dataclasses.field(default=A.Hyper.n_components, metadata={"help": "mixture components"})
    u: int = dataclasses.field(default=A.Hyper.u, metadata={"help": "auto-conditioning ground-truth steps"})
    v: int = dataclasses.field(default=A.Hyper.v, metadata={"help": "auto-conditioning self-fed steps"})
    n_steps: int = dataclasses.field(default=A.Hyper.n_steps, metadata={"help": "optimiser steps"})
    learning_rate: float = dataclasses.field(default=A.Hyper.learning_rate, metadata={"help": "Adam learning rate"})
    nll_beta: float = dataclasses.field(default=A.Hyper.nll_beta, metadata={
        "help": "beta-NLL exponent for the MDN heads (0: the plain NLL)"})
    min_scale: float = dataclasses.field(default=A.Hyper.min_scale, metadata={
        "help": "lower bound on the MDN sigmas (normalised units)"})
    episodes: int = dataclasses.field(default=334, metadata={"help": "evaluation episodes per trained model"})
    eval_batch: int = dataclasses.field(default=334, metadata={"help": "episodes simulated together"})
    eval_seed: int = dataclasses.field(default=1000, metadata={"help": "seed of the evaluation episodes"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})
    out: str = dataclasses.field(default="runs", metadata={"help": "folder in which the run folder is made"})

    def __post_init__(self):
        for s in self.scenes:
            if s not in A.SCENES:
                raise ValueError(f"scenes: expected some of {A.SCENES}, got {s!r}")
        for v in self.variants:
            if v not in A.VARIANTS:
                raise ValueError(f"variants: expected some of {tuple(A.VARIANTS)}, got {v!r}")
        if not self.scenes or not self.variants or not self.lr_scales:
            raise ValueError("scenes, variants, lr_scales: expected at least one each")
        if not 1 <= self.n_demos <= 50:
            raise ValueError(f"n_demos: expected 1 .. 50 (the paper's budget), got {self.n_demos}")
        for name in ("seeds", "episodes", "eval_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if any(not s > 0 for s in self.lr_scales):
            raise ValueError(f"lr_scales: expected > 0, got {self.lr_scales}")

    def hyper(self) -> A.Hyper:
        return A.hyper_of(self)


def load_demos(scene: str, config: Config, console: Console):
    """The scene's dataset `<demos_dir>/<scene>.npz`, or fresh expert demonstrations."""
    path = str(Path(config.demos_dir) / f"{scene}.npz") if config.demos_dir else ""
    demos, n = A.load_demos(scene, path, config.n_demos, backend=config.backend)
    console.print(f"{scene}: {n} demonstrations, longest {int(np.asarray(demos.lengths).max())} steps")
    return demos, n


def markdown(results: dict[str, Any]) -> str:
    """The success table: rows = variants, columns = scenes, cells = rate [95% CI]."""
    scenes = list(dict.fromkeys(r["scene"] for r in results["cells"]))
    variants = list(dict.fromkeys(r["variant"] for r in results["cells"]))
    lines = ["| variant | " + " | ".join(scenes) + " |", "|---|" + "---|" * len(scenes)]
    for v in variants:
        row = []
        for s in scenes:
            cell = next((r for r in results["cells"] if r["scene"] == s and r["variant"] == v), None)
            row.append("–" if cell is None else f"{100 * cell['success']['rate']:.1f}% "
                       f"[{100 * cell['success']['ci95'][0]:.1f}, {100 * cell['success']['ci95'][1]:.1f}]")
        lines.append(f"| {v} | " + " | ".join(row) + " |")
    staged = [r for r in results["cells"] if r.get("stages")]
    if staged:
        lines += ["", "Where the episodes got to (`experiments.armdn_paper.task_stages`; each stage implies the ones before):",
                  "", "| scene | variant | " + " | ".join(A.STAGES) + " | final xy error of grasped blocks (median) |",
                  "|---|---|" + "---|" * (len(A.STAGES) + 1)]
        for r in staged:
            st = r["stages"]
            err = st["xy_err_cm_median_grasped"]
            lines.append(f"| {r['scene']} | {r['variant']} | " + " | ".join(f"{100 * st[k]:.1f}%" for k in A.STAGES)
                         + f" | {'–' if err is None else f'{err:.1f} cm'} |")
    return "\n".join(lines) + "\n"


def plot_success(results: dict[str, Any], path: Path) -> Path:
    """Grouped bars: success per scene and variant with 95% Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = results["cells"]
    scenes = list(dict.fromkeys(r["scene"] for r in cells))
    variants = list(dict.fromkeys(r["variant"] for r in cells))
    fig, ax = plt.subplots(figsize=(1.8 + 2.2 * len(scenes), 3.6))
    w = 0.8 / len(variants)
    for j, v in enumerate(variants):
        xs, ys, lo, hi = [], [], [], []
        for i, s in enumerate(scenes):
            c = next((r for r in cells if r["scene"] == s and r["variant"] == v), None)
            if c is None:
                continue
            xs.append(i + (j - (len(variants) - 1) / 2) * w)
            ys.append(100 * c["success"]["rate"])
            lo.append(ys[-1] - 100 * c["success"]["ci95"][0])
            hi.append(100 * c["success"]["ci95"][1] - ys[-1])
        ax.bar(xs, ys, w, yerr=[lo, hi], capsize=3, label=v)
    ax.set_xticks(range(len(scenes)), scenes)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title(f"armdn variants, {cells[0]['success']['n_episodes']} episodes per cell, 95% Wilson intervals", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run(config: Config) -> dict[str, Any]:
    import jax

    from armdn import train as T
    from experiments.sharding import run_sweep, sweep_mesh

    console = Console()
    run_dir = make_run_dir(config.out, "sweep")
    write_json_atomic(run_dir / "config.json", config)
    devices = jax.devices()
    console.print(f"sweep: {len(devices)} {devices[0].platform} device(s), run folder {run_dir}")
    results: dict[str, Any] = {"device": f"{len(devices)} x {devices[0].device_kind}", "cells": []}
    seeds = list(range(config.seeds))
    points = [(s, lr) for lr in config.lr_scales for s in seeds]
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as progress:
        for scene in config.scenes:
            demos, n = load_demos(scene, config, console)
            max_len = int(np.asarray(demos.lengths).max())
            for variant in config.variants:
                tcfg = A.train_config(variant, int(np.asarray(demos.phi).shape[-1]), config.hyper())
                data = T.data_from_demos(demos, tcfg.model)
                task = progress.add_task(f"{scene} {variant}: training {len(points)} models", total=None)
                t0 = time.perf_counter()
                keys = A.seed_keys([s for s, _ in points])
                scales = np.array([lr for _, lr in points], np.float32)
                trained = run_sweep(T.make_train(tcfg), keys, data, scales, in_axes=(0, None, 0), mesh=sweep_mesh())
                train_s = time.perf_counter() - t0
                progress.update(task, description=f"{scene} {variant}: evaluating", total=len(points) * config.episodes,
                                completed=0)
                t0 = time.perf_counter()
                ev, kept = A.evaluate(tcfg, trained.state, scene, config.episodes, seed=config.eval_seed,
                                      backend=config.backend, batch=config.eval_batch, keep=4,
                                      progress=lambda k: progress.advance(task, k))
                eval_s = time.perf_counter() - t0
                progress.remove_task(task)
                for i, (s, lr) in enumerate(points):
                    T.save_checkpoint(run_dir / "checkpoints" / f"{scene}_{variant}_{i}",
                                      A.seed_state(trained.state, i), tcfg)
                np.savez_compressed(run_dir / f"examples_{scene}_{variant}.npz", horizon=ev.horizon, **kept)
                loss = np.asarray(trained.metrics["loss"])
                for lr in config.lr_scales:
                    sel = [i for i, p in enumerate(points) if p[1] == lr]
                    cell = {"scene": scene, "variant": variant, "lr_scale": lr, "seeds": seeds,
                            "n_demos": n, "longest_demo": max_len, "horizon": ev.horizon,
                            "success": A.success_summary(ev.success[sel]),
                            "final_dist_cm_median": float(100 * np.median(ev.final_dist[sel])),
                            "stages": A.stage_summary({k: v[sel] for k, v in ev.stages.items()}),
                            "loss_last": [float(loss[i, -50:].mean()) for i in sel],
                            "train_s": train_s, "eval_s": eval_s}
                    results["cells"].append(cell)
                    sr = cell["success"]
                    console.print(f"{scene:10s} {variant:12s} lr x{lr:g}: success {100 * sr['rate']:.1f}% "
                                  f"[{100 * sr['ci95'][0]:.1f}, {100 * sr['ci95'][1]:.1f}] over {sr['n_episodes']} "
                                  f"episodes, median final distance {cell['final_dist_cm_median']:.1f} cm "
                                  f"(train {train_s:.0f} s, eval {eval_s:.0f} s)")
                    if cell["stages"]:
                        console.print(f"  stages: {A.stage_line(cell['stages'])}")
                write_json_atomic(run_dir / "results.json", results)
                (run_dir / "results.md").write_text(markdown(results))
                plot_success(results, run_dir / "success.png")
    console.print(markdown(results))
    console.print(f"results: {run_dir / 'results.json'}, table: {run_dir / 'results.md'}, plot: {run_dir / 'success.png'}")
    return results
