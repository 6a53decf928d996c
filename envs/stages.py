"""How far a manipulation episode got: the task stages of pick_place and stack, from the scenes' configs.

    stages = task_stages("pick_place", phi, opening, success)   # {stage: [E] bool, "xy_err": [E] m}
    stage_line(stage_summary(stages))                          # 'grasped 90.0% > carried 62.0% > ...'
    by = success_by(success, episode_conditions("pick_place", phi, psi))  # {"grasp_mode": {"top": ...}, ...}
    stages_by(stages, {"grasp_mode": labels})                  # {"grasp_mode": {"top": stage_summary, ...}}
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs import pick_place, stack
from envs.core import GRASP_MODES, MANIPULATION, block_goal

STAGES = ("grasped", "carried", "placed", "released", "success")
# names of the labels `episode_conditions` gives, per condition
CONDITIONS = {"grasp_mode": GRASP_MODES, "target_move": ("none", "before the lift", "while lifted")}


def _config(scene: str):
    if scene not in MANIPULATION:
        raise ValueError(f"scene: task stages are defined for {MANIPULATION}, got {scene!r}")
    return pick_place.default_config() if scene == "pick_place" else stack.default_config()


def place_tolerance(scene: str) -> float:
    """The scene's success tolerance (m): pick_place's `success_radius` (3D), stack's
    `xy_tolerance`, from the scene's default config."""
    config = _config(scene)
    return float(config.success_radius if scene == "pick_place" else config.xy_tolerance)


def task_stages(scene: str, phi: np.ndarray, opening: np.ndarray, success: np.ndarray) -> dict[str, np.ndarray]:
    """Where each manipulation episode got to: {stage: [E] bool}, each stage implying the ones before.

    phi [E, T, F] (block xyz, target xyz (pick_place) / bottom block xyz (stack), then the
    block's yaw; the last step included), opening [E] the final finger opening, success [E] the scene's test. With b the
    block, g the goal (the target, or the bottom block raised one block height) and tol the
    scene's tolerance (3 cm, 3D / 1.5 cm, xy):
      grasped:  max_t b_z(t) - b_z(0) > the lift trigger's `lift_height` (2 cm);
      carried:  grasped and some step has the lifted block (> 1 cm up) within tol of g in xy;
      placed:   carried and the final block within tol of g (pick_place: 3D; stack: xy, and
                |b_z - g_z| < 1 cm);
      released: placed and the final opening > the scene's `release_opening` (0.7);
      success:  released and the scene's success test (which also asks for rest).
    Also "xy_err" [E] (m): the final xy distance of block to goal; "closest_xy" [E] (m): the
    least xy distance of the lifted block to the goal (inf when it was never lifted 1 cm); and
    "set_down_xy" [E] (m): the xy distance to the goal where the grasped block was first set
    down, the first step from its highest one with |b_z - g_z| < 1 cm (inf when it never came
    down to the goal's height, or was not grasped), and "set_down_off" [E] bool: set_down_xy >=
    tol. A carried block that is not placed was lost setting down (set_down_off) or after it
    (the release and the retreat).
    """
    if scene not in MANIPULATION:
        raise ValueError(f"scene: task stages are defined for {MANIPULATION}, got {scene!r}")
    phi = np.asarray(phi, np.float64)
    if phi.ndim != 3 or phi.shape[-1] < 6 or phi.shape[1] < 1:
        raise ValueError(f"phi: expected [E, T, >= 6] with T >= 1, got shape {phi.shape}")
    tol = place_tolerance(scene)
    block = phi[..., :3]
    goal = block_goal(scene, phi)
    rise = block[..., 2] - block[:, :1, 2]
    xy = np.linalg.norm(block[..., :2] - goal[..., :2], axis=-1)
    grasped = rise.max(axis=1) > _config(scene).lift_height
    closest = np.where(rise > 0.01, xy, np.inf).min(axis=1)
    carried = grasped & (closest < tol)
    if scene == "stack":
        at_goal = (xy[:, -1] < tol) & (np.abs(block[:, -1, 2] - goal[:, -1, 2]) < 0.01)
    else:
        at_goal = np.linalg.norm(block[:, -1] - goal[:, -1], axis=-1) < tol
    placed = carried & at_goal
    released = placed & (np.asarray(opening) > _config(scene).release_opening)
    t_set = set_down_step(scene, phi)
    first_down = np.take_along_axis(xy, np.maximum(t_set, 0)[:, None], axis=1)[:, 0]
    set_down = np.where(grasped & (t_set >= 0), first_down, np.inf)
    return {"grasped": grasped, "carried": carried, "placed": placed, "released": released,
            "success": released & np.asarray(success, bool), "xy_err": xy[:, -1], "closest_xy": closest,
            "set_down_xy": set_down, "set_down_off": set_down >= tol}


def set_down_step(scene: str, phi: np.ndarray) -> np.ndarray:
    """[E] int: the step (index into phi [E, T, >= 6], as in `task_stages`) where the block was
    first set down, the first step from its highest one with |b_z - g_z| < 1 cm; -1 where none."""
    phi = np.asarray(phi, np.float64)
    block, goal = phi[..., :3], block_goal(scene, phi)
    steps = np.arange(phi.shape[1])
    down = (steps >= block[..., 2].argmax(axis=1)[:, None]) & (np.abs(block[..., 2] - goal[..., 2]) < 0.01)
    return np.where(down.any(axis=1), down.argmax(axis=1), -1)


def stage_summary(stages: dict[str, np.ndarray]) -> dict[str, Any]:
    """{stage: fraction of episodes that got that far} plus the median final xy error (cm) of
    the grasped episodes (None without stages, or when none was grasped). With stages that hold
    "set_down_off", the carried blocks that were not placed, split by where they were lost
    (fractions of all episodes): "lost_setting_down" (set down off the goal, or never down at
    its height) and "lost_after_set_down" (set down within tolerance, then moved)."""
    if not stages:
        return {}
    out: dict[str, Any] = {k: float(np.mean(stages[k])) for k in STAGES}
    g = np.asarray(stages["grasped"], bool)
    out["xy_err_cm_median_grasped"] = float(100 * np.median(stages["xy_err"][g])) if g.any() else None
    if "set_down_off" in stages:
        lost = np.asarray(stages["carried"], bool) & ~np.asarray(stages["placed"], bool)
        off = np.asarray(stages["set_down_off"], bool)
        out["lost_setting_down"] = float(np.mean(lost & off))
        out["lost_after_set_down"] = float(np.mean(lost & ~off))
    return out


def stage_line(summary: dict[str, Any]) -> str:
    """'grasped 80% > carried 40% > ...; grasped blocks end 2.1 cm (median) from the goal'."""
    if not summary:
        return ""
    line = " > ".join(f"{k} {100 * summary[k]:.1f}%" for k in STAGES)
    err = summary["xy_err_cm_median_grasped"]
    line += "" if err is None else f"; grasped blocks end {err:.1f} cm (median, xy) from the goal"
    if "lost_setting_down" in summary:
        line += (f"; carried, not placed: {100 * summary['lost_setting_down']:.1f}% set down off the goal, "
                 f"{100 * summary['lost_after_set_down']:.1f}% moved after")
    return line


def episode_conditions(scene: str, phi: np.ndarray, psi: np.ndarray) -> dict[str, np.ndarray]:
    """What each manipulation episode asked for, and where its target move found the block, to
    break success down by: {condition: [E] int}, label i meaning `CONDITIONS[condition][i]`.

    phi [E, T, >= 6] as in `task_stages`; psi [E, >= 1, >= 2] the task description, whose last
    two entries are the one-hot grasp mode (`envs.core.Env.task_description`). "grasp_mode": the
    mode psi asks for at the first step (-1 when none is asked, which `success_by` leaves out).
    pick_place also gets "target_move": 0 when the target never moved more than 1 mm, else 1
    when the block was less than 1 cm up at the first step the target had moved, 2 when it was
    lifted then. The paper protocol moves the target on the lift; the random one at a time in
    its schedule, so there "target_move" depends on the policy's timing as well as on the
    episode: label 1 holds the grasps that had not lifted the block by then, the failed ones
    and a block set down before the move included, and two models differ in its counts.
    """
    if scene not in MANIPULATION:
        raise ValueError(f"scene: episode conditions are defined for {MANIPULATION}, got {scene!r}")
    phi, psi = np.asarray(phi, np.float64), np.asarray(psi)
    if phi.ndim != 3 or phi.shape[-1] < 6 or phi.shape[1] < 1:
        raise ValueError(f"phi: expected [E, T, >= 6] with T >= 1, got shape {phi.shape}")
    if psi.ndim != 3 or psi.shape[0] != phi.shape[0] or psi.shape[1] < 1 or psi.shape[-1] < len(GRASP_MODES):
        raise ValueError(f"psi: expected [E, >= 1, >= {len(GRASP_MODES)}] with E = {phi.shape[0]}, got shape {psi.shape}")
    one_hot = psi[:, 0, -len(GRASP_MODES):]
    out = {"grasp_mode": np.where(one_hot.max(-1) > 0.5, one_hot.argmax(-1), -1)}
    if scene == "pick_place":
        target = phi[..., 3:6]
        moved = np.linalg.norm(target - target[:, :1], axis=-1) > 1e-3
        first = moved.argmax(axis=1)
        rise = phi[np.arange(len(phi)), first, 2] - phi[:, 0, 2]
        out["target_move"] = np.where(moved.any(axis=1), np.where(rise > 0.01, 2, 1), 0)
    return out


def success_by(success: np.ndarray, conditions: dict[str, np.ndarray]) -> dict[str, dict[str, dict[str, Any]]]:
    """{condition: {label name: {"rate": success rate (float), "n": episodes (int)}}} over the
    labels that occur.

    success [..., E] bool; every label array [..., E] int, of success's shape or one that
    broadcasts to it (e.g. [E] labels for [seeds, E] success, pooled); negative labels are left out."""
    success = np.asarray(success, bool)
    out = {}
    for cond, labels in conditions.items():
        if cond not in CONDITIONS:
            raise ValueError(f"conditions: expected keys among {tuple(CONDITIONS)}, got {cond!r}")
        labels = np.asarray(labels)
        try:
            labels = np.broadcast_to(labels, success.shape)
        except ValueError:
            raise ValueError(f"conditions[{cond!r}]: labels of shape {labels.shape} do not broadcast to "
                             f"success's {success.shape}") from None
        names = CONDITIONS[cond]
        out[cond] = {names[i]: {"rate": float(success[labels == i].mean()), "n": int((labels == i).sum())}
                     for i in range(len(names)) if (labels == i).any()}
    return out


def stages_by(stages: dict[str, np.ndarray], conditions: dict[str, np.ndarray]) -> dict[str, dict[str, dict[str, Any]]]:
    """{condition: {label name: `stage_summary` of the episodes with that label}} over the labels
    that occur; `stages` as `task_stages` gives them ([..., E] each), labels as for `success_by`."""
    if not stages:
        return {}
    shape = np.shape(stages["success"])
    out = {}
    for cond, labels in conditions.items():
        if cond not in CONDITIONS:
            raise ValueError(f"conditions: expected keys among {tuple(CONDITIONS)}, got {cond!r}")
        labels = np.broadcast_to(np.asarray(labels), shape)
        out[cond] = {name: stage_summary({k: np.asarray(v)[labels == i] for k, v in stages.items()})
                     for i, name in enumerate(CONDITIONS[cond]) if (labels == i).any()}
    return out


def success_by_line(by: dict[str, dict[str, dict[str, Any]]]) -> str:
    """'grasp_mode: top 61.0% (n 190), side 40.2% (n 194); target_move: ...'; conditions with one label are left out."""
    parts = [f"{cond}: " + ", ".join(f"{name} {100 * v['rate']:.1f}% (n {v['n']})" for name, v in labels.items())
             for cond, labels in by.items() if len(labels) > 1]
    return "; ".join(parts)
