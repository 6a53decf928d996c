"""`python -m experiments side-by-side`: a trained armdn run and the TP-HSMM plan on the same episodes.

    python -m experiments train --scene pick_place --protocol paper --demos pp_paper.npz --n-demos 200 ...
    python -m experiments side-by-side --run runs/train-pick_place-ac_lstm_mdn-<stamp> --episodes 1000

Both methods run in one env (`armdn.evaluation.make_env`: the run's scene and protocol, the
target change on: under "paper" once the block is lifted 2 cm, under "random" at 2.7-3.7 s in
every pick_place episode; stacking has none), at one horizon (`--horizon`, 0: the scene's
evaluation horizon, longer than every demonstration) and in the episodes `env.reset(k)` for k
in split(key(--seed), --episodes):

- armdn: every seed of the `train` run folder (`--run`), closed loop (`armdn.evaluation.evaluate`
  with these reset keys; the prediction `--how`);
- hsmm: skills learned here from the first `--hsmm-demos` (50 by default, at most 500) of the same
  demonstrations the run was trained on (`hsmm.scenes.learn_skills`, `hsmm-scenes`' settings),
  or read from `--hsmm-skills`; the sequenced plan ("plan") and, with `--independent`, the
  skills run one after the other ("independent"), replanned from the episode's state when the
  target moves (`hsmm.scene_planner.evaluate`).

What each method is given is written into the JSON (`GIVEN`, the demonstrations' file and hashes,
the armdn training config, the hsmm skill settings); both see the same task: the block's pose
(position and yaw) and the target (pick_place) or the other block (stack), and the grasp mode
the task asks for. Writes side_by_side_<scene>_<protocol>.json (success per method with its 95%
Wilson interval, per armdn seed, by grasp mode; final block distances) and a bar plot of it.

Evaluation episodes are kept apart from the demonstrations by what they start from, not by
seed numbers (a dataset does not store its seed, and demonstration resets derive their keys
from the seed differently): `check_episodes_apart` refuses the run, before any rollout, when an
evaluation episode's task input at reset (obs["phi"]; in pick_place the block and target
positions and the block's yaw) equals a demonstration's first phi within `EPISODE_TOL`. The
same reset key reproduces phi to float precision; two independent resets agree in every entry
within 1e-4 with negligible probability (under "paper" the block's pose is preset, and the
target still differs). The hsmm demonstrations are the first of armdn's, so one check covers both
(skills read from `--hsmm-skills` come from demonstrations this check does not see).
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

from armdn import evaluation, scenes
from envs import stages
from envs.core import MANIPULATION
from experiments.evaluate import restore_seeds
from hsmm import scene_planner
from hsmm import scenes as hsmm_scenes
from lfd_common import stats
from lfd_common.io import file_sha256, save_palette_png, write_json_atomic

EPISODE_TOL = 1e-4  # max |phi_eval(reset) - phi_demo(0)| below which two episodes are the same

GIVEN = {
    "armdn": "at every step the last joint-target increment and gripper command it sent, phi = obs['phi'] with "
             "its points relative to the measured end effector (the block's xyz, the target's or the bottom block's "
             "xyz, the target as it moves; then cos and sin of the block's yaw) and psi = obs['psi'] (the task and "
             "the grasp mode asked for)",
    "hsmm": "at reset the task frames (world; the block's pose: R_z(yaw) and position; the target or the bottom "
            "block) and the grasp mode asked for (info['grasp_mode'], the mode psi names); when the target moves, "
            "the moved target (from phi) and the arm's commanded joints and measured joint state to replan from",
}


@dataclasses.dataclass(frozen=True)
class Config:
    run: str = dataclasses.field(default="", metadata={"help": "a `train` run folder of a pick_place or stack scene"})
    hsmm_skills: str = dataclasses.field(default="", metadata={
        "help": "skills file (`hsmm-scenes`' skills_<scene>.npz); empty: learn them from the run's demonstrations"})
    hsmm_demos: int = dataclasses.field(default=hsmm_scenes.N_DEMOS, metadata={
        "help": f"the first demonstrations the skills are learned from (at most {hsmm_scenes.MAX_DEMOS})"})
    independent: bool = dataclasses.field(default=False, metadata={
        "help": "also run the hsmm skills one after the other (the sequencing paper's baseline)"})
    episodes: int = dataclasses.field(default=1000, metadata={"help": "evaluation episodes"})
    seed: int = dataclasses.field(default=1, metadata={"help": "episodes: split(key(SEED), EPISODES)"})
    horizon: int = dataclasses.field(default=0, metadata={"help": "control steps (0: the scene's evaluation horizon)"})
    how: str = dataclasses.field(default="mean", metadata={
        "help": "armdn's prediction", "choices": ("mean", "mode", "sample")})
    batch: int = dataclasses.field(default=64, metadata={"help": "episodes simulated together"})
    backend: str = dataclasses.field(default="auto", metadata={
        "help": "MJX backend: auto (warp on CPU, jax on GPU), jax or warp", "choices": ("auto", "jax", "warp")})
    out: str = dataclasses.field(default="experiments/results/side_by_side", metadata={"help": "output folder"})

    def __post_init__(self):
        if not self.run or not (Path(self.run) / "checkpoints").is_dir() or not (Path(self.run) / "config.json").is_file():
            raise ValueError(f"run: expected a `train` run folder with config.json and checkpoints/, got {self.run!r}")
        if self.hsmm_skills and not Path(self.hsmm_skills).is_file():
            raise ValueError(f"hsmm_skills: no such file {self.hsmm_skills!r}")
        if not 1 <= self.hsmm_demos <= hsmm_scenes.MAX_DEMOS:
            raise ValueError(f"hsmm_demos: expected 1..{hsmm_scenes.MAX_DEMOS}, got {self.hsmm_demos}")
        if self.episodes < 1 or self.batch < 1 or self.horizon < 0:
            raise ValueError(f"episodes, batch: expected >= 1, horizon >= 0, got {self.episodes}, {self.batch}, "
                             f"{self.horizon}")


def demos_record(demos, path: str = "") -> dict[str, Any]:
    """What a method was given as demonstrations: the file (absolute path, sha256 of its bytes;
    None for generated ones), how they were made, `armdn.scenes.dataset_hash` of the
    arrays used (the first n of the file), n, task and protocol."""
    return {"path": str(Path(path).absolute()) if path else None,
            "file_sha256": file_sha256(path) if path else None,
            "source": "file" if path else ("generated by the scripted expert (armdn.scenes.load_demos: "
                                           "experiments.demos seed 0, successful demonstrations only)"),
            "dataset_hash": scenes.dataset_hash(demos), "n": int(len(np.asarray(demos.lengths))),
            "task": str(demos.task), "protocol": str(demos.protocol)}


def reset_phi(env, reset_keys, batch: int) -> np.ndarray:
    """obs["phi"] [n, F] at `env.reset(k)` for every reset key, `batch` episodes at a time (the
    last batch padded with the first keys, so one compiled reset serves all)."""
    reset = jax.jit(jax.vmap(lambda k: env.reset(k).obs["phi"]))
    n = int(reset_keys.shape[0])
    out = []
    for lo in range(0, n, batch):
        keys = reset_keys[lo:lo + batch]
        m = int(keys.shape[0])
        if m < batch and n > batch:
            keys = jax.numpy.concatenate([keys, reset_keys[:batch - m]])
        out.append(np.asarray(reset(keys))[:m])
    return np.concatenate(out)


def check_episodes_apart(demo_phi0, eval_phi0, what: str = "demonstrations",
                         tol: float = EPISODE_TOL) -> dict[str, Any]:
    """Refuse evaluation episodes that start where a demonstration started (module docstring).

    Args:
      demo_phi0: [N, F] each demonstration's phi at its first step (`Demos.phi[:, 0]`).
      eval_phi0: [E, F] each evaluation episode's phi at reset (`reset_phi`).
    Returns:
      {"n_demos", "n_episodes", "tol", "closest"}: closest is the smallest max-abs difference
      between an evaluation episode and a demonstration.
    Raises:
      ValueError: shapes that do not match, or the evaluation episodes that coincide with
        demonstrations (max |difference| <= tol), by index.
    """
    d = np.asarray(demo_phi0, np.float64)
    e = np.asarray(eval_phi0, np.float64)
    if d.ndim != 2 or e.ndim != 2 or d.shape[1] != e.shape[1] or not len(d) or not len(e):
        raise ValueError(f"{what}: expected phi [N, F] and episodes' phi [E, F] with the same F, "
                         f"got {d.shape} and {e.shape}")
    gap = np.stack([np.max(np.abs(e - row[None]), axis=-1) for row in d], axis=1)  # [E, N]
    hits = np.argwhere(gap <= tol)
    if len(hits):
        pairs = ", ".join(f"episode {i} = demonstration {j}" for i, j in hits[:5])
        more = f" and {len(hits) - 5} more" if len(hits) > 5 else ""
        raise ValueError(f"{what}: {len(np.unique(hits[:, 0]))} evaluation episode(s) start where a demonstration "
                         f"started (phi at reset within {tol}): {pairs}{more}; evaluate with another --seed")
    return {"n_demos": int(len(d)), "n_episodes": int(len(e)), "tol": tol, "closest": float(gap.min())}


def run_demos(run_dir: Path) -> tuple[dict[str, Any], Any, str]:
    """(the run's config.json, the demonstrations it was trained on, their file or ''), checked
    against the dataset hash in the run's metrics.json: a file changed since training is refused."""
    cfg = json.loads((run_dir / "config.json").read_text())
    if cfg.get("scene") not in MANIPULATION:
        raise ValueError(f"{run_dir}: expected a run of a {MANIPULATION} scene, got {cfg.get('scene')!r}")
    demos, _ = scenes.load_demos(cfg["scene"], cfg.get("demos", ""), cfg["n_demos"],
                                 protocol=cfg.get("protocol", "random"), backend=cfg.get("backend", "auto"))
    metrics = run_dir / "metrics.json"
    trained_on = json.loads(metrics.read_text()).get("dataset_hash") if metrics.exists() else None
    if trained_on is not None and trained_on != scenes.dataset_hash(demos):
        raise ValueError(f"{run_dir}: its demonstrations {cfg.get('demos') or '(generated)'} no longer hash to "
                         f"what the run was trained on ({trained_on})")
    return cfg, demos, cfg.get("demos", "")


def method_summary(success, final_dist, grasp_mode, task_stages) -> dict[str, Any]:
    """Success (`lfd_common.stats.success_summary`, [S, E] or [E]), the median final block
    distance (mm), success by the grasp mode asked for, and how far the episodes got
    (`envs.stages.task_stages` of both methods' episodes, pooled and by grasp mode)."""
    success = np.atleast_2d(np.asarray(success, bool))
    by_mode = {"grasp_mode": np.asarray(grasp_mode)}
    return {"success": stats.success_summary(success),
            "final_dist_mm_median": float(1e3 * np.median(final_dist)),
            "success_by": stages.success_by(success, by_mode),
            "stages": stages.stage_summary(task_stages), "stages_by": stages.stages_by(task_stages, by_mode)}


def plot_side_by_side(res: dict[str, Any], path: Path) -> Path:
    """Bars: each method's success with its 95% Wilson interval, pooled and by grasp mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in ("armdn", "hsmm_plan", "hsmm_independent") if m in res]
    modes = sorted({g for m in methods for g in res[m]["success_by"].get("grasp_mode", {})}, key=("top", "side").index)
    groups = ["all"] + (modes if len(modes) > 1 else [])
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    width = 0.8 / len(methods)
    for i, m in enumerate(methods):
        for j, g in enumerate(groups):
            if g == "all":
                s = res[m]["success"]
                rate, (lo, hi) = s["rate"], s["ci95"]
            else:
                v = res[m]["success_by"]["grasp_mode"].get(g)
                if v is None:
                    continue
                rate = v["rate"]
                lo, hi = stats.wilson_interval(round(rate * v["n"]), v["n"])
            ax.bar(j + (i - (len(methods) - 1) / 2) * width, 100 * rate, width, color=f"C{i}",
                   yerr=[[100 * max(rate - lo, 0.0)], [100 * max(hi - rate, 0.0)]], capsize=3, label=m if j == 0 else None)
    ax.set_xticks(range(len(groups)), [g if g == "all" else f"{g} grasps" for g in groups])
    ax.set_ylim(0, 118)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("success (%)")
    ax.set_title(f"{res['scene']}, {res['protocol']} protocol: {res['n_episodes']} episodes, horizon {res['horizon']}",
                 fontsize=9)
    ax.legend(fontsize=8, loc="upper center", ncols=len(methods), frameon=False)
    fig.tight_layout()
    save_palette_png(fig, path, dpi=110)
    plt.close(fig)
    return path


def run(config: Config) -> dict[str, Any]:
    console = Console()
    run_dir = Path(config.run)
    cfg, demos, demos_path = run_demos(run_dir)
    scene, protocol = cfg["scene"], cfg.get("protocol", "random")
    tcfg, states = restore_seeds(run_dir)
    n_seeds = int(np.asarray(states.step).shape[0])
    env = evaluation.make_env(scene, protocol=protocol, backend=config.backend, batch=config.batch,
                              horizon=config.horizon or None)
    keys = jax.random.split(jax.random.key(config.seed), config.episodes)
    apart = check_episodes_apart(np.asarray(demos.phi)[:, 0], reset_phi(env, keys, config.batch),
                                 f"demonstrations {demos_path or '(generated)'}")
    n_hsmm = min(config.hsmm_demos, len(np.asarray(demos.lengths)))
    hsmm_given: dict[str, Any] = {"skills_file": str(Path(config.hsmm_skills).absolute()) if config.hsmm_skills else None}
    t0 = time.perf_counter()
    if config.hsmm_skills:
        model = hsmm_scenes.load_model(config.hsmm_skills)
        if model.scene != scene:
            raise ValueError(f"hsmm_skills: skills of {model.scene!r}, the run is of {scene!r}")
        hsmm_given["demos"] = "those the skills file was learned from"
    else:
        with console.status(f"hsmm: learning the skills from {n_hsmm} {scene} demonstrations ..."):
            model = hsmm_scenes.learn_skills(scene, scenes.first_demos(demos, n_hsmm))
        hsmm_given["demos"] = demos_record(scenes.first_demos(demos, n_hsmm), demos_path)
        hsmm_given["settings"] = "hsmm.scenes.learn_skills defaults (n_states (10, 3, 6, 3, 6), 30 EM iterations, " \
                                 "4 k-means restarts, reg 1e-5)"
    learn_s = time.perf_counter() - t0
    console.print(f"hsmm skills: {'read' if config.hsmm_skills else f'learned from {n_hsmm} demonstrations'} "
                  f"({learn_s:.0f} s)")
    res: dict[str, Any] = {
        "scene": scene, "protocol": protocol, "episodes": f"split(key({config.seed}), {config.episodes})",
        "n_episodes": config.episodes, "horizon": int(env.config.horizon), "ctrl_dt_s": float(env.config.ctrl_dt),
        "target_change": {"prob": float(env.config.goal_change_prob),
                          "trigger": str(getattr(env.config, "goal_change_trigger", "none"))
                          if env.config.goal_change_prob > 0 else "none"},
        "episodes_apart_from_demos": apart,
        "given": {"armdn": {"inputs": GIVEN["armdn"], "demos": demos_record(demos, demos_path),
                            "run": str(run_dir.absolute()), "variant": cfg.get("variant"), "seeds": n_seeds,
                            "how": config.how, "train_config": cfg},
                  "hsmm": {"inputs": GIVEN["hsmm"], **hsmm_given}},
        "config": dataclasses.asdict(config), "seconds": {"hsmm_learn": learn_s}}
    t0 = time.perf_counter()
    with console.status(f"armdn: {n_seeds} seeds x {config.episodes} episodes ..."):
        ev, _ = evaluation.evaluate(tcfg, states, scene, config.episodes, protocol=protocol, backend=config.backend,
                                    batch=config.batch, horizon=config.horizon or None, how=config.how,
                                    reset_keys=keys)
    res["seconds"]["armdn"] = time.perf_counter() - t0
    console.print(f"armdn: {n_seeds} seeds x {config.episodes} episodes ({res['seconds']['armdn']:.0f} s)")
    res["armdn"] = method_summary(ev.success, ev.final_dist, ev.conditions["grasp_mode"][0], ev.stages)
    for method in ("plan", "independent") if config.independent else ("plan",):
        t0 = time.perf_counter()
        with console.status(f"hsmm {method}: {config.episodes} episodes ..."):
            h = scene_planner.evaluate(env, model, keys, method, batch=config.batch)
        res["seconds"][f"hsmm_{method}"] = time.perf_counter() - t0
        console.print(f"hsmm {method}: {config.episodes} episodes ({res['seconds'][f'hsmm_{method}']:.0f} s)")
        res[f"hsmm_{method}"] = {**method_summary(h.success, h.final_dist, h.mode, h.stages),
                                 "replanned": int(np.sum(h.replanned)) if h.replanned is not None else 0}
    out = Path(config.out)
    stem = f"side_by_side_{scene}_{protocol}"
    path = write_json_atomic(out / f"{stem}.json", res)
    png = plot_side_by_side(res, out / f"{stem}.png")
    for k in ("armdn", "hsmm_plan", "hsmm_independent"):
        if k in res:
            s = res[k]["success"]
            seeds = f", per seed {np.round(100 * np.array(s['per_seed']), 1).tolist()}" if len(s["per_seed"]) > 1 else ""
            by = stages.success_by_line(res[k]["success_by"])
            console.print(f"{scene} {protocol} {k}: success {100 * s['rate']:.1f}% [{100 * s['ci95'][0]:.1f}, "
                          f"{100 * s['ci95'][1]:.1f}]{seeds}, median final block distance "
                          f"{res[k]['final_dist_mm_median']:.1f} mm" + (f"; {by}" if by else ""))
    console.print(f"wrote {path} and {png}")
    return res
