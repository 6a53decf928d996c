"""`python -m experiments sweep`: the armdn paper table, variants x scenes x seeds (x learning rates).

    python -m experiments sweep --scenes reach pick_place stack --seeds 3 --episodes 334

For each scene it loads (or generates with the scripted expert) the first --n-demos
demonstrations; for each head (`armdn.scenes.head_groups`: the variants of
`armdn.scenes.VARIANTS` with that head, auto-conditioned or not) it trains every
(variant, learning-rate scale, seed) point as one `jax.jit(jax.vmap(train))`
(`armdn.scenes.group_program`), sharded over all devices by `lfd_common.sharding.run_sweep` (a
Mesh over the sweep axis); the programs of one config and data shape, e.g. one head on
pick_place and on stacking with their sequences held to one horizon by `--hold-to`, or on
both protocols, train as one (`armdn.scenes.train_programs`; a cell's `program` names the cells
trained together, its `train_s` is that program's). Then it evaluates each trained model closed loop on the same
`--episodes` randomised episodes (goal / target changes, horizons longer than every
demonstration). Writes to a new run folder: config.json, results.json (after every cell and
reading, so an interrupted sweep keeps what it finished), results.md (the table with 95% Wilson intervals, and
for the manipulation scenes how far the episodes got, `envs.stages.task_stages`, and success by
grasp mode and target move, `envs.stages.success_by`),
success.png (bars with intervals), examples_<cell>[_<how>].npz (a few trajectories of every
sweep point for `python -m experiments plot`), and runs/<cell>/ per trained cell, a `train` run
folder (config.json, metrics.json, checkpoints/seed_<i>) that `eval --run` and `side-by-side --run`
read (`save_cell_runs`; <cell> is `cell_name`: scene, variant, protocol and demonstration count,
and the learning-rate scale when several are swept). With several `--how` values every trained
model is evaluated once per value.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

import envs
from armdn import evaluation, scenes
from armdn.scenes import VARIANTS, Hyper
from armdn.checkpoint import save_checkpoint
from envs import stages
from experiments.runs import make_run_dir, train_metrics
from lfd_common import stats
from lfd_common.io import save_palette_png, savez_atomic, write_json_atomic
from lfd_common.sharding import is_main_process, maybe_initialize, sweep_mesh


@dataclasses.dataclass(frozen=True)
class Config:
    scenes: tuple[str, ...] = dataclasses.field(default=envs.TASKS, metadata={"help": "scenes"})
    variants: tuple[str, ...] = dataclasses.field(default=tuple(VARIANTS), metadata={"help": "variants"})
    seeds: int = dataclasses.field(default=3, metadata={"help": "training seeds 0 .. SEEDS-1"})
    lr_scales: tuple[float, ...] = dataclasses.field(default=(1.0,), metadata={
        "help": "learning-rate multipliers swept together with the seeds in one vmap"})
    protocols: tuple[str, ...] = dataclasses.field(default=("random",), metadata={
        "help": "scene protocols (envs.make): paper (the paper's presets) and / or random (randomised scenes)"})
    demos_dir: str = dataclasses.field(default="", metadata={
        "help": "folder with <scene>.npz (protocol random) and <scene>_paper.npz datasets (empty: generate them)"})
    n_demos: tuple[int, ...] = dataclasses.field(default=(50,), metadata={
        "help": "demonstrations per scene: the first N of the dataset; several values sweep the count"})
    hidden: int = dataclasses.field(default=Hyper.hidden, metadata={"help": "LSTM hidden units per layer"})
    n_components: int = dataclasses.field(default=Hyper.n_components, metadata={"help": "mixture components"})
    u: int = dataclasses.field(default=Hyper.u, metadata={"help": "auto-conditioning ground-truth steps"})
    v: int = dataclasses.field(default=Hyper.v, metadata={"help": "auto-conditioning self-fed steps"})
    n_steps: int = dataclasses.field(default=Hyper.n_steps, metadata={"help": "optimiser steps"})
    batch_size: int = dataclasses.field(default=Hyper.batch_size, metadata={"help": "sequences per minibatch"})
    learning_rate: float = dataclasses.field(default=Hyper.learning_rate, metadata={"help": "Adam learning rate"})
    lr_schedule: str = dataclasses.field(default=Hyper.lr_schedule, metadata={
        "help": "learning rate over the run: constant or cosine (to 0 at the last step)", "choices": ("constant", "cosine")})
    nll_beta: float = dataclasses.field(default=Hyper.nll_beta, metadata={
        "help": "beta-NLL exponent for the MDN heads (0: the plain NLL)"})
    weight_decay: float = dataclasses.field(default=Hyper.weight_decay, metadata={
        "help": "decoupled weight decay of the weight matrices (AdamW; 0: Adam)"})
    min_scale: float = dataclasses.field(default=Hyper.min_scale, metadata={
        "help": "lower bound on the MDN sigmas (normalised units)"})
    feedback: str = dataclasses.field(default=Hyper.feedback, metadata={
        "help": "auto-conditioning: prediction fed back", "choices": ("mean", "sample", "mode")})
    stop_gradient: bool = dataclasses.field(default=Hyper.stop_gradient, metadata={
        "help": "auto-conditioning: fed-back predictions are constants for the gradient"})
    phi_input: str = dataclasses.field(default=Hyper.phi_input, metadata={
        "help": "auto-conditioning: phi on self-fed steps from the demonstration or moved by the fed-back commands",
        "choices": ("data", "fed")})
    hold_steps: int = dataclasses.field(default=Hyper.hold_steps, metadata={
        "help": "training sequences held at their final state for this many steps past the demonstration's end"})
    hold_to: int = dataclasses.field(default=Hyper.hold_to, metadata={
        "help": "if > 0, training sequences held at their final state to this many steps instead (at least the "
                "longest demonstration); one horizon for every scene, so that their programs merge"})
    chunk_steps: int = dataclasses.field(default=0, metadata={
        "help": "train in chunks of this many steps, the state written after each into --resume-dir (0: one "
                "chunk, or the whole run without --resume-dir)"})
    resume_dir: str = dataclasses.field(default="", metadata={
        "help": "folder of training checkpoints, one file per program: a sweep stopped mid-training and run again "
                "with the same flags continues from its last chunk, and its train_s counts every call's training "
                "(armdn.scenes.train_programs)"})
    episodes: int = dataclasses.field(default=334, metadata={"help": "evaluation episodes per trained model"})
    eval_batch: int = dataclasses.field(default=334, metadata={"help": "episodes simulated together"})
    eval_seed: int = dataclasses.field(default=1000, metadata={"help": "seed of the evaluation episodes"})
    how: tuple[str, ...] = dataclasses.field(default=("mean",), metadata={
        "help": "evaluation: how the policy reads the model's prediction (armdn.policy.make_policy: the mixture "
                "mean, a sample, the mode); several values evaluate every trained model once per value"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})
    out: str = dataclasses.field(default="runs", metadata={"help": "folder in which the run folder is made"})

    def __post_init__(self):
        for s in self.scenes:
            if s not in envs.TASKS:
                raise ValueError(f"scenes: expected some of {envs.TASKS}, got {s!r}")
        for v in self.variants:
            if v not in scenes.VARIANTS:
                raise ValueError(f"variants: expected some of {tuple(scenes.VARIANTS)}, got {v!r}")
        for p in self.protocols:
            if p not in ("random", "paper"):
                raise ValueError(f"protocols: expected some of ('random', 'paper'), got {p!r}")
        if self.chunk_steps < 0:
            raise ValueError(f"chunk_steps: expected >= 0, got {self.chunk_steps}")
        if not self.scenes or not self.variants or not self.lr_scales or not self.protocols or not self.n_demos:
            raise ValueError("scenes, variants, lr_scales, protocols, n_demos: expected at least one each")
        if any(not 1 <= n <= scenes.MAX_DEMOS for n in self.n_demos):
            raise ValueError(f"n_demos: expected values in 1 .. {scenes.MAX_DEMOS}, got {self.n_demos}")
        if self.demos_dir and not Path(self.demos_dir).is_dir():
            raise ValueError(f"demos_dir: no such folder {self.demos_dir!r}")
        for name in ("seeds", "episodes", "eval_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not self.how or any(h not in ("mean", "sample", "mode") for h in self.how):
            raise ValueError(f"how: expected some of 'mean', 'sample', 'mode', got {self.how!r}")
        if any(not s > 0 for s in self.lr_scales):
            raise ValueError(f"lr_scales: expected > 0, got {self.lr_scales}")
        if not 0.0 <= self.weight_decay < float("inf"):
            raise ValueError(f"weight_decay: expected a finite value >= 0, got {self.weight_decay!r}")
        if self.hold_steps < 0 or self.hold_to < 0 or (self.hold_steps and self.hold_to):
            raise ValueError(f"hold_steps, hold_to: expected one of them >= 0 and the other 0, got {self.hold_steps}, "
                             f"{self.hold_to}")

    def hyper(self) -> scenes.Hyper:
        return scenes.hyper_of(self)


def demos_path(demos_dir: str, scene: str, protocol: str) -> str:
    """`<demos_dir>/<scene>.npz` (random protocol) or `<demos_dir>/<scene>_paper.npz`; "" without a folder."""
    if not demos_dir:
        return ""
    return str(Path(demos_dir) / (f"{scene}.npz" if protocol == "random" else f"{scene}_{protocol}.npz"))


def load_sweep_demos(scene: str, protocol: str, n_demos: int, config: Config, console: Console):
    """The first n_demos of the scene's dataset (`demos_path`), or fresh expert demonstrations."""
    demos, n = scenes.load_demos(scene, demos_path(config.demos_dir, scene, protocol), n_demos, protocol=protocol,
                                 backend=config.backend)
    if n < n_demos:
        raise ValueError(f"n_demos: {n_demos} asked for, the {scene} ({protocol}) dataset holds {n}")
    console.print(f"{scene} ({protocol}): {n} demonstrations, longest {int(np.asarray(demos.lengths).max())} steps")
    return demos, n


def cell_name(cell: dict[str, Any]) -> str:
    """'<scene>_<variant>_<protocol>_n<demos>': the file-name stem of a cell's checkpoints and examples."""
    return f"{cell['scene']}_{cell['variant']}_{cell.get('protocol', 'random')}_n{cell['n_demos']}"


def cell_run_name(cell: dict[str, Any], lr_scale: float, lr_scales: tuple[float, ...]) -> str:
    """The folder name of a cell's trained models under runs/: `cell_name`, plus `_lrx<scale>`
    when several learning-rate scales are swept."""
    return cell_name(cell) + (f"_lrx{lr_scale:g}" if len(lr_scales) > 1 else "")


def save_cell_runs(run_dir: Path, config: Config, cell: dict[str, Any], demos, states, loss: np.ndarray,
                   points: list[tuple[int, Any]], train_s: float) -> list[Path]:
    """Write one cell's trained models as `train` run folders, one per learning-rate scale:
    runs/<cell_run_name>/ with config.json (the `train` settings that reproduce it: its scene,
    variant, protocol, demonstrations and hyperparameters, the learning rate scaled), metrics.json
    (the dataset hash, loss) and checkpoints/seed_<j> (orbax), so `eval`, `side-by-side` and
    `bench --checkpoints` read them as they read a `train` run.

    Args:
      cell: scene, variant, protocol, n_demos.
      states, loss: the group's seed-stacked TrainState and its [P, n_steps] loss.
      points: (row in `states`, `armdn.scenes.Point`) of this variant's sweep points.
    """
    tcfg = scenes.train_config(cell["variant"], cell["scene"], config.hyper())
    hyper = dataclasses.asdict(config.hyper())
    folders = []
    for lr in sorted({p.lr_scale for _, p in points}, key=config.lr_scales.index):
        rows = [(i, p.seed) for i, p in points if p.lr_scale == lr]
        folder = run_dir / "runs" / cell_run_name(cell, lr, config.lr_scales)
        for i, seed in rows:
            save_checkpoint(folder / "checkpoints" / f"seed_{seed}", scenes.seed_state(states, i), tcfg)
        settings = {**cell, "demos": demos_path(config.demos_dir, cell["scene"], cell["protocol"]),
                    "seeds": len(rows), **hyper, "learning_rate": hyper["learning_rate"] * lr,
                    "backend": config.backend, "sweep": str(run_dir), "lr_scale": lr}
        write_json_atomic(folder / "config.json", settings)
        write_json_atomic(folder / "metrics.json", train_metrics(
            cell, demos, {**hyper, "learning_rate": settings["learning_rate"]}, train_s, loss[[i for i, _ in rows]]))
        folders.append(folder)
    return folders


def examples_name(cell: dict[str, Any]) -> str:
    """The file-name stem of a cell's examples: `cell_name`, then the evaluation's `how` unless "mean"."""
    how = cell.get("eval_how", "mean")
    return cell_name(cell) + ("" if how == "mean" else f"_{how}")


def row_label(cell: dict[str, Any]) -> str:
    """'variant (protocol, N demos)' of a result cell (a cell without a protocol: random), then the
    learning-rate scale unless 1 and the evaluation's `how` unless "mean"."""
    extra = "" if cell.get("lr_scale", 1.0) == 1.0 else f", lr x{cell['lr_scale']:g}"
    extra += "" if cell.get("eval_how", "mean") == "mean" else f", {cell['eval_how']}"
    return f"{cell['variant']} ({cell.get('protocol', 'random')}, {cell['n_demos']} demos{extra})"


def markdown(results: dict[str, Any]) -> str:
    """The success table: rows = variant (protocol, demonstrations), columns = scenes, cells =
    pooled rate [95% Wilson] [95% bootstrap over seeds] (per-seed rates)."""
    cells = results["cells"]
    scenes = list(dict.fromkeys(r["scene"] for r in cells))
    rows = list(dict.fromkeys(row_label(r) for r in cells))
    lines = ["Cells: pooled success [95% Wilson, episodes] {95% bootstrap, seeds and episodes} (per seed).", "",
             "| variant (protocol, demos) | " + " | ".join(scenes) + " |", "|---|" + "---|" * len(scenes)]
    for label in rows:
        row = []
        for s in scenes:
            cell = next((r for r in cells if r["scene"] == s and row_label(r) == label), None)
            if cell is None:
                row.append("–")
                continue
            sr = cell["success"]
            boot = sr.get("ci95_seeds")
            row.append(f"{100 * sr['rate']:.1f}% [{100 * sr['ci95'][0]:.1f}, {100 * sr['ci95'][1]:.1f}]"
                       + ("" if boot is None else f" {{{100 * boot[0]:.1f}, {100 * boot[1]:.1f}}}")
                       + " (" + " / ".join(f"{100 * p:.0f}" for p in sr["per_seed"]) + ")")
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    staged = [r for r in cells if r.get("stages")]
    if staged:
        lines += ["", "Where the episodes got to (`envs.stages.task_stages`; each stage implies the ones before):",
                  "", "| scene | variant (protocol, demos) | " + " | ".join(stages.STAGES)
                  + " | final xy error of grasped blocks (median) |", "|---|---|" + "---|" * (len(stages.STAGES) + 1)]
        for r in staged:
            st = r["stages"]
            err = st["xy_err_cm_median_grasped"]
            lines.append(f"| {r['scene']} | {row_label(r)} | " + " | ".join(f"{100 * st[k]:.1f}%" for k in stages.STAGES)
                         + f" | {'–' if err is None else f'{err:.1f} cm'} |")
    split = [r for r in cells if stages.success_by_line(r.get("success_by", {}))]
    if split:
        lines += ["", "Success by what the episode asked for (`envs.stages.episode_conditions`):", "",
                  "| scene | variant (protocol, demos) | success by condition |", "|---|---|---|"]
        lines += [f"| {r['scene']} | {row_label(r)} | {stages.success_by_line(r['success_by'])} |" for r in split]
    return "\n".join(lines) + "\n"


def plot_success(results: dict[str, Any], path: Path) -> Path:
    """Grouped bars: success per scene and variant with 95% Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = results["cells"]
    scenes = list(dict.fromkeys(r["scene"] for r in cells))
    variants = list(dict.fromkeys(row_label(r) for r in cells))
    fig, ax = plt.subplots(figsize=(1.8 + 2.2 * len(scenes), 3.6))
    w = 0.8 / len(variants)
    for j, v in enumerate(variants):
        xs, ys, lo, hi = [], [], [], []
        for i, s in enumerate(scenes):
            c = next((r for r in cells if r["scene"] == s and row_label(r) == v), None)
            if c is None:
                continue
            xs.append(i + (j - (len(variants) - 1) / 2) * w)
            ys.append(100 * c["success"]["rate"])
            lo.append(ys[-1] - 100 * c["success"]["ci95"][0])
            hi.append(100 * c["success"]["ci95"][1] - ys[-1])
        ax.bar(xs, ys, w, yerr=np.maximum(0.0, [lo, hi]), capsize=3, label=v)  # rounding can put a bound past the rate
    ax.set_xticks(range(len(scenes)), scenes)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, ncol=2)
    ax.set_title(f"armdn variants, {cells[0]['success']['n_episodes']} episodes per cell, 95% Wilson intervals", fontsize=9)
    fig.tight_layout()
    save_palette_png(fig, path, dpi=120)
    plt.close(fig)
    return path


def chunk_progress(progress: Progress, task, console: Console, label: str):
    """The `progress(done_steps, n_steps)` of `armdn.scenes.train_programs`: it moves the bar and,
    where the console is not a terminal (a log file, which shows no bar), prints one line per chunk
    with the seconds since training began."""
    t0 = time.perf_counter()

    def report(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)
        if not console.is_terminal:
            console.print(f"{label}: trained {done} of {total} steps ({time.perf_counter() - t0:.0f} s)")

    return report


def run(config: Config) -> dict[str, Any]:
    maybe_initialize()
    main = is_main_process()  # only process 0 writes (and prints); the others compute their shards
    console = Console(quiet=not main)
    run_dir = make_run_dir(config.out, "sweep") if main else None
    if main:
        write_json_atomic(run_dir / "config.json", config)
    devices = jax.devices()
    console.print(f"sweep: {len(devices)} {devices[0].platform} device(s), run folder {run_dir}")
    results: dict[str, Any] = {"device": f"{len(devices)} x {devices[0].device_kind}", "hyper": dataclasses.asdict(
        config.hyper()), "eval_seed": config.eval_seed, "cells": []}
    seeds = list(range(config.seeds))
    t_start = time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as progress:
        jobs = []  # one per (protocol, scene, demonstrations, head group): its training program and its data
        for protocol in config.protocols:
            for scene in config.scenes:
                all_demos, _ = load_sweep_demos(scene, protocol, max(config.n_demos), config, console)
                for n_demos in config.n_demos:
                    demos = scenes.first_demos(all_demos, n_demos)
                    for group in scenes.head_groups(config.variants):
                        gcfg = scenes.group_config(group, scene, config.hyper())
                        jobs.append({"protocol": protocol, "scene": scene, "n_demos": n_demos, "demos": demos,
                                     "group": group, "gcfg": gcfg,
                                     "name": cell_name({"scene": scene, "variant": "+".join(group), "protocol": protocol,
                                                        "n_demos": n_demos}),
                                     "program": scenes.group_program(group, scene, scenes.train_data(demos, gcfg), seeds,
                                                                     config.lr_scales, config.hyper())})
        # programs of one config and data shape (e.g. one head on two scenes held to one horizon) train as one
        for merged in scenes.merge_programs([j["program"] for j in jobs]):
            mine = [jobs[i] for i in merged]
            names = [j["name"] for j in mine]
            task = progress.add_task(f"{' + '.join(names)}: training {sum(len(j['program'].points) for j in mine)} models",
                                     total=None)
            t0 = time.perf_counter()
            trained_all = scenes.train_programs(
                [j["program"] for j in mine], mesh=sweep_mesh(), chunk_steps=config.chunk_steps,
                resume_dir=config.resume_dir or None,
                progress=chunk_progress(progress, task, console, " + ".join(names)))
            train_s = time.perf_counter() - t0
            if config.resume_dir:  # a resumed program: the seconds of every call that trained it
                train_s = scenes.checkpoint_train_s([j["program"] for j in mine], config.resume_dir) or train_s
            for job, trained in zip(mine, trained_all):
                protocol, scene, n_demos, demos, group, gcfg, gname = (job[k] for k in (
                    "protocol", "scene", "n_demos", "demos", "group", "gcfg", "name"))
                gpoints = job["program"].points
                max_len = int(np.asarray(demos.lengths).max())
                rows = {v: [i for i, p in enumerate(gpoints) if p.variant == v] for v in group}
                loss = np.asarray(trained.metrics["loss"])
                if main:
                    for v in group:
                        save_cell_runs(run_dir, config, {"scene": scene, "variant": v, "protocol": protocol,
                                                         "n_demos": n_demos}, demos, trained.state, loss,
                                       [(i, gpoints[i]) for i in rows[v]], train_s)
                for how in config.how:
                    progress.update(task, description=f"{gname}: evaluating ({how})",
                                    total=len(gpoints) * config.episodes, completed=0)
                    t0 = time.perf_counter()
                    ev, kept = evaluation.evaluate(gcfg, trained.state, scene, config.episodes, seed=config.eval_seed,
                                                   protocol=protocol, backend=config.backend, batch=config.eval_batch,
                                                   how=how, keep=4, progress=lambda k: progress.advance(task, k))
                    eval_s = time.perf_counter() - t0
                    others = [n for n in names if n != gname]
                    with_others = f" in one program with {', '.join(others)}" if others else ""
                    for variant in group:
                        vrows = rows[variant]
                        label = examples_name({"scene": scene, "variant": variant, "protocol": protocol,
                                               "n_demos": n_demos, "eval_how": how})
                        if main:
                            savez_atomic(run_dir / f"examples_{label}.npz",
                                         {"horizon": ev.horizon, **{k: v[vrows] for k, v in kept.items()},
                                          "seed": np.array([gpoints[i].seed for i in vrows]),
                                          "lr_scale": np.array([gpoints[i].lr_scale for i in vrows])})
                        for lr in config.lr_scales:
                            sel = [i for i in vrows if gpoints[i].lr_scale == lr]
                            cell = {"protocol": protocol, "scene": scene, "variant": variant, "lr_scale": lr,
                                    "seeds": seeds, "n_demos": n_demos,
                                    "demos": {"path": demos_path(config.demos_dir, scene, protocol) or "generated",
                                              "hash": scenes.dataset_hash(demos)},
                                    "longest_demo": max_len, "horizon": ev.horizon, "eval_how": how,
                                    "held_to": config.hold_to or (max_len + config.hold_steps if config.hold_steps else None),
                                    "trained_with": list(group), "program": names,
                                    "success": stats.success_summary(ev.success[sel]),
                                    "final_dist_cm_median": float(100 * np.median(ev.final_dist[sel])),
                                    "stages": stages.stage_summary({k: v[sel] for k, v in ev.stages.items()}),
                                    "success_by": stages.success_by(ev.success[sel], {k: v[sel] for k, v in ev.conditions.items()}),
                                    "loss_last": [float(loss[i, -50:].mean()) for i in sel],
                                    "train_s": train_s, "eval_s": eval_s}
                            results["cells"].append(cell)
                            sr = cell["success"]
                            console.print(f"{label} lr x{lr:g}: success {100 * sr['rate']:.1f}% "
                                          f"[{100 * sr['ci95'][0]:.1f}, {100 * sr['ci95'][1]:.1f}] over "
                                          f"{sr['n_episodes']} episodes, per seed "
                                          f"{np.round(100 * np.array(sr['per_seed']), 1).tolist()}, median "
                                          f"final distance {cell['final_dist_cm_median']:.1f} cm "
                                          f"(train {train_s:.0f} s, eval {eval_s:.0f} s; trained with "
                                          f"{'+'.join(group)}{with_others})")
                            if cell["stages"]:
                                console.print(f"  stages: {stages.stage_line(cell['stages'])}")
                            if by := stages.success_by_line(cell["success_by"]):
                                console.print(f"  success by {by}")
                    results["wall_s"] = time.perf_counter() - t_start
                    if main:  # after every reading: a sweep stopped later keeps what it finished
                        write_json_atomic(run_dir / "results.json", results)
                        (run_dir / "results.md").write_text(markdown(results))
                        plot_success(results, run_dir / "success.png")
            progress.remove_task(task)
    if not main:
        return results
    console.print(markdown(results))
    console.print(f"whole sweep {results.get('wall_s', 0):.0f} s; results: {run_dir / 'results.json'}, "
                  f"table: {run_dir / 'results.md'}, plot: {run_dir / 'success.png'}")
    return results
