"""Model step and unroll kernels against stepping by hand."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from armdn import mdn, model, unroll
from tests.helpers import assert_trees_close

CFG = model.ModelConfig(n_layers=3, hidden=8, n_components=3, n_phi=3)


def _params(cfg=CFG, seed=0):
    return model.init(jax.random.key(seed), cfg)


def _states(T=13, cfg=CFG, seed=1):
    return jax.random.normal(jax.random.key(seed), (T, cfg.state_dim))


@pytest.mark.parametrize("T,u,v", [(10, 2, 2), (7, 3, 1), (5, 1, 0), (12, 5, 5), (1, 2, 3)])
def test_schedule_mask(T, u, v):
    mask = unroll.schedule_mask(T, u, v)
    # independent construction: repeat a (u True, v False) block
    block = [True] * u + [False] * v
    want = (block * (T // len(block) + 1))[:T]
    np.testing.assert_array_equal(mask, want)


def test_schedule_mask_rejects_bad():
    with pytest.raises(ValueError, match="u"):
        unroll.schedule_mask(5, 0, 2)
    with pytest.raises(ValueError, match="UnrollConfig.v"):
        unroll.UnrollConfig(v=-1)


def _lstm_reference(params, carry, s):
    """A plain LSTM stack written from the equations (no fused projections)."""
    cfg = params.config
    hs, cs, below = [], [], None
    for l in range(cfg.n_layers):
        g = s @ params.w_in[l] + carry.h[l] @ params.w_h[l] + params.b[l]
        if l > 0:
            g = g + below @ params.w_below[l - 1]
        H = cfg.hidden
        i, f, gg, o = (g[k * H:(k + 1) * H] for k in range(4))
        c = jax.nn.sigmoid(f) * carry.c[l] + jax.nn.sigmoid(i) * jnp.tanh(gg)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        hs.append(h); cs.append(c); below = h
    return model.Carry(jnp.stack(hs), jnp.stack(cs))


def test_step_matches_reference_equations():
    p = _params()
    s = _states()
    carry = model.init_carry(CFG)
    ref = model.init_carry(CFG)
    step, reference = jax.jit(model.step), jax.jit(_lstm_reference)
    for t in range(4):
        carry, out = step(p, carry, s[t])
        ref = reference(p, ref, s[t])
    assert_trees_close(carry, ref, rtol=1e-5, atol=1e-6)
    assert out.means.shape == (3, CFG.out_dim) and out.log_scales.shape == (3,)


@pytest.mark.parametrize("wavefront,scan_unroll", [(True, 1), (False, 1), (True, 4), (False, 3)])
def test_teacher_forcing_equals_stepping_by_hand(wavefront, scan_unroll):
    p = _params()
    s = _states()
    un = unroll.train_unroll(p, s, jax.random.key(0), unroll.UnrollConfig(v=0, wavefront=wavefront, scan_unroll=scan_unroll))
    carry = model.init_carry(CFG)
    feats = []
    step = jax.jit(model.step)
    for t in range(s.shape[0]):
        carry, _ = step(p, carry, s[t])
        feats.append(model.features(carry))
    np.testing.assert_allclose(np.asarray(un.features), np.stack(feats), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(un.inputs), np.asarray(s))
    # batched under vmap (as in training) as well
    ub = jax.vmap(lambda x: unroll.train_unroll(p, x, jax.random.key(0), unroll.UnrollConfig(v=0, wavefront=wavefront)))(
        jnp.stack([s, 2 * s]))
    np.testing.assert_allclose(np.asarray(ub.features[0]), np.stack(feats), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("feedback,replay", [("mean", True), ("mean", False), ("mode", False), ("sample", True)])
def test_auto_conditioning_feeds_back_model_outputs(feedback, replay):
    p = _params()
    s = _states()
    cfg = unroll.UnrollConfig(u=2, v=3, feedback=feedback, replay=replay)
    key = jax.random.key(5)
    un = unroll.train_unroll(p, s, key, cfg)
    mask = unroll.schedule_mask(s.shape[0], 2, 3)
    D = CFG.out_dim
    carry = model.init_carry(CFG)
    pred = None
    step = jax.jit(model.step)
    predict = jax.jit(lambda out, k: model.predict(p, out, k, how=feedback))
    for t in range(s.shape[0]):
        x = s[t] if mask[t] else jnp.concatenate([pred, s[t, D:]])
        np.testing.assert_allclose(np.asarray(un.inputs[t]), np.asarray(x), rtol=1e-5, atol=1e-5)
        carry, out = step(p, carry, x)
        np.testing.assert_allclose(np.asarray(un.features[t]), np.asarray(model.features(carry)), rtol=1e-4, atol=1e-5)
        pred = predict(out, jax.random.fold_in(key, t))
    # fed-back steps really differ from the data
    assert not np.allclose(np.asarray(un.inputs[~mask, :D]), np.asarray(s[~mask, :D]))


def test_stop_gradient_option_changes_gradients_only_through_feedback():
    p = _params()
    s = _states()

    def loss_fn(params, flow):
        un = unroll.train_unroll(params, s, jax.random.key(0), unroll.UnrollConfig(u=2, v=2, stop_gradient=not flow))
        return jnp.sum(un.features[-1] ** 2)

    loss = jax.jit(loss_fn, static_argnums=1)
    grad = jax.jit(jax.grad(loss_fn), static_argnums=1)
    g_stop, g_flow = grad(p, False), grad(p, True)
    # head weights only reach the features through fed-back predictions
    assert np.all(np.asarray(g_stop.w_head) == 0)
    assert np.any(np.asarray(g_flow.w_head) != 0)
    # finite differences through the feedback path agree with the gradient (stop_gradient=False)
    direction = jax.random.normal(jax.random.key(3), p.w_head.shape)
    eps = 1e-3
    f = lambda a: loss(p.replace(w_head=p.w_head + a * direction), True)
    fd = (f(eps) - f(-eps)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(g_flow.w_head * direction)), float(fd), rtol=2e-2)


@pytest.mark.parametrize("feedback", ["mean", "sample"])
def test_replay_gives_the_auto_conditioned_loss_and_gradient(feedback):
    p = _params()
    s = _states()

    def loss(params, replay):
        cfg = unroll.UnrollConfig(u=3, v=2, feedback=feedback, replay=replay)
        un = unroll.train_unroll(params, s, jax.random.key(4), cfg)
        return jnp.mean(model.step_loss(params, model.head(params, un.features[:-1]), s[1:, :CFG.out_dim]))

    l1, g1 = jax.value_and_grad(loss)(p, True)
    l0, g0 = jax.value_and_grad(loss)(p, False)
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-5)
    assert_trees_close(g1, g0, rtol=1e-3, atol=1e-5)


def test_mse_head_and_diagonal_shapes():
    for cfg in (model.ModelConfig(hidden=4, n_components=2, head="mse"),
                model.ModelConfig(hidden=4, n_components=2, covariance="diagonal", predict="state")):
        p = model.init(jax.random.key(0), cfg)
        carry = model.init_carry(cfg, (5,))
        s = jax.random.normal(jax.random.key(1), (5, cfg.state_dim))
        carry, out = jax.jit(model.step)(p, carry, s)
        if cfg.head == "mse":
            assert out.shape == (5, cfg.out_dim)
        else:
            assert out.log_scales.shape == (5, 2, cfg.state_dim)
            f = model.features(carry)
            point, full = jax.jit(lambda f: (model.point_head(p, f), mdn.mean(model.head(p, f))))(f)
            np.testing.assert_allclose(np.asarray(point), np.asarray(full), rtol=1e-5, atol=1e-6)


def test_generate_open_loop_and_goal_schedule():
    p = _params()
    norm = model.identity_normalizer(CFG)
    s0 = jnp.zeros(CFG.state_dim).at[-3].set(1.0)
    q0 = jnp.arange(7.0) * 0.1
    H = 20
    phi = jnp.concatenate([jnp.ones((10, 3)), -jnp.ones((10, 3))])
    g = unroll.generate(p, norm, jax.random.key(0), s0, q0, H, phi, how="mean")
    assert g.q.shape == (H + 1, 7) and g.states.shape == (H + 1, CFG.state_dim)
    # open loop: q integrates the predicted deltas, the states carry the schedule's phi
    np.testing.assert_allclose(np.asarray(g.q[1:] - g.q[:-1]), np.asarray(g.states[1:, :7]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.states[1:, 8:11]), np.asarray(phi))
    # stepping by hand with the mean prediction gives the same deltas
    carry, s, q = model.init_carry(CFG), s0, q0
    step = jax.jit(model.step)
    for t in range(H):
        carry, out = step(p, carry, s)
        pred = mdn.mean(out)
        dq, gr = pred[:7], jnp.clip(pred[7:8], 0, 1)
        q = q + dq
        s = jnp.concatenate([dq, gr, phi[t], s0[-3:]])
    np.testing.assert_allclose(np.asarray(g.q[-1]), np.asarray(q), rtol=1e-4, atol=1e-5)
    # a callable phi and a closed loop with a robot that only moves half way; a model of measured
    # deltas is fed the measured motion and commands targets relative to where the arm is
    cfg_m = dataclasses.replace(CFG, delta="measured")
    g2 = unroll.generate(_params(cfg_m), norm, jax.random.key(0), s0, q0, H, lambda t, q: jnp.full(3, t * 0.1),
                         how="mean", robot_fn=lambda rs, target, grip: (rs + 1, 0.5 * target), robot_state=jnp.zeros(()))
    np.testing.assert_allclose(np.asarray(g2.q[1:]), 0.5 * np.asarray(g2.targets), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g2.states[1:, :7]), np.asarray(g2.q[1:] - g2.q[:-1]), atol=1e-6)
    np.testing.assert_allclose(np.asarray(g2.states[1:, 8]), 0.1 * np.arange(1, H + 1), rtol=1e-5)
    with pytest.raises(ValueError, match="phi"):
        unroll.generate(p, norm, jax.random.key(0), s0, q0, H, jnp.zeros((H - 1, 3)))
    with pytest.raises(ValueError, match="s0"):
        unroll.generate(p, norm, jax.random.key(0), s0[:5], q0, H)


def test_generate_closed_loop_follows_the_commanded_layout():
    """A model of commanded deltas (CFG's default layout) in closed loop with a lagging robot is fed
    the predicted increments, its targets integrate them, and it steps exactly as `armdn.policy`
    (targets="integrate") does on the same robot."""
    from armdn import policy

    assert CFG.delta == "commanded"
    p = _params()
    norm = model.Normalizer(jnp.linspace(-0.1, 0.1, CFG.state_dim), jnp.linspace(0.5, 1.5, CFG.state_dim))
    psi = jnp.array([0.0, 0.0, 1.0])
    phi = lambda t, q: jnp.stack([0.3 + 0.01 * t, -0.2, 0.1 * jnp.sum(q)])  # noqa: E731
    q0 = jnp.arange(7.0) * 0.1
    s0 = jnp.concatenate([jnp.zeros(8), phi(0, q0), psi])
    H = 12

    def robot(q, target, grip):  # a position servo that covers 40% of the error per step
        q = q + 0.4 * (target - q)
        return q, q

    g = unroll.generate(p, norm, jax.random.key(0), s0, q0, H, phi, how="mean", robot_fn=robot, robot_state=q0)
    # the states' deltas are the increments of the commanded targets, not the measured motion
    increments = np.diff(np.concatenate([np.asarray(q0)[None], np.asarray(g.targets)]), axis=0)
    np.testing.assert_allclose(np.asarray(g.states[1:, :7]), increments, rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(g.states[1:, :7]), np.asarray(g.q[1:] - g.q[:-1]), atol=1e-4)
    # the policy on the same robot
    pol = policy.make_policy(CFG, how="mean", targets="integrate")
    params = policy.policy_params(p, norm)
    obs = lambda t, q: {"qpos": q, "phi": phi(t, q), "ee_pos": jnp.zeros(3), "psi": psi}  # noqa: E731
    carry, q = pol.init(params, obs(0, q0), jax.random.key(0)), q0
    apply = jax.jit(pol.apply)
    for t in range(H):
        action, carry = apply(params, obs(t, q), carry, jax.random.key(0))
        np.testing.assert_allclose(np.asarray(g.targets[t]), np.asarray(action[:7]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(g.gripper[t]), np.asarray(action[7:]), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(g.states[t + 1, :7]), np.asarray(carry.delta), rtol=1e-5, atol=1e-6)
        q, _ = robot(q, action[:7], action[7:])
        np.testing.assert_allclose(np.asarray(g.q[t + 1]), np.asarray(q), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("layers", [3])
def test_wavefront_gradient_equals_autodiff_of_layered_scan(x64, layers):
    cfg = model.ModelConfig(n_layers=layers, hidden=5, n_components=2)
    p = model.init(jax.random.key(2), cfg, jnp.float64)
    s = jax.random.normal(jax.random.key(3), (3, 9, cfg.state_dim), jnp.float64)  # batched [B, T, S]
    r = jax.random.normal(jax.random.key(4), (3, 9, layers * 5), jnp.float64)

    def loss(params, wavefront):
        un = unroll.train_unroll(params, s, jax.random.key(0), unroll.UnrollConfig(v=0, wavefront=wavefront))
        return jnp.sum(jnp.sin(un.features) * r)

    l1, g1 = jax.value_and_grad(loss)(p, True)
    l0, g0 = jax.value_and_grad(loss)(p, False)
    np.testing.assert_allclose(float(l1), float(l0), rtol=1e-12)
    assert_trees_close(g1, g0, rtol=1e-9, atol=1e-12)
    # and the batched unroll equals per-sequence unrolls
    one = unroll.train_unroll(p, s[1], jax.random.key(0), unroll.UnrollConfig(v=0))
    np.testing.assert_allclose(np.asarray(one.features), np.asarray(unroll.train_unroll(p, s, jax.random.key(0), unroll.UnrollConfig(v=0)).features[1]), rtol=1e-12)


@pytest.mark.parametrize("replay", [True, False])
def test_phi_from_feedback_moves_phi_by_the_jacobian_times_the_commanded_drift(replay):
    p = _params()
    s = _states()
    T, D, nq = s.shape[0], CFG.out_dim, CFG.n_dq
    jac = jax.random.normal(jax.random.key(7), (T, CFG.n_phi, nq))
    cfg = unroll.UnrollConfig(u=2, v=3, phi_input="fed", replay=replay)
    un = unroll.train_unroll(p, s, jax.random.key(5), cfg, phi_jacobian=jac)
    mask = unroll.schedule_mask(T, 2, 3)
    carry, pred, drift = model.init_carry(CFG), None, np.zeros(nq)
    step = jax.jit(model.step)
    for t in range(T):
        if mask[t]:
            x, drift = s[t], np.zeros(nq)
        else:  # the commanded targets' drift since the last ground-truth step, and phi moved by it
            drift = drift + np.asarray(pred[:nq] - s[t, :nq])
            phi = s[t, D:D + CFG.n_phi] + jac[t] @ drift
            x = jnp.concatenate([pred, phi, s[t, D + CFG.n_phi:]])
        np.testing.assert_allclose(np.asarray(un.inputs[t]), np.asarray(x), rtol=1e-5, atol=1e-5)
        carry, out = step(p, carry, x)
        np.testing.assert_allclose(np.asarray(un.features[t]), np.asarray(model.features(carry)), rtol=1e-4, atol=1e-5)
        pred = model.point_head(p, model.features(carry))
    # a zero Jacobian is the phi-from-data unroll; batched inputs take a batched Jacobian
    zero = unroll.train_unroll(p, s, jax.random.key(5), cfg, phi_jacobian=jnp.zeros_like(jac))
    data = unroll.train_unroll(p, s, jax.random.key(5), dataclasses.replace(cfg, phi_input="data"))
    np.testing.assert_allclose(np.asarray(zero.inputs), np.asarray(data.inputs), rtol=1e-6, atol=1e-6)
    ub = jax.vmap(lambda x, j: unroll.train_unroll(p, x, jax.random.key(5), cfg, phi_jacobian=j))(
        jnp.stack([s, s]), jnp.stack([jac, 0 * jac]))
    np.testing.assert_allclose(np.asarray(ub.inputs[0]), np.asarray(un.inputs), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ub.inputs[1]), np.asarray(data.inputs), rtol=1e-5, atol=1e-5)


def test_phi_from_feedback_needs_a_jacobian_and_a_control_model():
    s = _states()
    cfg = unroll.UnrollConfig(u=2, v=3, phi_input="fed")
    with pytest.raises(ValueError, match="phi_jacobian"):
        unroll.train_unroll(_params(), s, jax.random.key(0), cfg)
    with pytest.raises(ValueError, match="phi_jacobian"):
        unroll.train_unroll(_params(), s, jax.random.key(0), cfg, phi_jacobian=jnp.zeros((s.shape[0], 2, 7)))
    state_model = _params(dataclasses.replace(CFG, predict="state"))
    with pytest.raises(ValueError, match="predict"):
        unroll.train_unroll(state_model, s, jax.random.key(0), cfg, phi_jacobian=jnp.zeros((s.shape[0], 3, 7)))
    with pytest.raises(ValueError, match="phi_input"):
        unroll.UnrollConfig(phi_input="model")
