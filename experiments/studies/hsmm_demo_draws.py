"""Study: how the sequenced TP-HSMM plan depends on which demonstrations its skills learn from.

    python -m experiments demos --task stack --protocol random --n 500 --batch 500 --out stack500.npz
    python -m experiments.studies.hsmm_demo_draws --demos stack500.npz --starts 0 50 100 150 200 250
    python -m experiments.studies.hsmm_demo_draws --demos stack500.npz --starts 0 150 --save-draws draws.npz
    python -m experiments.studies.hsmm_demo_draws --demos draws.npz --starts 0 --learn-seeds 0 1 2 3

Learns the skills (`hsmm.scenes.learn_skills`, the defaults, k-means and EM from
`jax.random.key(seed)` for each of --learn-seeds) from each draw of 50 consecutive
demonstrations `demos[s:s+50]` and runs the plan (`hsmm.scene_planner.evaluate`) in the same
episodes for every draw, under two rules for the states a grasp mode may use:
- "visits", the planner's (`hsmm.scenes.mode_states`): a mode may use a state that at least
  `MODE_SHARE` of its demonstrations enter, or that the other mode's seldom enter;
- "steps", the planner's earlier rule: the share of the state's steps that come from side grasps
  (`hsmm.scenes.side_step_share`) is at least `MODE_SHARE` for side, at most 1 - `MODE_SHARE`
  for top, so a mode that lingers in a shared state takes it from the other.
Reports success overall and per mode, the reach skill's shares, per skill whether the two rules
give every mode the same states (then their plans are the same), and per rule the states most
of a mode's demonstrations enter but its restriction takes from it. Writes
`hsmm_demo_draws_<scene>.json` after every draw (experiments/results/studies/ by default); key
"<start>" for learn seed 0, "<start>/key<seed>" for the others. --save-skills DIR writes each
learned model (`hsmm.scenes.save_model`) as DIR/<scene>_<start>_key<seed>.npz; --load-skills DIR
reads them instead of learning, so skills learned on one machine are evaluated on another.
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import jax
import numpy as np

from armdn.scenes import dataset_hash
from envs import data, stages
from experiments import logs
from experiments.bench_harness import device_info
from hsmm import scene_planner, scenes
from lfd_common import stats
from lfd_common.io import write_json_atomic

OUT = Path(__file__).resolve().parents[1] / "results" / "studies"


def excluded_but_entered(allowed: np.ndarray, visits: np.ndarray, share: float = 0.5) -> dict[str, list[int]]:
    """Per mode, the states that at least `share` of its demonstrations enter (`visits` [2, K])
    but a rule's restriction (`allowed` [2, K], as `hsmm.scenes.mode_states`) takes from it."""
    return {mode: np.flatnonzero((visits[m] >= share) & ~allowed[m]).tolist()
            for m, mode in ((scenes.ABOVE, "top"), (scenes.SIDE, "side"))}


def step_rule_states(side_share: np.ndarray) -> np.ndarray:
    """[2, K] bool, the earlier rule: top may use the states with a side step share (`side_share`
    [K], `hsmm.scenes.side_step_share`) of at most 1 - MODE_SHARE, side those of at least MODE_SHARE."""
    out = np.zeros((2, len(side_share)), bool)
    out[scenes.ABOVE], out[scenes.SIDE] = side_share <= 1 - scenes.MODE_SHARE, side_share >= scenes.MODE_SHARE
    return out


def with_step_rule(model: scenes.SceneModel, side_share: tuple[np.ndarray, ...]) -> scenes.SceneModel:
    """`model` planned under the earlier rule (`step_rule_states`): its mode visits replaced by the
    rule's states as 0 / 1 rows, which `hsmm.scenes.mode_states` reads back as those states (the
    rule leaves every state to at least one mode)."""
    return model._replace(mode_visits=tuple(step_rule_states(f).astype(float) for f in side_share))


def _success(ev) -> dict:
    success, mode = np.asarray(ev.success), np.asarray(ev.mode)
    return {"success": stats.success_summary(success),
            "by_mode": {name: stats.success_summary(success[mode == m]) if np.any(mode == m) else None
                        for m, name in ((scenes.ABOVE, "top"), (scenes.SIDE, "side"))},
            "stages_by": stages.stages_by(ev.stages, {"grasp_mode": mode})}


def draw_result(scene: str, demos: data.Demos, env, keys, batch: int, *, learn_seed: int = 0,
                skills: Path | None = None, save_skills: Path | None = None) -> dict:
    """The plan of the skills learned from `demos` (from `jax.random.key(learn_seed)`, or read from
    the file `skills`) in the episodes of `keys`, under the planner's rule ("visits") and the
    earlier one ("steps"), with the states each rule's restriction takes from a mode that most
    of its demonstrations enter."""
    t0 = time.perf_counter()
    if skills is not None:
        model = scenes.load_model(skills)
        if model.scene != scene:
            raise ValueError(f"{skills}: skills of {model.scene!r}, expected {scene!r}")
    else:
        model = scenes.learn_skills(scene, demos, key=jax.random.key(learn_seed))
    learn_s = time.perf_counter() - t0
    if save_skills is not None:
        scenes.save_model(save_skills, model)
    side_share = scenes.side_step_share(model, demos)
    visits = scenes.mode_visits(model, demos)
    rules = {"steps": with_step_rule(model, side_share), "visits": model}
    out = {"demos": {"n": len(demos.lengths), "hash": dataset_hash(demos),
                     "side": int(np.sum(np.asarray(demos.grasp_mode) == scenes.SIDE))},
           "learn_key": learn_seed, "skills_file": str(skills) if skills is not None else None,
           "reach": {"side_step_share": np.round(np.asarray(side_share[0]), 3).tolist(),
                     "visits_top": np.round(visits[0][0], 3).tolist(), "visits_side": np.round(visits[0][1], 3).tolist()},
           "rules": {}, "seconds": {"learn": learn_s},
           "rules_give_the_same_states": [bool(np.array_equal(scenes.mode_states(a), scenes.mode_states(b)))
                                          for a, b in zip(rules["steps"].mode_visits, model.mode_visits)]}
    for name, m in rules.items():
        t1 = time.perf_counter()
        out["rules"][name] = {**_success(scene_planner.evaluate(env, m, keys, "plan", batch=batch)),
                              "excluded_but_entered": {skill: excluded_but_entered(scenes.mode_states(mv), v)
                                                       for skill, mv, v in zip(scenes.PHASE_NAMES, m.mode_visits, visits)}}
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
    p.add_argument("--learn-seeds", type=int, nargs="+", default=[0], help="k-means / EM keys of the learning")
    p.add_argument("--save-skills", default="", metavar="DIR", help="write each learned model to DIR")
    p.add_argument("--load-skills", default="", metavar="DIR", help="read each model from DIR instead of learning")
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
    bad = [s for s in a.starts if not 0 <= s <= n_all - scenes.N_DEMOS]
    if bad:
        p.error(f"--starts: each draw needs {scenes.N_DEMOS} demonstrations of the {n_all} in {a.demos}; "
                f"starts {bad} run past the end")
    skill_file = lambda d, s, k: Path(d) / f"{a.scene}_{s}_key{k}.npz"
    missing = [str(skill_file(a.load_skills, s, k)) for s in a.starts for k in a.learn_seeds
               if a.load_skills and not skill_file(a.load_skills, s, k).exists()]
    if missing:
        p.error(f"--load-skills: no skills file {', '.join(missing)}")
    if a.save_draws:
        index = np.concatenate([np.arange(s, s + scenes.N_DEMOS) for s in a.starts])
        print(f"wrote {data.save(a.save_draws, data.select(full, index))} ({len(a.starts)} draws of {scenes.N_DEMOS})")
        return {"saved": a.save_draws, "starts": a.starts}
    logs.quiet_third_party()
    keys = jax.random.split(jax.random.key(a.seed), 500)[:a.episodes]
    env = scene_planner.make_env(a.scene, a.batch, backend=a.backend)
    path = Path(a.out) / f"hsmm_demo_draws_{a.scene}.json"
    res = {"device": device_info(), "args": vars(a), "mode_share": scenes.MODE_SHARE,
           "episodes": f"split(key({a.seed}), 500)[:{a.episodes}]", "draws": {}}
    if a.save_skills:
        Path(a.save_skills).mkdir(parents=True, exist_ok=True)
    for k, s in itertools.product(a.learn_seeds, a.starts):
        with logs.filtering():
            r = draw_result(a.scene, data.select(full, slice(s, s + scenes.N_DEMOS)), env, keys, a.batch,
                            learn_seed=k, skills=skill_file(a.load_skills, s, k) if a.load_skills else None,
                            save_skills=skill_file(a.save_skills, s, k) if a.save_skills else None)
        res["draws"][str(s) if k == 0 else f"{s}/key{k}"] = r
        write_json_atomic(path, res)
        line = "  ".join(f"{name} rule: plan {100 * q['success']['rate']:5.1f}% (top {100 * q['by_mode']['top']['rate']:5.1f}%, "
                         f"side {100 * q['by_mode']['side']['rate']:5.1f}%; reach states excluded though entered "
                         f"{q['excluded_but_entered']['reach']})" for name, q in r["rules"].items())
        print(f"demos {s}:{s + scenes.N_DEMOS} key {k} ({r['demos']['side']} side)  {line}", flush=True)
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
