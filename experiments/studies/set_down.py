"""Study: what moves a block after the hsmm plan set it down on the goal (pick_place, stack).

    python -m experiments.studies.set_down --scene stack --skills skills_stack.npz [--episodes 250]

Plans the skills (a `hsmm-scenes` skill file) in the episodes of split(key(seed), n)
(`hsmm.scene_planner.plan_batch`), replays them open loop without a target move (`replay`), and
for every carried block that was set down within the scene's tolerance and still not placed
(`envs.stages.task_stages`: carried, not placed, not set_down_off) reads `set_down_events`:
when the gripper was commanded open after the set-down, and how far from the goal the block was
then and at the end. A block already off the goal when the release begins moved while still
held; one on the goal then was moved by the release (the fingers opening) or the retreat after
it. Prints the counts per grasp mode and writes `experiments/results/studies/set_down_<scene>.json`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import stages
from envs.core import block_goal
from hsmm import scene_planner, scenes
from lfd_common.io import write_json_atomic

OUT = Path(__file__).resolve().parents[1] / "results" / "studies"


def set_down_events(scene: str, phi: np.ndarray, action: np.ndarray, ee_pos: np.ndarray | None = None
                    ) -> dict[str, np.ndarray]:
    """Per episode, around the block's set-down (`envs.stages.set_down_step`):

    phi [E, H + 1, >= 6] (reset, then after each step), action [E, H, 8] (index 7: the gripper
    command, 1 closed). Returns {"t_set": [E] phi index of the set-down (-1: none), "t_open":
    [E] the first step >= t_set whose gripper command is < 0.5 (-1: none), "xy_set", "xy_open",
    "xy_end": [E] the block's xy distance to the goal (m) at t_set, at t_open (before that step's
    action) and after the last step (nan where the event is missing), "dz_end": [E] the final
    block height above the goal (m), "t_off": [E] the first phi index >= t_open with the block
    beyond the scene's tolerance in xy (-1: none)}; with ee_pos [E, H, 3] (after each step) also
    "ee_moved": [E] how far (m) the end effector moved from t_open to t_off (nan: no t_off).
    """
    phi, action = np.asarray(phi, np.float64), np.asarray(action, np.float64)
    if phi.ndim != 3 or action.ndim != 3 or action.shape[:2] != (phi.shape[0], phi.shape[1] - 1):
        raise ValueError(f"phi, action: expected [E, H + 1, F] and [E, H, 8], got {phi.shape} and {action.shape}")
    block, goal = phi[..., :3], block_goal(scene, phi)
    xy = np.linalg.norm(block[..., :2] - goal[..., :2], axis=-1)
    steps = np.arange(phi.shape[1])
    t_set = stages.set_down_step(scene, phi)
    opening = (action[..., 7] < 0.5) & (steps[None, :-1] >= t_set[:, None]) & (t_set[:, None] >= 0)
    t_open = np.where(opening.any(axis=1), opening.argmax(axis=1), -1)
    at = lambda t: np.where(t >= 0, np.take_along_axis(xy, np.maximum(t, 0)[:, None], axis=1)[:, 0], np.nan)  # noqa: E731
    off = (xy >= stages.place_tolerance(scene)) & (steps >= t_open[:, None]) & (t_open[:, None] >= 0)
    t_off = np.where(off.any(axis=1), off.argmax(axis=1), -1)
    out = {"t_set": t_set, "t_open": t_open, "xy_set": at(t_set), "xy_open": at(t_open), "xy_end": xy[:, -1],
           "dz_end": block[:, -1, 2] - goal[:, -1, 2], "t_off": t_off}
    if ee_pos is not None:
        # the end effector before step t is ee_pos[t - 1] (after step t - 1); at reset, ee_pos[0]
        ee = np.asarray(ee_pos, np.float64)
        ee_at = lambda t: np.take_along_axis(ee, np.maximum(t - 1, 0)[:, None, None], axis=1)[:, 0]  # noqa: E731
        out["ee_moved"] = np.where(t_off > 0, np.linalg.norm(ee_at(t_off) - ee_at(t_open), axis=-1), np.nan)
    return out


def lost_after_set_down(scene: str, st: dict[str, np.ndarray], ev: dict[str, np.ndarray]) -> dict[str, Any]:
    """Counts over the episodes that were carried, set down within tolerance and not placed
    (`st` from `task_stages`, `ev` from `set_down_events`): "n", "off_before_release" (the block
    already beyond tolerance when the release began, or no release), "off_after_release", and
    "fell" (ending more than 2 cm below the goal: off the bottom block or the target's height)."""
    tol = stages.place_tolerance(scene)
    lost = np.asarray(st["carried"], bool) & ~np.asarray(st["placed"], bool) & ~np.asarray(st["set_down_off"], bool)
    before = lost & ~(ev["xy_open"] < tol)  # nan (no release) counts as before
    return {"n": int(lost.sum()), "off_before_release": int(before.sum()), "off_after_release": int((lost & ~before).sum()),
            "fell": int((lost & (ev["dz_end"] < -0.02)).sum()),
            "steps_set_to_open_median": float(np.median((ev["t_open"] - ev["t_set"])[lost & (ev["t_open"] >= 0)]))
            if (lost & (ev["t_open"] >= 0)).any() else None,
            "steps_open_to_off": [int(v) for v in (ev["t_off"] - ev["t_open"])[lost & (ev["t_off"] >= 0)]],
            "ee_moved_cm": [round(100 * float(v), 2) for v in ev["ee_moved"][lost]] if "ee_moved" in ev else None,
            "xy_cm": {k: [round(100 * float(v), 2) for v in ev[k][lost]] for k in ("xy_set", "xy_open", "xy_end")}}


def main(argv=None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="stack", choices=("pick_place", "stack"))
    p.add_argument("--skills", required=True, help="a skill file of `hsmm-scenes` (skills_<scene>.npz)")
    p.add_argument("--protocol", default="random", choices=("random", "paper"))
    p.add_argument("--episodes", type=int, default=250)
    p.add_argument("--batch", type=int, default=125)
    p.add_argument("--seed", type=int, default=1, help="reset keys split(key(seed), episodes), as hsmm-scenes")
    p.add_argument("--out", default=str(OUT))
    a = p.parse_args(argv)
    if a.episodes < 1 or a.batch < 1:
        p.error(f"--episodes, --batch: expected >= 1, got {a.episodes}, {a.batch}")
    model = scenes.load_model(a.skills)
    env = scene_planner.make_env(a.scene, a.batch, "auto", 0.0, a.protocol)
    keys = jax.random.split(jax.random.key(a.seed), a.episodes)
    phi, act, ee, succ, opening, mode = [], [], [], [], [], []
    for lo in range(0, a.episodes, a.batch):
        k = keys[lo:lo + a.batch]
        pad = a.batch - k.shape[0]
        k = jnp.concatenate([k, keys[:pad]]) if pad else k
        init = scene_planner.initial_conditions(env, k)
        pl = scene_planner.plan_batch(model, env, init, "plan")
        ep = jax.block_until_ready(scene_planner.replay(env, pl.actions, k))
        m = a.batch - pad
        phi.append(np.asarray(ep.phi)[:m]), act.append(np.asarray(ep.action)[:m]), ee.append(np.asarray(ep.ee_pos)[:m])
        succ.append(np.asarray(ep.success)[:m]), opening.append(np.asarray(ep.opening)[:m]), mode.append(np.asarray(pl.mode)[:m])
        print(f"  {min(lo + a.batch, a.episodes)} / {a.episodes} episodes", flush=True)
    phi, act, ee, succ, opening, mode = (np.concatenate(x) for x in (phi, act, ee, succ, opening, mode))
    st = stages.task_stages(a.scene, phi, opening, succ)
    ev = set_down_events(a.scene, phi, act, ee)
    res = {"scene": a.scene, "skills": a.skills, "args": vars(a), "success": float(succ.mean()),
           "by_mode": {}}
    for m, name in ((scenes.ABOVE, "top"), (scenes.SIDE, "side")):
        sel = mode == m
        if sel.any():
            r = lost_after_set_down(a.scene, {k: v[sel] for k, v in st.items()}, {k: v[sel] for k, v in ev.items()})
            res["by_mode"][name] = {"episodes": int(sel.sum()), "success": float(succ[sel].mean()),
                                    "stages": stages.stage_summary({k: v[sel] for k, v in st.items()}),
                                    "lost_after_set_down": r}
            print(f"{name}: {sel.sum()} episodes, success {100 * succ[sel].mean():.1f}%; set down within tolerance and "
                  f"lost: {r['n']} ({r['off_before_release']} off before the release, {r['off_after_release']} after; "
                  f"{r['fell']} fell; median {r['steps_set_to_open_median']} steps from set-down to release; off the goal "
                  f"{r['steps_open_to_off']} steps after the release, the hand moved {r['ee_moved_cm']} cm by then)", flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    path = write_json_atomic(out / f"set_down_{a.scene}.json", res)
    print(f"wrote {path}")
    return res


if __name__ == "__main__":
    main()
