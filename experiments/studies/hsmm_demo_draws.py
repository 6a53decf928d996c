"""Study: how the sequenced TP-HSMM plan depends on which demonstrations its skills learn from.

    python -m experiments demos --task stack --protocol random --n 500 --batch 500 --out stack500.npz
    python -m experiments.studies.hsmm_demo_draws --demos stack500.npz --starts 0 50 100 150 200 250
    python -m experiments.studies.hsmm_demo_draws --demos stack500.npz --starts 0 150 --save-draws draws.npz

Learns the skills (`hsmm.scenes.learn_skills`, the defaults) from each draw of 50 consecutive
demonstrations `demos[s:s+50]` and runs the plan (`hsmm.scene_planner.evaluate`) in the same
episodes for every draw, under two rules for the states a grasp mode may use:
- "steps", the planner's: the share of the state's steps that come from side grasps
  (`side_fraction`) is at least `MODE_SHARE` for side, at most 1 - `MODE_SHARE` for top;
- "visits", the candidate: at least `MODE_SHARE` of the mode's demonstrations enter the state
  (`hsmm.scenes.mode_visits`), however long each stays in it.
Reports success overall and per mode, the reach skill's fractions, and per rule the states
most of a mode's demonstrations enter but its restriction takes from it. Writes
`hsmm_demo_draws_<scene>.json` after every draw (experiments/results/studies/ by default).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from armdn.scenes import dataset_hash
from envs import data
from experiments import logs
from experiments.bench_harness import device_info
from hsmm import scene_planner, scenes
from lfd_common import stats
from lfd_common.io import write_json_atomic

OUT = Path(__file__).resolve().parents[1] / "results" / "studies"


def excluded_but_entered(side_fraction: np.ndarray, visits: np.ndarray, share: float = 0.5) -> dict[str, list[int]]:
    """Per mode, the states that at least `share` of its demonstrations enter (`visits` [2, K])
    but the planner's restriction (`side_fraction` [K] against MODE_SHARE) takes from it."""
    allowed = {"top": side_fraction <= 1 - scenes.MODE_SHARE, "side": side_fraction >= scenes.MODE_SHARE}
    return {mode: np.flatnonzero((visits[m] >= share) & ~allowed[mode]).tolist()
            for m, mode in ((scenes.ABOVE, "top"), (scenes.SIDE, "side"))}


def with_visit_rule(model: scenes.SceneModel, visits: tuple[np.ndarray, ...]) -> scenes.SceneModel:
    """`model` planned under the candidate rule: a mode may use a state when at least MODE_SHARE
    of its demonstrations enter it (`visits`, `hsmm.scenes.mode_visits`). The side fractions are
    replaced by values the planner's threshold reads that way: 0.5 (both modes), 1 (side only),
    0 (top only); a state neither mode enters stays open to both, as a state without steps is."""
    def encoded(v):
        top, side = v[scenes.ABOVE] >= scenes.MODE_SHARE, v[scenes.SIDE] >= scenes.MODE_SHARE
        return np.where(top == side, 0.5, np.where(side, 1.0, 0.0))

    return model._replace(side_fraction=tuple(encoded(v) for v in visits))


def _success(ev) -> dict:
    success, mode = np.asarray(ev.success), np.asarray(ev.mode)
    return {"success": stats.success_summary(success),
            "by_mode": {name: stats.success_summary(success[mode == m]) if np.any(mode == m) else None
                        for m, name in ((scenes.ABOVE, "top"), (scenes.SIDE, "side"))}}


def draw_result(scene: str, demos: data.Demos, env, keys, batch: int) -> dict:
    """The plan learned from `demos` in the episodes of `keys`, under the planner's rule (states a
    mode may use: by the share of their steps, "steps") and the candidate one ("visits"), with
    the states each rule's restriction takes from a mode that most of its demonstrations enter."""
    t0 = time.perf_counter()
    model = scenes.learn_skills(scene, demos)
    learn_s = time.perf_counter() - t0
    visits = scenes.mode_visits(model, demos)
    rules = {"steps": model, "visits": with_visit_rule(model, visits)}
    out = {"demos": {"n": len(demos.lengths), "hash": dataset_hash(demos),
                     "side": int(np.sum(np.asarray(demos.grasp_mode) == scenes.SIDE))},
           "reach": {"side_fraction": np.round(np.asarray(model.side_fraction[0]), 3).tolist(),
                     "visits_top": np.round(visits[0][0], 3).tolist(), "visits_side": np.round(visits[0][1], 3).tolist()},
           "rules": {}, "seconds": {"learn": learn_s}}
    for name, m in rules.items():
        t1 = time.perf_counter()
        out["rules"][name] = {**_success(scene_planner.evaluate(env, m, keys, "plan", batch=batch)),
                              "excluded_but_entered": {skill: excluded_but_entered(np.asarray(f), v)
                                                       for skill, f, v in zip(scenes.PHASE_NAMES, m.side_fraction, visits)}}
        out["seconds"][name] = time.perf_counter() - t1
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demos", required=True, help="a dataset made by `python -m experiments demos`")
    p.add_argument("--scene", default="stack", choices=["pick_place", "stack"])
    p.add_argument("--starts", type=int, nargs="+", default=[0, 50, 100, 150, 200, 250],
                   help="first demonstration of each draw of 50")
    p.add_argument("--episodes", type=int, default=128)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--seed", type=int, default=1, help="the episodes are split(key(seed), 500)[:episodes]")
    p.add_argument("--backend", default="auto", choices=["auto", "jax", "warp"])
    p.add_argument("--out", default=str(OUT))
    p.add_argument("--save-draws", default="", metavar="PATH",
                   help="write the draws' demonstrations as one dataset (draw i from demonstration 50 i, so "
                        "`--demos PATH --starts 0 50 ..` replays them elsewhere) and stop")
    a = p.parse_args(argv)
    full = data.load(a.demos)  # a ValueError naming the file when it is missing or invalid
    if str(full.task) != a.scene:
        p.error(f"--demos: expected a {a.scene} dataset, got task {str(full.task)!r} in {a.demos}")
    n_all = len(full.lengths)
    if not 1 <= a.episodes <= 500 or a.batch < 1:
        p.error(f"--episodes, --batch: expected 1..500 and >= 1, got {a.episodes}, {a.batch}")
    bad = [s for s in a.starts if not 0 <= s <= n_all - scenes.MAX_DEMOS]
    if bad:
        p.error(f"--starts: each draw needs {scenes.MAX_DEMOS} demonstrations of the {n_all} in {a.demos}; "
                f"starts {bad} run past the end")
    if a.save_draws:
        index = np.concatenate([np.arange(s, s + scenes.MAX_DEMOS) for s in a.starts])
        print(f"wrote {data.save(a.save_draws, data.select(full, index))} ({len(a.starts)} draws of {scenes.MAX_DEMOS})")
        return {"saved": a.save_draws, "starts": a.starts}
    logs.quiet_third_party()
    keys = jax.random.split(jax.random.key(a.seed), 500)[:a.episodes]
    env = scene_planner.make_env(a.scene, a.batch, backend=a.backend)
    path = Path(a.out) / f"hsmm_demo_draws_{a.scene}.json"
    res = {"device": device_info(), "args": vars(a), "mode_share": scenes.MODE_SHARE,
           "episodes": f"split(key({a.seed}), 500)[:{a.episodes}]", "draws": {}}
    for s in a.starts:
        with logs.filtering():
            r = draw_result(a.scene, data.select(full, slice(s, s + scenes.MAX_DEMOS)), env, keys, a.batch)
        res["draws"][str(s)] = r
        write_json_atomic(path, res)
        line = "  ".join(f"{name} rule: plan {100 * q['success']['rate']:5.1f}% (top {100 * q['by_mode']['top']['rate']:5.1f}%, "
                         f"side {100 * q['by_mode']['side']['rate']:5.1f}%; reach states excluded though entered "
                         f"{q['excluded_but_entered']['reach']})" for name, q in r["rules"].items())
        print(f"demos {s}:{s + scenes.MAX_DEMOS} ({r['demos']['side']} side)  {line}", flush=True)
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
