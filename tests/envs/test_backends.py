"""MJX (JAX and Warp backends) against C MuJoCo mj_step on the same scene and controls."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import sawyer

N_STEPS = 40
MODEL = sawyer.load_model("pick_place")


def _controls(m: mujoco.MjModel, n: int, amplitude: float) -> np.ndarray:
    """A smooth joint-target sweep away from home, fingers closing half-way."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    ctrl = np.tile(m.key_ctrl[0], (n, 1))
    ctrl[:, :7] += amplitude * np.sin(0.5 * np.pi * t) * np.array([1, -1, 1, 1, -1, 1, 1])
    ctrl[:, 7:] = sawyer.FINGER_OPEN * (1 - 0.5 * t)
    return ctrl.astype(np.float32)


def _initial(m):
    """Home pose; the block 2 cm above the table, sliding at 0.3 m/s (it lands and slides)."""
    qpos = m.key_qpos[0].copy()
    qpos[11] += 0.02
    qvel = np.zeros(m.nv)
    qvel[9] = 0.3
    return qpos.astype(np.float32), qvel.astype(np.float32)


def _c_mujoco(m, ctrls):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    d.qpos[:], d.qvel[:] = _initial(m)
    out, saturated = [], False
    for u in ctrls:
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
        saturated |= bool(np.any(np.abs(d.actuator_force[:7]) >= m.actuator_forcerange[:7, 1] - 1e-9))
    return np.array(out), saturated


_RUNNERS = {}


def _mjx(m, ctrls, impl):
    """qpos after each step of MJX (one compiled scan per backend, reused across cases)."""
    if impl not in _RUNNERS:
        _RUNNERS[impl] = _make_runner(m, impl)
    return np.asarray(_RUNNERS[impl](jnp.asarray(ctrls)))


def _make_runner(m, impl):
    mx = mjx.put_model(m, impl=impl)
    d = mjx.make_data(m, impl=impl, naconmax=64, njmax=128) if impl == "warp" else mjx.make_data(mx)
    qpos, qvel = _initial(m)
    d = d.replace(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel), ctrl=jnp.asarray(m.key_ctrl[0], jnp.float32))

    @jax.jit
    def run(d, ctrls):
        def body(d, u):
            d = mjx.step(mx, d.replace(ctrl=u))
            return d, d.qpos
        return jax.lax.scan(body, d, ctrls)[1]

    return lambda ctrls: run(d, ctrls)


# amplitude 0.08 rad: no servo saturates; 0.4 rad: the wrist servos hit their 9 Nm limit.
CASES = [("warp", 0.08, 1e-4), ("jax", 0.08, 1e-4), ("warp", 0.4, 1e-4),
         # MJX-JAX keeps a saturated servo's kv in implicitfast's velocity derivative (C MuJoCo
         # and MJX-Warp drop it): a bounded departure while saturated (measured 2.3e-2 rad).
         ("jax", 0.4, 5e-2)]


@pytest.mark.parametrize("impl, amplitude, tol", CASES)
def test_backend_matches_c_mujoco(impl, amplitude, tol):
    m = MODEL
    ctrls = _controls(m, N_STEPS, amplitude)
    ref, saturated = _c_mujoco(m, ctrls)
    assert saturated == (amplitude > 0.2)
    out = _mjx(m, ctrls, impl)
    assert np.all(np.isfinite(out))
    # the arm moved visibly, so agreement is not trivial
    assert np.abs(ref[-1, :7] - m.key_qpos[0, :7]).max() > 0.3 * amplitude
    assert np.abs(ref[-1, 9] - ref[0, 9]) > 0.01 and ref[:, 11].min() < ref[0, 11] - 0.015
    err_arm = np.abs(out[:, :9] - ref[:, :9]).max()
    err_block = np.abs(out[:, 9:12] - ref[:, 9:12]).max()
    print(f"{impl} amplitude {amplitude}: max |qpos| error arm+fingers {err_arm:.2e}, block position {err_block:.2e}")
    assert err_arm < tol
    assert err_block < tol


def test_the_jax_backend_on_a_cpu_warns_and_warp_does_not():
    """The JAX backend on a CPU names its speed and the thread-pool hang seen there; Warp is quiet."""
    import warnings

    import envs

    with pytest.warns(RuntimeWarning, match="intra-op thread pool"):
        envs.make("reach", impl="jax")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        envs.make("reach", impl="warp")


def _dot_precisions(hlo: str) -> set[str]:
    """The precision settings of the dot products in lowered StableHLO text."""
    import re

    dots = [line for line in hlo.splitlines() if "stablehlo.dot_general" in line]
    assert dots, "expected the physics to contain matrix products"
    return {m for line in dots for m in (re.findall(r"precision = \[([^\]]*)\]", line) or ["none given"])}


def test_matmul_precision_sets_the_precision_of_every_product_of_the_physics():
    """With matmul_precision="highest" every dot product of MJX's JAX step and forward pass in
    the reach scene is lowered at HIGHEST (full float32 on a GPU as on a CPU); by default they
    are lowered at DEFAULT, which leaves the choice to the platform (TF32 on recent NVIDIA
    GPUs); other values are refused."""
    import warnings

    import envs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the JAX backend on a CPU
        plain = envs.make("reach", impl="jax")
        full = envs.make("reach", impl="jax", matmul_precision="highest")
    state = full.reset(jax.random.key(0))
    action = jnp.zeros((8,), jnp.float32)
    for env, want in ((plain, {"DEFAULT, DEFAULT"}), (full, {"HIGHEST, HIGHEST"})):
        assert _dot_precisions(jax.jit(env.step).lower(state, action).as_text()) == want
        assert _dot_precisions(jax.jit(env.reset).lower(jax.random.key(0)).as_text()) == want
    with pytest.raises(ValueError, match="matmul_precision"):
        envs.make("reach", matmul_precision="tf32")
