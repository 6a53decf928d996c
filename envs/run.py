"""Episodes of an env under a policy: `episode` (one, unbatched), `run_episodes` (many: batched,
chunked, padded) and `rollout` (n episodes of one key, with summary metrics).

Episode i of `run_episodes(env, policy, params, keys)` is `episode(env, policy, params_i, keys[i],
horizon)`: with (k_reset, k_init, k_run) = split(keys[i], 3), the env resets from k_reset (from
keys[i] itself with `exact_reset`, so that what was computed from `env.reset(keys[i])`, e.g. a plan,
is replayed in the same episode), the policy starts from k_init and step t draws split(k_run, T)[t].
params_i is `params` (params_axis None), its row i ("episode": one params per episode) or, for
"seed", every row s of `params` runs every episode (outputs [S, n, ...]).

Episodes run `max_batch` at a time in one jit(vmap) program; when n > max_batch, the last chunk is
padded to max_batch with the first episodes (their results dropped), so one program serves all
chunks. Episodes do not interact, so results do not depend on the chunking or the padding.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.core import Env, Policy
from lfd_common.sharding import run_sweep

PARAMS_AXES = (None, "episode", "seed")


class Trajectory(NamedTuple):
    """A batch of episodes (E episodes, T = horizon steps; "seed" runs lead with [S]).

    Attributes:
      obs: dict of [E, T, ...]: the observation the policy acted on at each step.
      action: [E, T, 8] the actions.
      reward: [E, T] reward after each step.
      done: [E, T] done after each step.
      success: [E, T] the success metric after each step.
      goal: [E, T, 3] the current goal after each step (schedule applied).
      final_obs: dict of [E, ...] the observation after the last step.
      final_metrics: dict of [E] the scene's metrics after the last step (`State.metrics`).
    """

    obs: dict[str, jax.Array]
    action: jax.Array
    reward: jax.Array
    done: jax.Array
    success: jax.Array
    goal: jax.Array
    final_obs: dict[str, jax.Array]
    final_metrics: dict[str, jax.Array]


def episode(env: Env, policy: Policy, params: Any, key: jax.Array, horizon: int, *,
            exact_reset: bool = False) -> Trajectory:
    """One episode: reset, then `horizon` policy steps in a lax.scan (unbatched; keys: module docstring)."""
    k_reset, k_init, k_run = jax.random.split(key, 3)
    state = env.reset(key if exact_reset else k_reset)
    carry = policy.init(params, state.obs, k_init)

    def body(c, k):
        state, carry = c
        action, carry = policy.apply(params, state.obs, carry, k)
        nxt = env.step(state, jnp.asarray(action, jnp.float32))
        out = (state.obs, action, nxt.reward, nxt.done, nxt.metrics["success"], nxt.info["goal"])
        return (nxt, carry), out

    (state, _), (obs, act, rew, done, succ, goal) = jax.lax.scan(
        body, (state, carry), jax.random.split(k_run, horizon))
    return Trajectory(obs, act, rew, done, succ, goal, state.obs, state.metrics)


def as_policy(policy) -> Policy:
    """`policy` as a (hashable) Policy; ValueError unless it has callable init and apply."""
    if not (callable(getattr(policy, "init", None)) and callable(getattr(policy, "apply", None))):
        raise ValueError(f"policy: expected a Policy(init, apply) of two functions, got {type(policy).__name__}")
    return Policy(policy.init, policy.apply)


def check_batch(env: Env, n_worlds: int, horizon: int) -> None:
    """ValueError unless n_worlds, horizon >= 1 and the Warp contact buffer holds n_worlds worlds."""
    if n_worlds < 1 or horizon < 1:
        raise ValueError(f"episodes, horizon: expected >= 1, got {n_worlds}, {horizon}")
    if env.impl == "warp" and n_worlds * env.contacts_per_env > env.naconmax:
        raise ValueError(f"episodes: {n_worlds} envs need naconmax >= {n_worlds * env.contacts_per_env}, the env "
                         f"has {env.naconmax} (make it with a larger max_batch or naconmax)")


def _batch_fn(env: Env, policy: Policy, horizon: int, params_axis: str | None, exact_reset: bool):
    one = functools.partial(episode, env, policy, horizon=horizon, exact_reset=exact_reset)
    batch = jax.vmap(one, in_axes=(0 if params_axis == "episode" else None, 0))
    return jax.vmap(batch, in_axes=(0, None)) if params_axis == "seed" else batch


@functools.lru_cache(maxsize=32)
def _compiled(env: Env, policy: Policy, horizon: int, params_axis: str | None, exact_reset: bool):
    return jax.jit(_batch_fn(env, policy, horizon, params_axis, exact_reset))


def chunk_rows(n: int, size: int) -> list[np.ndarray]:
    """Row indices of the chunks of n episodes, `size` at a time: [lo, hi) padded with rows 0, 1, ...
    to `size` when n > size (a single chunk of n <= size rows is not padded)."""
    if n <= size:
        return [np.arange(n)]
    return [np.concatenate([np.arange(lo, min(lo + size, n)), np.arange(max(0, lo + size - n))])
            for lo in range(0, n, size)]


def episode_chunks(env: Env, policy: Policy, params: Any, keys: jax.Array, horizon: int | None = None, *,
                   params_axis: str | None = None, exact_reset: bool = False, max_batch: int | None = None,
                   mesh=None) -> Iterator[tuple[int, int, Trajectory]]:
    """Yield (lo, hi, Trajectory of episodes lo..hi-1) chunk by chunk (module docstring).

    Args:
      keys: [n] episode keys.  params_axis: None, "episode" (params rows [n]) or "seed" (rows [S]).
      max_batch: episodes per chunk (default: the env's max_batch, divided by S for "seed").
      mesh: a mesh with a 'sweep' axis: each chunk's episodes are sharded over it
        (`lfd_common.sharding.run_sweep`; numpy outputs; params_axis None or "episode").
    """
    if params_axis not in PARAMS_AXES:
        raise ValueError(f"params_axis: expected one of {PARAMS_AXES}, got {params_axis!r}")
    if mesh is not None and params_axis == "seed":
        raise ValueError("mesh: shards episodes of one params (params_axis None or 'episode'), got 'seed'")
    policy = as_policy(policy)
    horizon = int(env.config.horizon if horizon is None else horizon)
    n = int(keys.shape[0])
    n_seeds = int(jax.tree.leaves(params)[0].shape[0]) if params_axis == "seed" else 1
    size = min(n, int(max_batch or max(1, env.config.max_batch // n_seeds)))
    check_batch(env, size * n_seeds, horizon)
    if params_axis == "episode":
        rows = {int(x.shape[0]) for x in jax.tree.leaves(params)}
        if rows != {n}:
            raise ValueError(f"params: expected one row per episode ({n}), got leading sizes {sorted(rows)}")
    run = _compiled(env, policy, horizon, params_axis, bool(exact_reset))
    for idx in chunk_rows(n, size):
        lo, hi = int(idx[0]), int(idx[0]) + min(size, n - int(idx[0]))
        k = keys if len(idx) == n else keys[idx]
        p = jax.tree.map(lambda x: x[idx], params) if params_axis == "episode" and len(idx) < n else params
        if mesh is None:
            traj = run(p, k)
        else:
            one = functools.partial(episode, env, policy, horizon=horizon, exact_reset=bool(exact_reset))
            traj = Trajectory(*run_sweep(one, p, k, in_axes=(0 if params_axis else None, 0), mesh=mesh))
        cut = (slice(None),) * (params_axis == "seed") + (slice(0, hi - lo),)
        yield lo, hi, traj if hi - lo == len(idx) else jax.tree.map(lambda x: x[cut], traj)


def run_episodes(env: Env, policy: Policy, params: Any, keys: jax.Array, horizon: int | None = None, *,
                 params_axis: str | None = None, exact_reset: bool = False, max_batch: int | None = None,
                 mesh=None) -> Trajectory:
    """All episodes of `keys` (`episode_chunks`), concatenated: leading axes [n] ([S, n] for "seed")."""
    parts = [t for _, _, t in episode_chunks(env, policy, params, keys, horizon, params_axis=params_axis,
                                              exact_reset=exact_reset, max_batch=max_batch, mesh=mesh)]
    if len(parts) == 1:
        return parts[0]
    axis = 1 if params_axis == "seed" else 0
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=axis), *parts)


def rollout(env: Env, policy: Policy, params: Any, key: jax.Array, n_envs: int, horizon: int | None = None):
    """Roll `policy` out in `n_envs` independent episodes of keys split(key, n_envs), in one program.

    Returns (Trajectory with leading axes [n_envs, horizon], metrics) where metrics has
    "success" [n_envs] (success at the last step), "success_rate" [] and "return" [n_envs].
    The env applies its own goal-change schedule inside `step`. Compiled programs are cached
    per (env, policy, horizon) and batch size.
    """
    if int(n_envs) < 1:
        raise ValueError(f"n_envs: expected >= 1, got {n_envs}")
    traj = run_episodes(env, policy, params, jax.random.split(key, int(n_envs)), horizon, max_batch=int(n_envs))
    success = traj.success[:, -1]
    return traj, {"success": success, "success_rate": jnp.mean(success.astype(jnp.float32)),
                  "return": jnp.sum(traj.reward, axis=1)}
