"""`python -m experiments hsmm-scenes`: TP-HSMM skills sequenced for pick-and-place and stacking in the MJX scenes.

The pipeline of "Fast Learning and Sequencing of Object-centric Manipulation Skills" (Rozo, Guo
et al.) in the Sawyer scenes, with `experiments/hsmm_skills.py`'s structure:

1. Demonstrations: an `envs.data` dataset per scene (`--pick-place-demos PATH`, `--stack-demos
   PATH`) or fresh ones from the scripted expert under the command's protocol
   (`experiments.demos.generate`); `--n-demos` of them (50 by default, at most 500).
2. Skills, learned separately from the expert's phase labels (reach, grasp, transport, place,
   release), each a TP-HSMM (`hsmm.learn.fit`, k-means initialisation with restarts) over the
   task-space point xi = (p [3], g, s): p the commanded end-effector position (FK of the joint
   targets), g the gripper command, s in [0, 1] the progress of the wrist rotation from the home
   orientation R_0 to the grasp orientation R_g (s = angle(R_0, R) / angle(R_0, R_g)). Frames
   (A_p, b_p) from the demos' frames_A / frames_b act on p and leave (g, s) unchanged:
   reach, grasp: (world, object); transport: (object, target); place: (target); release:
   (target, grasp), the grasp frame being the grasp orientation R_g at the target's origin, in
   which the retreat after a release is one path whichever face of the block was grasped
   (`hsmm.scenes.frames_by_name`).
   The grasp has two modes (from above, from the side): one reach and one release skill hold
   both modes (their paths differ: descent from above or from the side, retreat up or back),
   the grasp skill itself is one skill whose two modes lie 6 mm apart in position; each state
   is labelled by the share of each mode's demonstrations that enter it (`hsmm.scenes.mode_visits`),
   and a plan uses the states of its task's mode (`hsmm.scenes.mode_states`). The
   grasp orientation of each mode is learned in the object's frame, R_rel = A_obj^T R_g (a robust
   mean over that mode's demonstrations, `hsmm.scenes.grasp_rotations`).
3. Sequencing: `hsmm.cascade` (KL transitions, pair normalisation), the modified Viterbi
   (`hsmm.plan`) from the robot's start xi_0 = (p_home, 0, 0) to a goal with the gripper open
   and the wrist turned (g = 0, s = 1, last state an end state of release) at the episode's
   object / target poses, over the states of the grasp mode the episode's task asks for
   (`info["grasp_mode"]`, the mode the expert and armdn's psi get; `allowed`: a state whose data is
   at least 25% of a mode belongs to it), LQT (`hsmm.lqt.track`) for a smooth path, the learned
   grasp orientation of that mode at the episode's object frame (A_obj R_rel, slerped from R_0
   by s), IK (`envs.sawyer.ik_path`), and an open-loop replay of the joint targets + gripper
   commands by step index (`hsmm.scene_planner.plan_batch`, `hsmm.scene_planner.replay`).
   When the target moves mid-episode (`--protocol paper`: in every episode, once the block is
   lifted 2 cm; `--goal-change-prob P`: at a random time), the skills after the grasp are
   planned again from the episode's state at the moved target (`--replan true`, the default;
   `hsmm.scene_replan`).
4. Baseline: the same skills executed independently (`hsmm.independent`: each skill's
   forward-variable reproduction from where the previous one ended), executed (and replanned)
   the same way.
5. Metrics over fresh episodes (reset keys `jax.random.split(jax.random.key(seed), n)`, a seed
   the demonstrations did not use): success rate with a 95% Wilson interval and the final
   distance of the block to the target, for the plan, the independent skills and the expert on
   the same episodes (`hsmm.scene_planner.evaluate`), and how many episodes were replanned.
   Writes results.json (with the protocol, the goal-change settings and the replanning) and a
   top/side-view plot of gripper paths.

The learned skills are saved as `<out>/skills_<scene>.npz` (`hsmm.scenes.save_model`; read back
with `hsmm.scenes.load_model`).

Scenes are made by `envs.make(scene, protocol=--protocol)`. Under "random" the evaluation
episodes have no target change unless `--goal-change-prob` asks for one; under "paper" the
protocol's own (every episode, lift trigger) applies unless `--goal-change-prob` overrides it.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from envs import data, stages
from envs.core import ABOVE, MANIPULATION, SIDE
from envs.expert import PHASE_NAMES
from experiments import demos as demos_cmd
from experiments.cli import add_config_arguments, config_from_args
from hsmm import scene_planner, scenes
from hsmm.scene_planner import Evaluation
from hsmm.scenes import MAX_DEMOS, N_DEMOS  # by name: Config's field `scenes` hides the module in its body
from lfd_common.io import save_palette_png, write_json_atomic
from lfd_common.stats import wilson_interval

RESULTS = Path(__file__).resolve().parent / "results" / "hsmm_scenes"


@dataclasses.dataclass(frozen=True)
class Config:
    scenes: tuple[str, ...] = dataclasses.field(default=MANIPULATION, metadata={
        "help": "scenes to run (pick_place, stack)"})
    pick_place_demos: str = dataclasses.field(default="", metadata={
        "help": "pick_place dataset (.npz, envs.data); empty: generate with the expert (seed --demo-seed)"})
    stack_demos: str = dataclasses.field(default="", metadata={
        "help": "stack dataset (.npz, envs.data); empty: generate with the expert (seed --demo-seed)"})
    protocol: str = dataclasses.field(default="random", metadata={
        "help": "scene protocol (envs.make) of the evaluation episodes and of generated demonstrations: random "
                "(randomised poses and grasp modes) or paper (preset block, top grasps, target moved after the grasp)",
        "choices": ("random", "paper")})
    n_demos: int = dataclasses.field(default=N_DEMOS, metadata={
        "help": f"demonstrations per scene (at most {MAX_DEMOS})"})
    demo_seed: int = dataclasses.field(default=0, metadata={"help": "PRNG seed of generated demonstrations"})
    n_states: tuple[int, ...] = dataclasses.field(default=(10, 3, 6, 3, 6), metadata={
        "help": "HSMM states of reach, grasp, transport, place, release"})
    n_iter: int = dataclasses.field(default=30, metadata={"help": "EM iterations per skill"})
    n_init: int = dataclasses.field(default=4, metadata={"help": "k-means restarts per skill (best kept)"})
    reg: float = dataclasses.field(default=1e-5, metadata={"help": "covariance regularisation (m^2)"})
    alpha: float = dataclasses.field(default=1.0, metadata={"help": "KL blending constant of the cascade"})
    lqt_r: float = dataclasses.field(default=1e-2, metadata={"help": "LQT control weight (double integrator)"})
    n_episodes: int = dataclasses.field(default=1000, metadata={"help": "evaluation episodes per scene"})
    batch: int = dataclasses.field(default=64, metadata={
        "help": "episodes simulated together (on the CPU Warp backend, batches of 250 stalled in the rollout)"})
    seed: int = dataclasses.field(default=1, metadata={"help": "PRNG seed of the evaluation episodes' reset keys"})
    n_expert: int = dataclasses.field(default=250, metadata={
        "help": "episodes (the first ones) also run by the scripted expert, as a reference (0: none)"})
    goal_change_prob: float = dataclasses.field(default=-1.0, metadata={
        "help": "probability of a mid-episode target change in the evaluation episodes; negative: the protocol's "
                "for this command (random: 0; paper: 1, once the block is lifted)"})
    replan: bool = dataclasses.field(default=True, metadata={
        "help": "replan the skills after the grasp when the target moves (false: follow the reset plan)"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})
    n_plot: int = dataclasses.field(default=4, metadata={"help": "episodes drawn in the path plot"})
    out: str = dataclasses.field(default=str(RESULTS), metadata={"help": "output folder (results.json, plots)"})

    def __post_init__(self):
        bad = [s for s in self.scenes if s not in MANIPULATION]
        if not self.scenes or bad:
            raise ValueError(f"scenes: expected some of {MANIPULATION}, got {self.scenes!r}")
        if not 1 <= self.n_demos <= MAX_DEMOS:
            raise ValueError(f"n_demos: expected 1..{MAX_DEMOS}, got {self.n_demos}")
        if len(self.n_states) != len(PHASE_NAMES) or min(self.n_states) < 2:
            raise ValueError(f"n_states: expected {len(PHASE_NAMES)} ints >= 2 ({PHASE_NAMES}), got {self.n_states}")
        for name in ("n_episodes", "batch", "n_iter", "n_init"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        for name in ("n_expert", "n_plot"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if self.seed == self.demo_seed and not (self.pick_place_demos and self.stack_demos):
            raise ValueError(f"seed: the evaluation seed must differ from the demonstrations' (demo_seed = "
                             f"{self.demo_seed}), got {self.seed}")
        if not self.goal_change_prob <= 1.0:
            raise ValueError(f"goal_change_prob: expected <= 1 (negative: the protocol's), got {self.goal_change_prob}")
        if self.protocol not in ("random", "paper"):
            raise ValueError(f"protocol: expected 'random' or 'paper', got {self.protocol!r}")

    def env_goal_change_prob(self) -> float | None:
        """What `hsmm.scene_planner.make_env` gets: the flag, or for a negative flag 0 under
        "random" and None (the protocol's) under "paper"."""
        if self.goal_change_prob >= 0:
            return self.goal_change_prob
        return None if self.protocol == "paper" else 0.0


# --------------------------------------------------------------------------- demonstrations


def load_or_generate_demos(scene: str, path: str = "", n: int = N_DEMOS, seed: int = 0, protocol: str = "random") -> data.Demos:
    """The scene's demonstrations: the first n of the dataset at `path` (`hsmm.scenes.load_demos`)
    or, with no path, n fresh expert demonstrations under `protocol` (`experiments.demos.generate`,
    PRNG seed `seed`).

    Raises:
      ValueError: unknown scene, a missing / invalid file, a dataset of another scene, n outside 1..MAX_DEMOS.
    """
    if path:
        return scenes.load_demos(scene, path, n)
    scenes.check_scene(scene)
    n = scenes.check_n_demos(n)
    out, _ = demos_cmd.generate(demos_cmd.Config(task=scene, protocol=protocol, n=n, seed=int(seed),
                                                 batch=min(64, n), plot=0, out="unused.npz"))
    return out


# --------------------------------------------------------------------------- metrics


def summarize(ev: Evaluation) -> dict[str, Any]:
    n = len(ev.success)
    k = int(np.sum(ev.success))
    lo, hi = wilson_interval(k, n)
    d = ev.final_dist
    out = {"episodes": n, "successes": k, "success_rate": k / n, "success_ci95": [lo, hi],
           "final_dist_mean": float(np.mean(d)), "final_dist_median": float(np.median(d)),
           "final_dist_p90": float(np.quantile(d, 0.9))}
    if ev.replanned is not None and np.all(ev.mode >= 0):  # the hsmm methods (the expert follows its own schedule)
        r = np.asarray(ev.replanned, bool)
        out["replanned"] = int(np.sum(r))
        out["success_rate_replanned"] = float(np.mean(ev.success[r])) if np.any(r) else None
        out["final_dist_mean_replanned"] = float(np.mean(d[r])) if np.any(r) else None
    if np.all(ev.mode >= 0):
        out["side_grasp_fraction"] = float(np.mean(ev.mode == SIDE))
        out["success_by_mode"] = {m: (float(np.mean(ev.success[ev.mode == i])) if np.any(ev.mode == i) else None)
                                  for i, m in ((ABOVE, "above"), (SIDE, "side"))}
        out["stages_by"] = stages.stages_by(ev.stages or {}, {"grasp_mode": ev.mode})
    out["stages"] = stages.stage_summary(ev.stages or {})
    return out


# --------------------------------------------------------------------------- plot


def plot_paths(out: Path, scene: str, init: dict, evals: dict[str, Evaluation], n: int,
               moved_to: np.ndarray | None = None) -> Path:
    """Top and side views of the executed gripper paths of the first n episodes; moved_to [n, 3]:
    where each episode's target moves (NaN rows: it stays)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = {"plan": ("tab:blue", "-"), "independent": ("tab:red", "--"), "expert": ("0.3", ":")}
    n = min(n, *(len(e.ee_pos) for e in evals.values()))
    fig, axes = plt.subplots(2, n, figsize=(4 * n, 7.5), squeeze=False)
    for i in range(n):
        blk = np.asarray(init["block_pos"][i])
        tgt = np.asarray(init["phi"][i, 3:6])
        for row, (a, b, lab) in enumerate(((0, 1, "y"), (0, 2, "z"))):
            ax = axes[row, i]
            for name, ev in evals.items():
                c, ls = styles[name]
                p = ev.ee_pos[i]
                extra = f" ({'side' if ev.mode[i] == SIDE else 'above'})" if ev.mode[i] >= 0 else ""
                ax.plot(p[:, a], p[:, b], ls, color=c, lw=1.5, label=f"{name}{extra}")
            ax.plot(blk[a], blk[b], "s", color="tab:blue", ms=8, label="block")
            ax.plot(tgt[a], tgt[b], "*", color="tab:green", ms=12, label="target" if scene == "pick_place" else "base")
            if moved_to is not None and np.all(np.isfinite(moved_to[i])):
                ax.plot(moved_to[i, a], moved_to[i, b], "*", color="tab:orange", ms=12, label="moved target")
            ax.set_xlabel("x (m)")
            ax.set_ylabel(f"{lab} (m)")
            ax.set_aspect("equal")
            if row == 0:
                ok = ", ".join(f"{k} {'ok' if bool(v.success[i]) else 'fail'}" for k, v in evals.items())
                ax.set_title(f"episode {i}: {ok}", fontsize=8)
            if i == 0:
                ax.legend(fontsize=6)
    fig.suptitle(f"{scene}: executed gripper paths, top view (upper) and side view (lower)", fontsize=10)
    fig.tight_layout()
    save_palette_png(fig, out, dpi=100)  # makes the parent folder
    plt.close(fig)
    return out


# --------------------------------------------------------------------------- the experiment


def run_scene(config: Config, scene: str, out: Path, bar=None) -> dict[str, Any]:
    path = {"pick_place": config.pick_place_demos, "stack": config.stack_demos}[scene]
    t0 = time.perf_counter()
    demos = load_or_generate_demos(scene, path, config.n_demos, config.demo_seed, config.protocol)
    t_demos = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = scenes.learn_skills(scene, demos, config.n_states, n_iter=config.n_iter, n_init=config.n_init,
                                reg=config.reg, key=jax.random.key(config.demo_seed))
    t_learn = time.perf_counter() - t0
    # reusable: hsmm.scenes.load_model, the closed-loop benchmark
    skills_path = scenes.save_model(out / f"skills_{scene}.npz", model)
    env = scene_planner.make_env(scene, config.batch, config.backend, config.env_goal_change_prob(), config.protocol)
    replan = config.replan and env.config.goal_change_prob > 0
    keys = jax.random.split(jax.random.key(config.seed), config.n_episodes)
    evals, secs = {}, {}
    runs = [("plan", keys), ("independent", keys)]
    if config.n_expert > 0:
        runs.append(("expert", keys[:config.n_expert]))
    for method, ks in runs:
        task = bar.add_task(f"{scene}: {method}", total=len(ks)) if bar is not None else None
        t0 = time.perf_counter()
        evals[method] = scene_planner.evaluate(env, model, ks, method, batch=config.batch, alpha=config.alpha,
                                               lqt_r=config.lqt_r, n_keep=config.n_plot, replan=replan,
                                               progress=(lambda k, t=task: bar.update(t, completed=k)) if bar else None)
        secs[method] = time.perf_counter() - t0
    png = None
    if config.n_plot > 0:
        init = scene_planner.initial_conditions(env, keys[:config.n_plot])
        reset = jax.jit(jax.vmap(env.reset))(keys[:config.n_plot])  # the target each episode's moves to, if it does
        goal_0, goal_1 = np.asarray(reset.info["goal_0"]), np.asarray(reset.info["goal_1"])
        moves = np.asarray(reset.info["change_armed"]) & (np.linalg.norm(goal_1 - goal_0, axis=1) > 1e-3)  # stack's goal stays
        moved = np.where(moves[:, None], goal_1, np.nan)
        png = plot_paths(out / f"{scene}_paths.png", scene, init, evals, config.n_plot, moved)
    n_same = min(config.n_expert, config.n_episodes)
    res = {
        "protocol": env.config.protocol,
        "goal_change": {"prob": float(env.config.goal_change_prob), "trigger": env.config.goal_change_trigger,
                        "time_s": list(env.config.goal_change_time), "lift_height_m": float(env.config.lift_height)},
        "replan": replan,
        "demos": {"source": path or f"generated (seed {config.demo_seed})", "protocol": str(demos.protocol),
                  "n": int(len(demos.lengths)),
                  "grasp_modes": {str(m): int(c) for m, c in zip(*np.unique(demos.grasp_mode, return_counts=True))},
                  "seconds": t_demos},
        "skills": {name: {"frames": list(s.frame_names), "n_states": s.n_states, "start_states": list(s.start_states),
                          "end_states": list(s.end_states), "mean_length": float(s.mean_length),
                          "mode_visits": {m: [None if np.isnan(v) else round(float(v), 3) for v in model.mode_visits[j][i]]
                                          for i, m in ((ABOVE, "top"), (SIDE, "side"))},
                          "em_log_likelihood_first_last": [float(model.log_likelihood[j][0]),
                                                           float(model.log_likelihood[j][-1])]}
                   for j, (name, s) in enumerate(zip(PHASE_NAMES, model.skills))},
        "grasp_rotation_in_object_frame": {m: np.round(model.grasp_rotation[i], 4).tolist()
                                           for i, m in ((ABOVE, "above"), (SIDE, "side"))},
        "learn_seconds": t_learn, "plan_horizon": scene_planner.plan_horizon(model),
        "env_horizon": int(env.config.horizon),
        "backend": env.impl, "eval_seconds": secs,
        **{method: summarize(ev) for method, ev in evals.items()},
        "plan_closer_than_independent": bool(np.mean(evals["plan"].final_dist) < np.mean(evals["independent"].final_dist)),
        "plot": None if png is None else str(png), "skills_file": str(skills_path),
    }
    if "expert" in evals:
        res["plan_on_expert_episodes"] = summarize(Evaluation(evals["plan"].success[:n_same],
                                                              evals["plan"].final_dist[:n_same],
                                                              evals["plan"].mode[:n_same], np.zeros(0), np.zeros(0),
                                                              evals["plan"].replanned[:n_same]))
    return res


def run(config: Config) -> dict[str, Any]:
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    console = Console()
    results: dict[str, Any] = {"config": dataclasses.asdict(config), "protocol": config.protocol,
                               "device": jax.devices()[0].device_kind,
                               "jax_backend": jax.default_backend(), "reset_keys":
                               f"jax.random.split(jax.random.key({config.seed}), {config.n_episodes})"}
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=console) as bar:
        for scene in config.scenes:
            console.print(f"{scene}: demonstrations and skills ...")
            results[scene] = run_scene(config, scene, out, bar)
            results["seconds"] = time.perf_counter() - t0
            path = write_json_atomic(out / "results.json", results)  # after each scene
    table = Table(title=f"TP-HSMM skills in the MJX scenes, protocol {config.protocol} (success, 95% Wilson CI; "
                        "mean final block distance; episodes replanned after the target moved)")
    for col in ("scene", "method", "episodes", "success", "95% CI", "final dist (m)", "replanned"):
        table.add_column(col)
    for scene in config.scenes:
        for method in ("plan", "independent", "expert"):
            if method in results[scene]:
                m = results[scene][method]
                table.add_row(scene, method, str(m["episodes"]), f"{m['success_rate']:.1%}",
                              f"[{m['success_ci95'][0]:.1%}, {m['success_ci95'][1]:.1%}]", f"{m['final_dist_mean']:.4f}",
                              str(m.get("replanned", "-")))
    console.print(table)
    console.print(f"wrote {path} and the plots in {out}")
    return results


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """`python -m experiments.hsmm_scenes [flags]` (the same flags as the subcommand)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.hsmm_scenes", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_arguments(parser, Config)
    return run(config_from_args(Config, parser.parse_args(argv)))


if __name__ == "__main__":
    main()
