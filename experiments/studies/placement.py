"""Study: where armdn puts the block, against where it should (pick_place, stack; one checkpoint).

    python -m experiments.studies.placement CHECKPOINT --scene stack --demos stack.npz [--episodes 200]

Rolls the checkpoint's policy out (mixture mean, the sweep's evaluation env and horizon), takes
the task stages (`envs.stages.task_stages`) and, over the episodes whose block was
grasped, fits the final block position by least squares to the goal and the block's start,

    x_final ~= G x_goal + S x_start + c        (xy, a 2x5 fit),

so G = I, S = 0 is a policy that follows the goal and forgets the start, G = 0 one that puts
every block at the same place. The same fit over the demonstrations' final block positions is
the reference. Prints both and writes `placement_<scene>.txt` and `.png` (final block positions
with arrows from their goals) under experiments/results/studies/.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

import envs
from armdn import evaluation, scenes
from armdn.checkpoint import restore_checkpoint
from armdn.policy import make_policy, policy_params
from envs import stages
from lfd_common.io import save_palette_png

OUT = Path(__file__).resolve().parents[1] / "results" / "studies"


def placement_fit(final_xy: np.ndarray, goal_xy: np.ndarray, start_xy: np.ndarray) -> dict:
    """Least-squares x_final ~= G x_goal + S x_start + c over E episodes ([E, 2] each); returns
    G [2, 2], S [2, 2], c [2] and the rms residual (m)."""
    if len(final_xy) < 6:
        raise ValueError(f"placement_fit: need at least 6 episodes, got {len(final_xy)}")
    X = np.concatenate([goal_xy, start_xy, np.ones((len(goal_xy), 1))], 1)
    W, *_ = np.linalg.lstsq(X, final_xy, rcond=None)
    resid = final_xy - X @ W
    return {"G": W[:2].T, "S": W[2:4].T, "c": W[4], "rms_residual": float(np.sqrt(np.mean(np.sum(resid ** 2, 1))))}


def describe(name: str, fit: dict, err: np.ndarray) -> str:
    g, s = fit["G"], fit["S"]
    return (f"{name}: G = [[{g[0, 0]:.2f}, {g[0, 1]:.2f}], [{g[1, 0]:.2f}, {g[1, 1]:.2f}]], "
            f"S = [[{s[0, 0]:.2f}, {s[0, 1]:.2f}], [{s[1, 0]:.2f}, {s[1, 1]:.2f}]], "
            f"rms residual {100 * fit['rms_residual']:.1f} cm; final xy error median {100 * np.median(err):.1f} cm")


def rollout_phi(checkpoint: str, scene: str, n: int, batch: int):
    """[E, T+1, 6] phi (the final one included), final finger opening [E], success [E]."""
    state, tcfg = restore_checkpoint(checkpoint)
    env = evaluation.make_env(scene, batch=min(batch, n))
    policy, params = make_policy(tcfg.model, how="mean"), policy_params(state.params, state.norm)
    phis, opening, success = [], [], []
    for c in range(-(-n // env.config.max_batch)):
        traj, _ = envs.rollout(env, policy, params, jax.random.fold_in(jax.random.key(1000), c), env.config.max_batch)
        phis.append(np.concatenate([np.asarray(traj.obs["phi"]), np.asarray(traj.final_obs["phi"])[:, None]], 1))
        opening.append(np.asarray(traj.final_obs["gripper"])[:, 0])
        success.append(np.asarray(traj.success[:, -1]))
    return np.concatenate(phis)[:n], np.concatenate(opening)[:n], np.concatenate(success)[:n]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--scene", required=True, choices=envs.core.MANIPULATION)
    p.add_argument("--demos", required=True, help="the demonstrations the checkpoint was trained on (.npz)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--batch", type=int, default=100)
    a = p.parse_args(argv)

    demos, _ = scenes.load_demos(a.scene, a.demos, 50)
    last = np.asarray(demos.lengths) - 1
    dphi = np.asarray(demos.phi)[np.arange(len(last)), last]  # [N, 6] at each demonstration's end
    dstart = np.asarray(demos.phi)[:, 0, :2]
    demo_fit = placement_fit(dphi[:, :2], dphi[:, 3:5], dstart)
    demo_err = np.linalg.norm(dphi[:, :2] - dphi[:, 3:5], axis=1)

    phi, opening, success = rollout_phi(a.checkpoint, a.scene, a.episodes, a.batch)
    st = stages.task_stages(a.scene, phi, opening, success)
    g = st["grasped"]
    final, goal, start = phi[g, -1, :2], phi[g, -1, 3:5], phi[g, 0, :2]
    fit = placement_fit(final, goal, start)
    err = final - goal
    closest = st["closest_xy"][g]  # nearest the lifted block came to the goal
    moved = np.linalg.norm(phi[g, -1, 3:5] - phi[g, 0, 3:5], axis=1)  # how far the target / bottom block moved
    lines = [f"{a.scene}, {a.checkpoint}, {a.episodes} episodes (mixture mean): " + stages.stage_line(stages.stage_summary(st)),
             describe(f"demonstrations ({len(last)})", demo_fit, demo_err),
             describe(f"armdn, {int(g.sum())} grasped episodes", fit, np.linalg.norm(err, axis=1)),
             f"armdn mean error vector (final - goal, xy): ({100 * err[:, 0].mean():.1f}, {100 * err[:, 1].mean():.1f}) cm, "
             f"spread (std) ({100 * err[:, 0].std():.1f}, {100 * err[:, 1].std():.1f}) cm",
             f"closest xy approach of the lifted block to the goal: median {100 * np.median(closest):.1f} cm, "
             f"within 1.5 / 3 / 5 cm in {100 * np.mean(closest < 0.015):.0f} / {100 * np.mean(closest < 0.03):.0f} / "
             f"{100 * np.mean(closest < 0.05):.0f}% of grasped episodes",
             f"goal moved during the episode (target change, or the bottom block pushed) by more than 1 cm in "
             f"{100 * np.mean(moved > 0.01):.0f}% of grasped episodes"]
    print("\n".join(lines))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"placement_{a.scene}.txt").write_text("\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 5.2))
    ok = st["success"][g]
    ax.quiver(goal[:, 1], goal[:, 0], err[:, 1], err[:, 0], angles="xy", scale_units="xy", scale=1, width=0.003,
              color=np.where(ok, "tab:green", "tab:red"))
    ax.scatter(goal[:, 1], goal[:, 0], s=6, c="k", label="goal (the bottom block / target)")
    ax.scatter([], [], c="tab:red", marker=r"$\rightarrow$", s=60, label="to the final block, failed")
    ax.scatter([], [], c="tab:green", marker=r"$\rightarrow$", s=60, label="to the final block, success")
    ax.set_xlabel("y (m)")
    ax.set_ylabel("x (m)")
    pts = np.concatenate([goal, final])
    ax.set_xlim(pts[:, 1].min() - 0.02, pts[:, 1].max() + 0.02)
    ax.set_ylim(pts[:, 0].min() - 0.02, pts[:, 0].max() + 0.02)
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title(f"{a.scene}: where the grasped block ends (G diag {fit['G'][0, 0]:.2f}, {fit['G'][1, 1]:.2f})", fontsize=9)
    fig.tight_layout()
    save_palette_png(fig, OUT / f"placement_{a.scene}.png", dpi=120)
    plt.close(fig)
    print(f"wrote {OUT / f'placement_{a.scene}.txt'} and .png")


if __name__ == "__main__":
    main()
