"""Generate scripted-expert demonstrations of one scene and write them as a dataset (.npz).

    python -m experiments demos --task pick_place --n 50 --out experiments/results/demos/pick_place.npz

The expert (envs.expert) plans minimum-jerk task-space segments, solves IK and executes them in
the MJX scene, in batches of --batch episodes under one jit(vmap); the file format is
envs/data.py's. A summary (success rate, grasp modes, timing) is written beside the dataset.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from envs import data, render
from envs.core import TASKS
from lfd_common.io import write_json_atomic


@dataclasses.dataclass(frozen=True)
class Config:
    task: str = dataclasses.field(default="pick_place", metadata={
        "help": "scene: reach, pick_place or stack", "choices": TASKS})
    protocol: str = dataclasses.field(default="random", metadata={
        "help": "scene protocol: random (randomised scenes) or paper (the paper's presets; envs.make)",
        "choices": ("random", "paper")})
    n: int = dataclasses.field(default=50, metadata={"help": "number of demonstrations"})
    out: str = dataclasses.field(default="experiments/results/demos/demos.npz",
                                 metadata={"help": "output .npz path (written atomically)"})
    seed: int = dataclasses.field(default=0, metadata={"help": "PRNG seed"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})
    batch: int = dataclasses.field(default=64, metadata={"help": "episodes simulated together"})
    goal_change_prob: float = dataclasses.field(default=-1.0, metadata={
        "help": "probability of a mid-episode goal change (negative: the scene's default)"})
    only_success: bool = dataclasses.field(default=False, metadata={
        "help": "keep only successful demonstrations (more batches are run until n are collected)"})
    plot: int = dataclasses.field(default=4, metadata={
        "help": "plot the end-effector paths of the first PLOT demonstrations (PNG beside the dataset)"})
    render: bool = dataclasses.field(default=False, metadata={
        "help": "render the first demonstration (mp4 + PNG strip beside the dataset; needs EGL/OSMesa)"})

    def __post_init__(self):
        if self.n < 1 or self.batch < 1:
            raise ValueError(f"n, batch: expected >= 1, got {self.n}, {self.batch}")
        if not self.out.endswith(".npz"):
            raise ValueError(f"out: expected a .npz path, got {self.out!r}")


PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "warp-lang", "numpy")


def package_versions() -> dict[str, str | None]:
    """The installed versions of the packages that compute a dataset (None where absent)."""
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def generate(config: Config, progress=None):
    """Run the expert as `config` asks (`envs.data.generate`); return (Demos, summary dict)."""
    return data.generate(config.task, config.n, protocol=config.protocol, seed=config.seed, backend=config.backend,
                         batch=config.batch, goal_change_prob=config.goal_change_prob,
                         only_success=config.only_success, n_first=max(config.plot, 1), progress=progress)


def run(config: Config) -> dict:
    console = Console()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console) as bar:
        task = bar.add_task(f"{config.task} demos", total=config.n, info="compiling...")
        demos, summary = generate(config, lambda k, t: bar.update(task, completed=k, info=f"{t} episodes run"))
    first = summary.pop("_first")
    path = data.save(config.out, demos)
    out = Path(config.out)
    if config.plot > 0:
        n = min(config.plot, config.n)
        L = int(first["length"][:n].max())
        png = render.plot_ee_path(first["ee_pos"][:n], first["goal"][:n], out.with_suffix(".paths.png"),
                                  title=f"{config.task}: expert end-effector paths (goal changes marked)", length=L)
        summary["path_plot"] = str(png)
    if config.render:
        ok, why = render.gl_available()
        if ok:
            L = int(first["length"][0])
            frames = render.render_frames(config.task, first["sim_qpos"][0, :L], first["goal"][0, :L])
            summary["strip"] = str(render.save_strip(frames, out.with_suffix(".strip.png"), n=8))
            try:
                summary["video"] = str(render.save_mp4(frames, out.with_suffix(".mp4"), fps=1 / 0.025))
            except RuntimeError as e:
                console.print(f"[yellow]no mp4: {e}")
        else:
            console.print(f"[yellow]not rendering: {why}")
    summary["packages"] = package_versions()  # a dataset's floats (and hash) depend on them
    write_json_atomic(Path(config.out).with_suffix(".summary.json"), {"config": dataclasses.asdict(config), **summary})
    console.print(f"wrote {path}: {config.n} demonstrations of {config.task}, expert success "
                  f"{summary['success_rate']:.1%} over {summary['episodes_run']} episodes "
                  f"({summary['seconds']:.0f} s, backend {summary['backend']})")
    return summary
