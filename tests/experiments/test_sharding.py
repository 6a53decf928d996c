"""A sharded sweep over 8 forced CPU devices equals the unsharded jit(vmap) run."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from experiments.sharding import run_sweep

SCRIPT = textwrap.dedent(
    """
    import json, jax, jax.numpy as jnp, numpy as np, optax
    from experiments.sharding import run_sweep, sweep_mesh

    def train(key, lr, data):
        x, y = data
        w = jax.random.normal(key, (x.shape[1],))
        opt = optax.adam(lr)
        def step(carry, _):
            w, s = carry
            loss, g = jax.value_and_grad(lambda w: jnp.mean((x @ w - y) ** 2))(w)
            u, s = opt.update(g, s)
            return (optax.apply_updates(w, u), s), loss
        (w, _), losses = jax.lax.scan(step, (w, opt.init(w)), None, length=50)
        return {"w": w, "losses": losses}

    x = jax.random.normal(jax.random.key(1), (32, 4)); y = x @ jnp.arange(4.0)
    keys = jax.random.split(jax.random.key(0), 5)           # 5 sweep points over 8 devices
    lrs = jnp.array([1e-3, 3e-3, 1e-2, 3e-2, 1e-1])
    sharded = run_sweep(train, keys, lrs, (x, y), in_axes=(0, 0, None))
    single = run_sweep(train, keys, lrs, (x, y), in_axes=(0, 0, None), mesh=sweep_mesh(jax.devices()[:1]))
    plain = jax.jit(jax.vmap(train, in_axes=(0, 0, None)))(keys, lrs, (x, y))
    print(json.dumps({
        "n_devices": jax.device_count(),
        "shape": list(sharded["losses"].shape),
        "max_diff_vs_plain": max(float(np.max(np.abs(sharded[k] - np.asarray(plain[k])))) for k in plain),
        "max_diff_vs_single": max(float(np.max(np.abs(sharded[k] - single[k]))) for k in plain),
        "loss_falls": bool(np.all(sharded["losses"][:, -1] < sharded["losses"][:, 0])),
    }))
    """
)


def test_sharded_sweep_over_eight_cpu_devices_equals_unsharded():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["n_devices"] == 8
    assert res["shape"] == [5, 50]
    assert res["max_diff_vs_plain"] < 1e-5 and res["max_diff_vs_single"] < 1e-5
    assert res["loss_falls"]


def test_single_device_sweep_and_bad_axes():
    f = lambda k, s: jax.random.normal(k, (3,)) * s
    keys = jax.random.split(jax.random.key(0), 4)
    out = run_sweep(f, keys, 2.0, in_axes=(0, None))
    np.testing.assert_allclose(out, np.asarray(jax.vmap(f, in_axes=(0, None))(keys, 2.0)), rtol=1e-6)
    with pytest.raises(ValueError, match="in_axes"):
        run_sweep(f, keys, 2.0, in_axes=(0, 1))
    with pytest.raises(ValueError, match="one common leading"):
        run_sweep(lambda a, b: a + b, np.zeros(3), np.zeros(4), in_axes=(0, 0))


EVAL_SCRIPT = textwrap.dedent(
    """
    import json, jax, numpy as np
    import envs
    from armdn import model as M
    from armdn.policy import make_policy, policy_params
    from experiments import armdn_paper as A
    from experiments.sharding import sweep_mesh

    env = envs.make("reach", impl="jax", horizon=3, goal_change_prob=1.0)
    cfg = A.train_config("ac_lstm_mdn", "reach", A.Hyper(hidden=8, n_components=2)).model
    params = policy_params(M.init(jax.random.key(0), cfg), M.identity_normalizer(cfg))
    pol = make_policy(cfg, how="sample")
    key = jax.random.key(5)
    sharded = A.rollout_chunk(env, pol, params, key, 6, sweep_mesh())     # 6 episodes over 8 devices
    plain = A.rollout_chunk(env, pol, params, key, 6, None)               # envs.rollout on one device
    diff = max(float(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))))
               for a, b in zip(jax.tree.leaves(sharded), jax.tree.leaves(plain)))
    print(json.dumps({"n_devices": jax.device_count(), "shape": list(np.shape(sharded.action)), "max_diff": diff}))
    """
)


@pytest.mark.slow
def test_sharded_evaluation_rollouts_equal_one_device_rollouts():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", EVAL_SCRIPT], env=env, cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["n_devices"] == 8 and res["shape"] == [6, 3, 8]
    assert res["max_diff"] < 1e-4
