"""A sharded sweep over 8 forced CPU devices equals the unsharded jit(vmap) run; the
environment decides whether jax.distributed is started."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from lfd_common.sharding import distributed_args, is_main_process, maybe_initialize, run_sweep

SCRIPT = textwrap.dedent(
    """
    import json, jax, jax.numpy as jnp, numpy as np, optax
    from lfd_common.sharding import run_sweep, sweep_mesh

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


def test_a_sweep_run_again_with_the_same_function_compiles_once():
    traces = []

    def f(k, s):
        traces.append(1)  # runs only while jax traces f
        return jax.random.normal(k, (3,)) * s

    keys = jax.random.split(jax.random.key(0), 4)
    first = run_sweep(f, keys, 2.0, in_axes=(0, None))
    again = run_sweep(f, jax.random.split(jax.random.key(1), 4), 3.0, in_axes=(0, None))
    assert len(traces) == 1
    np.testing.assert_allclose(again, np.asarray(jax.vmap(f, in_axes=(0, None))(jax.random.split(jax.random.key(1), 4), 3.0)),
                               rtol=1e-6)
    assert not np.allclose(first, again)


EXPLICIT = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
SLURM = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "node[1-2]", "SLURM_NTASKS": "2", "SLURM_PROCID": "1",
         "SLURM_LOCALID": "0"}


def test_distributed_args_from_the_environment():
    assert distributed_args({}) is None
    assert distributed_args(EXPLICIT) == {"coordinator_address": "10.0.0.1:1234", "num_processes": 4, "process_id": 3}
    assert distributed_args(dict(EXPLICIT, JAX_NUM_PROCESSES="1", JAX_PROCESS_ID="0")) is None
    assert distributed_args(SLURM) == {} and distributed_args(dict(SLURM, JAX_COORDINATOR_ADDRESS="n1:5")) == {}
    assert distributed_args(dict(SLURM, SLURM_NTASKS="1")) is None  # one task: one process
    assert distributed_args({k: v for k, v in SLURM.items() if k != "SLURM_STEP_NODELIST"}) is None  # not an srun step
    ompi = {"OMPI_MCA_orte_hnp_uri": "1.0;tcp://10.0.0.1:4000", "OMPI_COMM_WORLD_SIZE": "2"}
    assert distributed_args(ompi) == {} and distributed_args(dict(ompi, OMPI_COMM_WORLD_SIZE="1")) is None


@pytest.mark.parametrize("env, match", [
    ({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"}, "JAX_COORDINATOR_ADDRESS"),
    ({k: v for k, v in EXPLICIT.items() if k != "JAX_PROCESS_ID"}, "JAX_PROCESS_ID"),
    (dict(EXPLICIT, JAX_NUM_PROCESSES="two"), "JAX_NUM_PROCESSES: expected an integer"),
    (dict(EXPLICIT, JAX_PROCESS_ID="4"), "JAX_PROCESS_ID: expected 0 .. 3"),
    (dict(EXPLICIT, JAX_COORDINATOR_ADDRESS="10.0.0.1"), "host:port"),
    ({"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234"}, "JAX_COORDINATOR_ADDRESS: set, but"),
])
def test_distributed_args_reject_incomplete_settings(env, match):
    with pytest.raises(ValueError, match=match):
        distributed_args(env)


def test_maybe_initialize_leaves_one_process_alone():
    assert maybe_initialize({}) is False and not jax.distributed.is_initialized()
    assert is_main_process()
