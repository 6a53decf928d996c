"""`python -m experiments hsmm-skills`: learn two 2-D skills, sequence them at new task parameters.

A synthetic version of Fig. 1 of "Fast Learning and Sequencing of Object-centric Manipulation
Skills": the data are (x, y, gripper).

- "grasp" (frames "world", "block"): from near the origin to the block, approaching either from
  above or from the side (two modes, demonstrated 2 : 1), then closing the gripper.
- "place" (frames "block", "goal"): demonstrated only after side grasps; lifts the block and puts
  it in the left or the right slot of the goal (2 : 1), then opens the gripper.

The junction grasp -> place is never demonstrated. At new block and goal poses, outside the
demonstrated ranges, the cascade + modified Viterbi plans from the start to the right slot (the
goal), picking the side grasp because place starts there; the baseline that runs each skill's
forward variable on its own picks the more frequent modes (top grasp, left slot) and ends farther
from the goal. LQT turns the plan into a smooth path. Writes a PNG and a JSON of the numbers.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import bench_harness
from hsmm import gaussian, learn, lqt, sequence
from lfd_common import geometry
from lfd_common.io import save_palette_png, write_json_atomic

RESULTS = Path(__file__).resolve().parent / "results"


@dataclasses.dataclass(frozen=True)
class Config:
    n_demos: int = dataclasses.field(default=12, metadata={"help": "demonstrations per skill"})
    n_states: int = dataclasses.field(default=8, metadata={"help": "HSMM states per skill"})
    n_iter: int = dataclasses.field(default=40, metadata={"help": "EM iterations"})
    n_init: int = dataclasses.field(default=4, metadata={"help": "k-means restarts of EM (the best is kept)"})
    time_weight: float = dataclasses.field(default=0.0, metadata={"help": "weight of the phase in the k-means init"})
    alpha: float = dataclasses.field(default=1.0, metadata={"help": "KL blending constant of the cascade"})
    seed: int = dataclasses.field(default=0, metadata={"help": "PRNG seed of the demonstrations"})
    compare_sgd: bool = dataclasses.field(default=True, metadata={
        "help": "also time EM against fit_sgd on the place skill (writes results/bench/hsmm_em_vs_sgd.json)"})
    sgd_steps: int = dataclasses.field(default=300, metadata={"help": "Adam steps of fit_sgd"})
    out: str = dataclasses.field(default=str(RESULTS / "hsmm_sequencing.png"),
                                 metadata={"help": "PNG path; the JSON of numbers goes beside it"})


# --------------------------------------------------------------------------- synthetic task

GRASP_FRAMES = ("world", "block")
PLACE_FRAMES = ("block", "goal")
TOP_VIA, TOP_GRASP = (0.0, 0.6), (0.0, 0.3)
SIDE_VIA, SIDE_GRASP = (-0.6, 0.0), (-0.3, 0.0)
SLOTS = {"left": -0.35, "right": 0.35}


def pose(theta: float, pos) -> tuple[np.ndarray, np.ndarray]:
    """A task frame over (x, y, gripper): A = blockdiag(R(theta), 1), b = (pos, 0)."""
    A = np.eye(3)
    A[:2, :2] = geometry.rotation_2d(theta)
    return A, np.array([pos[0], pos[1], 0.0])


def _apply(frame, local_xy) -> np.ndarray:
    A, b = frame
    return A[:2, :2] @ np.asarray(local_xy) + b[:2]


def _min_jerk_segments(waypoints, durations, grip, rng, noise):
    """Min-jerk segments through (x, y) waypoints; the gripper command switches (grip[0] -> grip[1]) for the last segment."""
    out = []
    for i, n in enumerate(durations):
        a, b = np.asarray(waypoints[i]), np.asarray(waypoints[min(i + 1, len(waypoints) - 1)])
        tau = (np.arange(n) + 1) / n
        s = geometry.min_jerk(tau)
        xy = a + s[:, None] * (b - a)
        g = np.full(n, grip[0])
        if i == len(durations) - 1:
            g = np.full(n, grip[1])
        out.append(np.column_stack([xy, g]))
    x = np.concatenate(out)
    x[:, :2] += noise * rng.normal(size=(len(x), 2))
    return x


def _pad(trajs, frames):
    L = np.array([len(t) for t in trajs])
    demos = np.zeros((len(trajs), L.max(), 3))
    for n, t in enumerate(trajs):
        demos[n, :len(t)] = t
    A = np.stack([np.stack([f[0] for f in fs]) for fs in frames])
    b = np.stack([np.stack([f[1] for f in fs]) for fs in frames])
    return demos.astype(np.float32), L, gaussian.Frames(A.astype(np.float32), b.astype(np.float32))


def grasp_point(block, mode: str) -> np.ndarray:
    return _apply(block, TOP_GRASP if mode == "top" else SIDE_GRASP)


def slot_point(goal, slot: str) -> np.ndarray:
    return _apply(goal, (SLOTS[slot], 0.0))


def make_grasp_demos(rng, n: int, top_fraction: float = 2 / 3, noise: float = 0.004):
    """Demos of "grasp": world start near the origin, block pose random; modes top / side."""
    trajs, frames, modes = [], [], []
    n_top = int(round(top_fraction * n))
    for i in range(n):
        mode = "top" if i < n_top else "side"
        block = pose(rng.uniform(-0.4, 0.4), (rng.uniform(0.8, 1.4), rng.uniform(0.2, 0.8)))
        start = rng.uniform(-0.1, 0.1, 2)
        via, grasp = (TOP_VIA, TOP_GRASP) if mode == "top" else (SIDE_VIA, SIDE_GRASP)
        wps = [start, _apply(block, via), _apply(block, grasp), _apply(block, grasp)]
        durs = [int(rng.integers(18, 23)), int(rng.integers(10, 15)), int(rng.integers(7, 10))]
        trajs.append(_min_jerk_segments(wps, durs, (0.0, 1.0), rng, noise))
        frames.append([pose(0.0, (0.0, 0.0)), block])
        modes.append(mode)
    return (*_pad(trajs, frames), modes)


def make_place_demos(rng, n: int, left_fraction: float = 2 / 3, noise: float = 0.004):
    """Demos of "place": from a side grasp of the block, lift, move over the goal, lower into a slot, release."""
    trajs, frames, slots = [], [], []
    n_left = int(round(left_fraction * n))
    for i in range(n):
        slot = "left" if i < n_left else "right"
        block = pose(rng.uniform(-0.4, 0.4), (rng.uniform(0.8, 1.4), rng.uniform(0.2, 0.8)))
        goal = pose(rng.uniform(-0.4, 0.4), (rng.uniform(1.6, 2.2), rng.uniform(-0.6, 0.0)))
        start = grasp_point(block, "side")
        sx = SLOTS[slot]
        wps = [start, _apply(block, (-0.3, 0.35)), _apply(goal, (sx, 0.35)), _apply(goal, (sx, 0.0)),
               _apply(goal, (sx, 0.0))]
        durs = [int(rng.integers(9, 12)), int(rng.integers(18, 23)), int(rng.integers(9, 12)), int(rng.integers(5, 8))]
        trajs.append(_min_jerk_segments(wps, durs, (1.0, 0.0), rng, noise))
        frames.append([block, goal])
        slots.append(slot)
    return (*_pad(trajs, frames), slots)


def new_task():
    """Test-time task parameters outside the demonstrated ranges; goals: the left and the right slot, gripper open."""
    block = pose(0.7, (1.7, 1.1))
    goal = pose(-0.7, (2.7, -0.9))
    start = np.array([0.05, -0.05, 0.0], np.float32)
    goals = {slot: np.array([*slot_point(goal, slot), 0.0], np.float32) for slot in SLOTS}
    task = {"world": pose(0.0, (0.0, 0.0)), "block": block, "goal": goal}
    task = {k: (jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)) for k, (a, b) in task.items()}
    return task, start, goals


def grasp_mode(plan: sequence.Plan, task) -> tuple[str, float]:
    """Which grasp a plan uses: the mode whose grasp point is nearest its last grasp-skill mean, and that distance."""
    last = int(np.flatnonzero(np.asarray(plan.skill) == 0)[-1])
    xy = np.asarray(plan.means[last, :2])
    block = tuple(np.asarray(v) for v in task["block"])
    dist = {m: float(np.linalg.norm(xy - grasp_point(block, m))) for m in ("top", "side")}
    mode = min(dist, key=dist.get)
    return mode, dist[mode]


def learn_grasp_place_skills(config: Config):
    """The grasp and place TP-HSMMs (`hsmm.learn.fit`) of fresh 2-D demonstrations:
    ((grasp, place) fits, (grasp, place) demonstrations)."""
    rng = np.random.default_rng(config.seed)
    g = make_grasp_demos(rng, config.n_demos)
    p = make_place_demos(rng, config.n_demos)
    kw = dict(n_iter=config.n_iter, init="kmeans", reg=1e-4, key=jax.random.key(config.seed), n_init=config.n_init,
              time_weight=config.time_weight)
    grasp = learn.fit(g[0], g[1], g[2], config.n_states, GRASP_FRAMES, **kw)
    place = learn.fit(p[0], p[1], p[2], config.n_states, PLACE_FRAMES, **kw)
    return (grasp, place), (g, p)


def solve(skills, task, start, goal, alpha: float, dt: float = 0.02, r: float = 1e-4):
    """Cascade + plan + LQT, and the independent baseline + LQT; returns both and their distances."""
    casc = sequence.cascade(skills, alpha)
    horizon = int(round(sum(float(s.mean_length) for s in skills)))
    pl = sequence.plan(casc, task, start, goal, horizon, goal_dims=(0, 1, 2))
    path = lqt.track(pl.means, pl.covs, jnp.concatenate([jnp.asarray(start), jnp.zeros(3)]), order=2, dt=dt, r=r)
    ind = sequence.independent(skills, task, start, [int(round(float(s.mean_length))) for s in skills])
    ind_path = lqt.track(ind.means, ind.covs, jnp.concatenate([jnp.asarray(start), jnp.zeros(3)]), order=2, dt=dt, r=r)
    return dict(cascade=casc, plan=pl, path=path, independent=ind, independent_path=ind_path,
                plan_error=float(np.linalg.norm(np.asarray(path.y[-1, :2]) - goal[:2])),
                independent_error=float(np.linalg.norm(np.asarray(ind_path.y[-1, :2]) - goal[:2])))


# --------------------------------------------------------------------------- figure


def _ellipse(ax, mean, cov, color, alpha=0.35):
    from matplotlib.patches import Ellipse

    w, v = np.linalg.eigh(np.asarray(cov)[:2, :2])
    ang = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
    ax.add_patch(Ellipse(np.asarray(mean)[:2], 2 * 2 * np.sqrt(w[1]), 2 * 2 * np.sqrt(w[0]), angle=ang,
                         color=color, alpha=alpha, lw=0))


def plot(out: Path, data, fits, results, task, start, goals):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 5.2))
    names = ("grasp", "place")
    for j, ax in enumerate(axes[:2]):
        demos, lengths, _, labels = data[j]
        skill = fits[j].skill
        cmap = plt.get_cmap("tab10")
        for n in range(len(lengths)):
            ax.plot(demos[n, :lengths[n], 0], demos[n, :lengths[n], 1], "-", color="0.6", lw=0.8)
            ax.plot(demos[n, 0, 0], demos[n, 0, 1], "o", color="0.3", ms=3)
        # the states at the demonstrations' frames of the first demo of each mode, as ellipses
        for n in sorted({labels.index(m) for m in set(labels)}):
            fr = {name: (data[j][2].A[n, p], data[j][2].b[n, p]) for p, name in enumerate(skill.frame_names)}
            world = sequence.skill_gaussians(skill, fr)
            for k in range(skill.n_states):
                _ellipse(ax, world.mean[k], world.cov[k], cmap(k % 10), 0.3)
                ax.text(*np.asarray(world.mean[k])[:2], str(k), fontsize=7, ha="center", va="center")
        ax.set_title(f"{names[j]}: {len(lengths)} demos ({', '.join(f'{m}: {labels.count(m)}' for m in sorted(set(labels)))}), "
                     f"{skill.n_states} states\nstart {skill.start_states}, end {skill.end_states}", fontsize=9)
        ax.set_aspect("equal")
    ax = axes[2]
    main = results["right"]
    world = sequence.cascade_gaussians(main["cascade"], task)
    visited = set(np.asarray(main["plan"].states).tolist())
    colors = ["tab:blue", "tab:orange"]
    for k in range(world.mean.shape[0]):
        sk = int(main["cascade"].skill_of_state[k])
        if sk < 0:  # the cascade's failure state has no place in the world
            continue
        _ellipse(ax, world.mean[k], world.cov[k], colors[sk], 0.45 if k in visited else 0.08)
    styles = {"right": dict(color="k", lw=2, zorder=5), "left": dict(color="tab:purple", lw=2, zorder=6)}
    for slot, res in results.items():
        y = np.asarray(res["path"].y)
        ax.plot(y[:, 0], y[:, 1], "-", **styles[slot], label=f"plan to the {slot} slot (error {res['plan_error']:.3f})")
        ax.plot(*goals[slot][:2], "*", color="tab:green" if slot == "right" else "tab:purple", ms=14)
    yi = np.asarray(main["independent_path"].y)
    errs = ", ".join(f"{slot} {res['independent_error']:.2f}" for slot, res in results.items())
    ax.plot(yi[:, 0], yi[:, 1], "--", color="tab:red", lw=1.5, zorder=7, label=f"independent skills (errors {errs})")
    ax.plot(*start[:2], "ko", ms=6)
    for name, (A, b) in task.items():
        A, b = np.asarray(A), np.asarray(b)
        ax.quiver(b[0], b[1], A[0, 0], A[1, 0], scale=12, color="0.2", width=0.004)
        ax.text(b[0], b[1] - 0.15, name, fontsize=8)
    ax.set_title("new block and goal poses: cascade + modified Viterbi + LQT\n"
                 "(states: blue grasp, orange place; darker: visited by the right-slot plan)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    ax.set_aspect("equal")
    fig.tight_layout()
    save_palette_png(fig, out, dpi=110)  # makes the parent folder
    plt.close(fig)


def em_vs_sgd(config: Config, data) -> list[dict[str, Any]]:
    """EM (`learn.fit`) against Adam through `forward` (`learn.fit_sgd`) from the same k-bins start.

    Both learn the place skill from its demonstrations; the records hold the wall time per fit
    (compile apart, median of 3) and the log-likelihood each reaches.
    """
    demos, lengths, frames, _ = data
    K = config.n_states
    start = learn.fit(demos, lengths, frames, K, PLACE_FRAMES, init="kbins", n_iter=1).skill

    def em():
        return learn.fit(demos, lengths, frames, K, PLACE_FRAMES, init="kbins", n_iter=config.n_iter)

    def sgd():
        return learn.fit_sgd(start, demos, lengths, frames, n_steps=config.sgd_steps, learning_rate=0.02)

    sizes = dict(N=len(lengths), T=int(demos.shape[1]), K=K, D=int(np.max(lengths)))
    ll0 = float(learn.log_likelihood(start, demos, lengths, frames))
    recs = []
    for name, fn, steps in (("place skill: EM (learn.fit)", em, config.n_iter),
                            ("place skill: Adam through forward (learn.fit_sgd)", sgd, config.sgd_steps)):
        fit = fn()
        ll = float(learn.log_likelihood(fit.skill, demos, lengths, frames))
        recs.append(bench_harness.time_fn(name, fn, n_runs=3, n_warmup=0, sizes=dict(sizes, steps=steps),
                                  log_likelihood=ll, log_likelihood_start=ll0))
    bench_harness.add_ratio(recs[1], recs[0], key="time_ratio_vs_em")
    return recs


def run(config: Config) -> dict[str, Any]:
    t0 = time.perf_counter()
    fits, data = learn_grasp_place_skills(config)
    t_learn = time.perf_counter() - t0
    task, start, goals = new_task()
    skills = tuple(f.skill for f in fits)
    t1 = time.perf_counter()
    results = {slot: solve(skills, task, start, g, config.alpha) for slot, g in goals.items()}
    t_plan = time.perf_counter() - t1
    out = Path(config.out)
    plot(out, data, fits, results, task, start, goals)
    metrics: dict[str, Any] = {"config": dataclasses.asdict(config), "learn_s": t_learn,
                               "plan_and_lqt_s_both_goals": t_plan, "device": jax.devices()[0].device_kind}
    for slot, res in results.items():
        metrics[f"goal_{slot}"] = {
            "goal": goals[slot].tolist(),
            "plan_final_error": res["plan_error"],
            "independent_final_error": res["independent_error"],
            "plan_grasp_mode": grasp_mode(res["plan"], task)[0],
            "independent_grasp_mode": grasp_mode(res["independent"], task)[0],
            "plan_states": np.asarray(res["plan"].states).tolist(),
            "plan_skills": np.asarray(res["plan"].skill).tolist(),
            "plan_log_prob": float(res["plan"].log_prob),
            "independent_states": np.asarray(res["independent"].states).tolist(),
        }
    metrics["em_log_likelihood"] = {n: np.asarray(f.log_likelihood).tolist() for n, f in zip(("grasp", "place"), fits)}
    metrics["start_states"] = {n: f.skill.start_states for n, f in zip(("grasp", "place"), fits)}
    metrics["end_states"] = {n: f.skill.end_states for n, f in zip(("grasp", "place"), fits)}
    if config.compare_sgd:
        recs = em_vs_sgd(config, data[1])
        path = bench_harness.write_json("hsmm_em_vs_sgd", recs)
        metrics["em_vs_sgd"] = {r["name"]: {"log_likelihood": r["log_likelihood"], "median_s": r["median_s"],
                                            "compile_s": r["compile_s"]} for r in recs}
        metrics["em_vs_sgd_start_log_likelihood"] = recs[0]["log_likelihood_start"]
        print(bench_harness.markdown_table(recs))
        print(f"wrote {path}")
    write_json_atomic(out.with_suffix(".json"), metrics)
    for slot in goals:
        m = metrics[f"goal_{slot}"]
        print(f"goal = {slot} slot: plan ends {m['plan_final_error']:.4f} from it ({m['plan_grasp_mode']} grasp), "
              f"independent execution {m['independent_final_error']:.4f} ({m['independent_grasp_mode']} grasp)")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return metrics
