"""`python -m experiments train`: train one armdn variant on one scene's demonstrations, several seeds.

    python -m experiments train --scene reach --variant ac_lstm_mdn --demos reach.npz --seeds 3

All seeds train as one `jax.jit(jax.vmap(train))` (sharded over the local devices). Writes a
run folder with config.json, checkpoints/seed_<i> (orbax: parameters, optimiser state, step,
normalisation statistics, config), metrics.json (final losses, timing) and loss.png; evaluate
it with `python -m experiments eval --run <folder>`.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

import envs
from armdn import scenes
from armdn.checkpoint import save_checkpoint
from experiments.runs import make_run_dir, train_metrics
from lfd_common.io import save_palette_png, write_json_atomic


@dataclasses.dataclass(frozen=True)
class Config:
    scene: str = dataclasses.field(default="reach", metadata={"help": "scene", "choices": envs.TASKS})
    variant: str = dataclasses.field(default="ac_lstm_mdn", metadata={"help": "model variant", "choices": tuple(scenes.VARIANTS)})
    demos: str = dataclasses.field(default="", metadata={
        "help": "dataset (.npz, envs.data format; empty: generate N_DEMOS with the expert)"})
    protocol: str = dataclasses.field(default="random", metadata={
        "help": "scene protocol of the demonstrations and evaluation (envs.make)", "choices": ("random", "paper")})
    n_demos: int = dataclasses.field(default=50, metadata={"help": "demonstrations used (at most 500)"})
    seeds: int = dataclasses.field(default=3, metadata={"help": "training seeds 0 .. SEEDS-1"})
    hidden: int = dataclasses.field(default=scenes.Hyper.hidden, metadata={"help": "LSTM hidden units per layer"})
    n_components: int = dataclasses.field(default=scenes.Hyper.n_components, metadata={"help": "mixture components"})
    u: int = dataclasses.field(default=scenes.Hyper.u, metadata={"help": "auto-conditioning ground-truth steps"})
    v: int = dataclasses.field(default=scenes.Hyper.v, metadata={"help": "auto-conditioning self-fed steps"})
    n_steps: int = dataclasses.field(default=scenes.Hyper.n_steps, metadata={"help": "optimiser steps"})
    learning_rate: float = dataclasses.field(default=scenes.Hyper.learning_rate, metadata={"help": "Adam learning rate"})
    lr_schedule: str = dataclasses.field(default=scenes.Hyper.lr_schedule, metadata={
        "help": "learning rate over the run: constant or cosine (to 0 at the last step)", "choices": ("constant", "cosine")})
    nll_beta: float = dataclasses.field(default=scenes.Hyper.nll_beta, metadata={
        "help": "beta-NLL exponent for the MDN heads (0: the plain NLL)"})
    weight_decay: float = dataclasses.field(default=scenes.Hyper.weight_decay, metadata={
        "help": "decoupled weight decay of the weight matrices (AdamW; 0: Adam)"})
    min_scale: float = dataclasses.field(default=scenes.Hyper.min_scale, metadata={
        "help": "lower bound on the MDN sigmas (normalised units)"})
    feedback: str = dataclasses.field(default=scenes.Hyper.feedback, metadata={
        "help": "auto-conditioning: prediction fed back", "choices": ("mean", "sample", "mode")})
    stop_gradient: bool = dataclasses.field(default=scenes.Hyper.stop_gradient, metadata={
        "help": "auto-conditioning: fed-back predictions are constants for the gradient"})
    phi_input: str = dataclasses.field(default=scenes.Hyper.phi_input, metadata={
        "help": "auto-conditioning: phi on self-fed steps from the demonstration or moved by the fed-back commands",
        "choices": ("data", "fed")})
    hold_steps: int = dataclasses.field(default=scenes.Hyper.hold_steps, metadata={
        "help": "training sequences held at their final state for this many steps past the demonstration's end"})
    hold_to: int = dataclasses.field(default=scenes.Hyper.hold_to, metadata={
        "help": "if > 0, training sequences held at their final state to this many steps instead (at least the "
                "longest demonstration); one horizon for every scene, so that their programs merge"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend for generated demos", "choices": ("auto", "jax", "warp")})
    out: str = dataclasses.field(default="runs", metadata={"help": "folder in which the run folder is made"})

    def __post_init__(self):
        if self.scene not in envs.TASKS:
            raise ValueError(f"scene: expected one of {envs.TASKS}, got {self.scene!r}")
        if self.variant not in scenes.VARIANTS:
            raise ValueError(f"variant: expected one of {tuple(scenes.VARIANTS)}, got {self.variant!r}")
        if not 1 <= self.n_demos <= scenes.MAX_DEMOS:
            raise ValueError(f"n_demos: expected 1 .. {scenes.MAX_DEMOS}, got {self.n_demos}")
        if self.seeds < 1:
            raise ValueError(f"seeds: expected >= 1, got {self.seeds}")
        if self.demos and not Path(self.demos).is_file():
            raise ValueError(f"demos: no such file {self.demos!r}")

    def hyper(self) -> scenes.Hyper:
        return scenes.hyper_of(self)


def plot_loss(loss: np.ndarray, path: Path, title: str) -> Path:
    """Training loss per seed (moving average over 25 steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    k = min(25, loss.shape[1])
    for i, l in enumerate(loss):
        ax.plot(np.convolve(l, np.ones(k) / k, mode="valid"), label=f"seed {i}", lw=1)
    ax.set_xlabel("step")
    ax.set_ylabel("loss (NLL or MSE, normalised units)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_palette_png(fig, path, dpi=120)
    plt.close(fig)
    return path


def run(config: Config) -> dict[str, Any]:
    console = Console()
    run_dir = make_run_dir(config.out, f"train-{config.scene}-{config.variant}")
    write_json_atomic(run_dir / "config.json", config)
    demos, n = scenes.load_demos(config.scene, config.demos, config.n_demos, protocol=config.protocol,
                                 backend=config.backend)
    tcfg = scenes.train_config(config.variant, config.scene, config.hyper())
    data = scenes.train_data(demos, tcfg)
    with console.status(f"training {config.seeds} seeds of {config.variant} on {n} {config.scene} demonstrations ..."):
        t0 = time.perf_counter()
        result = scenes.train_seeds(tcfg, data, list(range(config.seeds)))
        wall = time.perf_counter() - t0
    for i in range(config.seeds):
        save_checkpoint(run_dir / "checkpoints" / f"seed_{i}", scenes.seed_state(result.state, i), tcfg)
    loss = np.asarray(result.metrics["loss"])
    metrics = train_metrics({"scene": config.scene, "protocol": config.protocol, "variant": config.variant,
                             "n_demos": n}, demos, dataclasses.asdict(config.hyper()), wall, loss)
    write_json_atomic(run_dir / "metrics.json", metrics)
    png = plot_loss(loss, run_dir / "loss.png", f"{config.variant} on {config.scene} ({n} demos)")
    console.print(f"trained {config.seeds} seeds in {wall:.0f} s; final loss {np.round(metrics['loss_last'], 3).tolist()}")
    console.print(f"run folder: {run_dir} (loss plot {png}); evaluate: python -m experiments eval --run {run_dir}")
    return metrics
