"""A small synthetic demonstration set in the contract's layout (for tests and benchmarks).

Joint trajectories relax towards a goal configuration, q_{t+1} = q_t + rate (g_t - q_t), where
g_t = B phi_t is a fixed linear map of the task input phi_t (a goal position); the goal jumps to
a new one at a random step in the middle of each demonstration, as in the paper's changing-goal
experiments. The gripper command switches from 0 (open) to 1 (closed) at a fixed fraction of
each demonstration. Lengths vary; padding repeats the last valid row.
"""

from __future__ import annotations

import numpy as np


def make_demos(n_demos: int = 8, t_max: int = 40, *, n_joints: int = 7, n_phi: int = 3, task: int = 0,
               rate: float = 0.15, min_length: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    """Return a dict with "lengths" [N] int32, "qpos"/"qvel" [N,T,J], "action" [N,T,J+1],
    "gripper" [N,T], "ee_pos" [N,T,3], "phi" [N,T,n_phi], "psi" [N,3], "success" [N] bool
    (float32 arrays; the subset of the `envs.data` schema that armdn reads)."""
    rng = np.random.default_rng(seed)
    min_length = t_max // 2 if min_length is None else min_length
    B = rng.normal(0.0, 0.5, (n_joints, n_phi))
    lengths = rng.integers(min_length, t_max + 1, n_demos).astype(np.int32)
    qpos = np.zeros((n_demos, t_max, n_joints))
    phi = np.zeros((n_demos, t_max, n_phi))
    grip = np.zeros((n_demos, t_max))
    for i in range(n_demos):
        L = int(lengths[i])
        switch = int(rng.integers(L // 3, 2 * L // 3 + 1))
        goals = rng.uniform(-1.0, 1.0, (2, n_phi))
        q = rng.normal(0.0, 0.2, n_joints)
        for t in range(t_max):
            tt = min(t, L - 1)
            p = goals[0] if tt < switch else goals[1]
            phi[i, t] = p
            grip[i, t] = 1.0 if tt >= int(0.75 * L) else 0.0
            qpos[i, t] = q
            if t < L - 1:
                q = q + rate * (B @ p - q)
    qvel = np.concatenate([np.zeros_like(qpos[:, :1]), np.diff(qpos, axis=1)], axis=1)
    action = np.concatenate([np.concatenate([qpos[:, 1:], qpos[:, -1:]], axis=1), grip[..., None]], axis=-1)
    psi = np.zeros((n_demos, 3))
    psi[:, task] = 1.0
    f = np.float32
    return {
        "lengths": lengths, "qpos": qpos.astype(f), "qvel": qvel.astype(f), "action": action.astype(f),
        "gripper": grip.astype(f), "ee_pos": qpos[..., :3].astype(f), "phi": phi.astype(f), "psi": psi.astype(f),
        "success": np.ones(n_demos, bool),
    }
