"""Training loop: overfitting, seed sweeps, checkpoints, data validation, policy adapter."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from armdn import checkpoint, model, policy, synthetic, train, unroll
from tests.helpers import assert_trees_close


def _data(n=6, t_max=24, seed=0):
    return train.data_from_demos(synthetic.make_demos(n, t_max, seed=seed))


def _config(n_steps=40, head="mdn", v=3, n_layers=3, model_config=None, **kw):
    mc = model.ModelConfig(n_layers=n_layers, hidden=16, n_components=3, head=head) if model_config is None else model_config
    return train.TrainConfig(model=mc,
                             unroll=unroll.UnrollConfig(u=3, v=v), batch_size=6, n_steps=n_steps, learning_rate=5e-3, **kw)


def test_states_from_arrays_layout():
    d = synthetic.make_demos(3, 10)
    s = train.states_from_arrays(d["qpos"], d["gripper"], d["phi"], d["psi"], d["lengths"])
    assert s.shape == (3, 10, 7 + 1 + 3 + 3)
    np.testing.assert_array_equal(s[:, 0, :7], 0.0)
    np.testing.assert_allclose(s[:, 5, :7], d["qpos"][:, 5] - d["qpos"][:, 4], rtol=1e-6)
    np.testing.assert_array_equal(s[:, :, 7], d["gripper"])
    np.testing.assert_array_equal(s[:, 4, 11:], d["psi"])


def test_normalizer_ignores_padding():
    states = np.zeros((2, 5, 14), np.float32)
    states[0, :3, 0] = [1.0, 2.0, 3.0]
    states[0, 3:, 0] = 1e6  # padding, must not count
    states[1, :2, 0] = [4.0, 5.0]
    norm = train.fit_normalizer(train.prepare_data(states, np.array([3, 2], np.int32)))
    np.testing.assert_allclose(float(norm.mean[0]), 3.0, rtol=1e-6)
    np.testing.assert_allclose(float(norm.std[0]), np.std([1, 2, 3, 4, 5.0]), rtol=1e-5)
    assert float(norm.std[5]) == 1.0  # constant entry: left unscaled


def test_an_entry_constant_over_the_valid_steps_normalises_to_exactly_zero():
    """0.1 summed 7 times and divided by 7 is not 0.1 in float32; the constant's own value is the mean."""
    states = np.random.default_rng(0).normal(size=(3, 4, 14)).astype(np.float32)
    states[:, :, 9] = np.float32(0.1)
    states[2, 3, 9] = 7.0  # padding (length 3), must not count
    data = train.prepare_data(states, np.array([2, 2, 3], np.int32))
    assert np.sum(np.full(7, 0.1, np.float32)) / np.float32(7) != np.float32(0.1)
    norm = train.fit_normalizer(data)
    x = np.asarray(model.normalize(norm, data.states))
    assert float(norm.mean[9]) == np.float32(0.1) and float(norm.std[9]) == 1.0
    assert np.all(x[:, :2, 9] == 0.0) and x[2, 2, 9] == 0.0
    assert float(norm.mean[0]) == pytest.approx(float(np.mean(np.concatenate([states[0, :2, 0], states[1, :2, 0],
                                                                              states[2, :3, 0]]))), rel=1e-5)


def test_padding_is_masked_in_loss():
    data = _data()
    cfg = _config()
    p = model.init(jax.random.key(0), cfg.model)
    x = data.states
    garbage = x.at[:, -1].set(1e3)  # the last row is padding for every demo shorter than T
    short = np.asarray(data.lengths) < x.shape[1]
    assert short.all()
    loss = jax.jit(train.batch_loss, static_argnums=4)
    l1 = loss(p, x, data.lengths, jax.random.key(1), cfg.unroll)
    l2 = loss(p, garbage, data.lengths, jax.random.key(1), cfg.unroll)
    np.testing.assert_allclose(float(l1), float(l2), rtol=1e-6)


@pytest.mark.parametrize("head", ["mdn", "mse"])
def test_overfits_tiny_dataset(head):
    data = _data(n=4, t_max=20)
    cfg = _config(n_steps=300, head=head)
    res = jax.jit(train.make_train(cfg))(jax.random.key(0), data)
    loss = np.asarray(res.metrics["loss"])
    assert np.all(np.isfinite(loss))
    first, last = loss[:5].mean(), loss[-20:].mean()
    if head == "mse":  # normalised squared error falls by a large factor
        assert last < first / 20, (first, last)
    else:  # NLL per 8-dim step falls by many nats (a likelihood ratio of e^10 and more)
        assert last < first - 10.0, (first, last)
    assert int(res.state.step) == 300


def test_seed_sweep_under_vmap_equals_separate_runs():
    data = _data()
    cfg = _config(n_steps=6, v=0, n_layers=2)
    train_fn = train.make_train(cfg)
    keys = jax.random.split(jax.random.key(3), 3)
    sweep = jax.jit(jax.vmap(train_fn, in_axes=(0, None)))(keys, data)
    single = jax.jit(train_fn)
    for i in range(3):
        one = single(keys[i], data)
        assert_trees_close(jax.tree.map(lambda a: a[i], sweep.metrics), one.metrics, rtol=2e-4, atol=1e-5)
        assert_trees_close(jax.tree.map(lambda a: a[i], sweep.state.params), one.state.params, rtol=2e-4, atol=1e-5)
    # different seeds give different runs
    assert not np.allclose(np.asarray(sweep.metrics["loss"][0]), np.asarray(sweep.metrics["loss"][1]))


def test_checkpoint_save_restore_resume(tmp_path):
    data = _data()
    key = jax.random.key(7)
    cfg = _config(n_steps=14, v=0, n_layers=1)
    full = jax.jit(train.make_train(cfg))(key, data)
    half_cfg = _config(n_steps=8, v=0, n_layers=1)
    half = jax.jit(train.make_train(half_cfg))(key, data)
    path = checkpoint.save_checkpoint(tmp_path / "ckpt", half.state, cfg)
    state, cfg2 = checkpoint.restore_checkpoint(path)
    assert cfg2 == cfg
    assert_trees_close(state, half.state, rtol=0, atol=0)
    assert int(state.step) == 8
    rest = train.resume(cfg2, state, data, key, 6)
    assert_trees_close(rest.state.params, full.state.params, rtol=1e-5, atol=1e-6)
    assert_trees_close(rest.state.opt_state, full.state.opt_state, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(rest.metrics["loss"]), np.asarray(full.metrics["loss"][8:]), rtol=1e-5)
    # the normaliser travels with the checkpoint
    assert_trees_close(state.norm, train.fit_normalizer(data, cfg.min_std), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="not an armdn checkpoint"):
        checkpoint.restore_checkpoint(tmp_path / "nothing")


def test_checkpoint_restores_on_other_devices(tmp_path):
    """A checkpoint written by a process whose state lived on its second device (of 2) restores
    in this one-device process (as one trained on a CPU restores on a GPU) to the same values."""
    import os
    import subprocess
    import sys

    script = f"""
import jax, numpy as np
from tests.armdn import test_train as tt
from armdn import checkpoint, train
cfg = tt._config(n_steps=3, v=0, n_layers=1)
state = jax.jit(train.make_train(cfg))(jax.random.key(3), tt._data()).state
state = jax.device_put(state, jax.devices()[1])
checkpoint.save_checkpoint({str(tmp_path / "ckpt")!r}, state, cfg)
np.save({str(tmp_path / "w_in.npy")!r}, np.asarray(state.params.w_in))
"""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    subprocess.run([sys.executable, "-c", script], env=env, cwd=root, check=True, timeout=600)
    state, _ = checkpoint.restore_checkpoint(tmp_path / "ckpt")
    assert state.params.w_in.devices() == {jax.devices()[0]}
    np.testing.assert_array_equal(np.asarray(state.params.w_in), np.load(tmp_path / "w_in.npy"))


def test_bad_data_raises_before_jit():
    d = synthetic.make_demos(3, 10)
    with pytest.raises(ValueError, match="lengths"):
        train.prepare_data(np.zeros((3, 10, 14), np.float32), np.array([2, 11, 3], np.int32))
    with pytest.raises(ValueError, match="lengths"):
        train.prepare_data(np.zeros((3, 10, 14), np.float32), np.array([1, 5, 3], np.int32))
    with pytest.raises(ValueError, match="lengths"):
        train.prepare_data(np.zeros((3, 10, 14), np.float32), np.array([2, 5], np.int32))
    bad = np.zeros((3, 10, 14), np.float32)
    bad[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match="states"):
        train.prepare_data(bad, np.array([4, 5, 6], np.int32))
    with pytest.raises(ValueError, match="states"):
        train.prepare_data(np.zeros((3, 10, 13), np.float32), np.array([4, 5, 6], np.int32), _config())
    with pytest.raises(ValueError, match="lengths"):
        train.prepare_data(np.zeros((3, 10, 14), np.float32), np.array([4.0, 5.0, 6.0]))
    d2 = dict(d)
    d2["phi"] = d["phi"][:, :5]
    with pytest.raises(ValueError, match="phi"):
        train.data_from_demos(d2)
    d3 = {k: v for k, v in d.items() if k != "psi"}
    with pytest.raises(ValueError, match="psi"):
        train.data_from_demos(d3)
    with pytest.raises(ValueError, match="data.states"):
        train.make_train(_config())(jax.random.key(0), train.prepare_data(np.zeros((3, 10, 13), np.float32), np.array([4, 5, 6], np.int32)))
    with pytest.raises(ValueError, match="batch_size"):
        train.TrainConfig(batch_size=0)


def test_states_from_arrays_commanded_and_ee_frame():
    d = synthetic.make_demos(3, 10)
    s = train.states_from_arrays(d["qpos"], d["gripper"], d["phi"], d["psi"], d["lengths"], action=d["action"],
                                 ee_pos=d["ee_pos"], delta="commanded", phi_frame="ee")
    assert s.shape == (3, 10, 14)
    a, q0 = d["action"], d["qpos"][:, 0]
    for t in range(10):  # delta q_t = c_{t-1} - c_{t-2}, c_{-1} = c_{-2} = q_0; gripper g_{t-1}, g_{-1} = 0
        c1 = a[:, t - 1, :7] if t >= 1 else q0
        c2 = a[:, t - 2, :7] if t >= 2 else q0
        np.testing.assert_allclose(s[:, t, :7], c1 - c2, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(s[:, t, 7], a[:, t - 1, 7] if t >= 1 else 0.0)
    np.testing.assert_allclose(s[:, :, 8:11], d["phi"] - d["ee_pos"], rtol=1e-6)
    # data_from_demos follows the model config's layout
    np.testing.assert_allclose(np.asarray(train.data_from_demos(d, model.ModelConfig()).states), s, rtol=1e-6)
    world = train.data_from_demos(d, model.ModelConfig(delta="measured", phi_frame="world")).states
    np.testing.assert_allclose(np.asarray(world), train.states_from_arrays(d["qpos"], d["gripper"], d["phi"], d["psi"], d["lengths"]))
    with pytest.raises(ValueError, match="action"):
        train.states_from_arrays(d["qpos"], d["gripper"], d["phi"], d["psi"], d["lengths"], delta="commanded")
    with pytest.raises(ValueError, match="ee_pos"):
        train.states_from_arrays(d["qpos"], d["gripper"], d["phi"], d["psi"], d["lengths"], phi_frame="ee")
    with pytest.raises(ValueError, match="delta"):
        model.ModelConfig(delta="velocity")
    with pytest.raises(ValueError, match="n_phi"):
        model.ModelConfig(n_phi=4)


def test_policy_adapter_commanded_layout():
    """Default layout: the state holds the last predicted increment and phi - ee_pos; targets integrate."""
    cfg = _config()
    assert cfg.model.delta == "commanded" and cfg.model.phi_frame == "ee"
    params = model.init(jax.random.key(0), cfg.model)
    norm = train.fit_normalizer(train.data_from_demos(synthetic.make_demos(6, 24), cfg.model))
    pp = policy.policy_params(params, norm)
    pol = policy.make_policy(cfg.model, how="mean")
    obs = {"qpos": jnp.arange(7.0) * 0.1, "qvel": jnp.zeros(7), "gripper": jnp.ones(1), "ee_pos": jnp.array([0.1, 0.2, 0.3]),
           "phi": jnp.array([0.2, -0.1, 0.3]), "psi": jnp.array([1.0, 0.0, 0.0])}
    one = jax.jit(lambda s, c: model.step(params, c, model.normalize(norm, s)))
    pred_of = lambda out: model.denormalize(norm, model.predict(params, out, how="mean"))
    carry = pol.init(pp, obs, jax.random.key(0))
    action, carry = pol.apply(pp, obs, carry, jax.random.key(1))
    s0 = jnp.concatenate([jnp.zeros(8), obs["phi"] - obs["ee_pos"], obs["psi"]])
    lstm, out = one(s0, model.init_carry(cfg.model))
    p0 = pred_of(out)
    np.testing.assert_allclose(np.asarray(action[:7]), np.asarray(obs["qpos"] + p0[:7]), rtol=1e-5, atol=1e-6)
    obs2 = dict(obs, qpos=obs["qpos"] + 0.05, ee_pos=obs["ee_pos"] + 0.01)  # the measured motion is not in the state
    action2, _ = pol.apply(pp, obs2, carry, jax.random.key(2))
    s1 = jnp.concatenate([p0[:7], jnp.clip(p0[7:8], 0, 1), obs2["phi"] - obs2["ee_pos"], obs["psi"]])
    p1 = pred_of(one(s1, lstm)[1])
    np.testing.assert_allclose(np.asarray(action2[:7]), np.asarray(action[:7] + p1[:7]), rtol=1e-5, atol=1e-5)


def test_policy_adapter_follows_model():
    cfg = _config(model_config=model.ModelConfig(hidden=16, n_components=3, delta="measured", phi_frame="world"))
    data = _data()
    params = model.init(jax.random.key(0), cfg.model)
    norm = train.fit_normalizer(data)
    pol = policy.make_policy(cfg.model, how="mean")
    pp = policy.policy_params(params, norm)
    obs = {"qpos": jnp.arange(7.0) * 0.1, "qvel": jnp.zeros(7), "gripper": jnp.ones(1), "ee_pos": jnp.zeros(3),
           "phi": jnp.array([0.2, -0.1, 0.3]), "psi": jnp.array([1.0, 0.0, 0.0])}
    init, apply = jax.jit(pol.init), jax.jit(pol.apply)
    carry = init(pp, obs, jax.random.key(0))
    action, carry2 = apply(pp, obs, carry, jax.random.key(1))
    assert action.shape == (8,) and action.dtype == jnp.float32
    # by hand: s_0 = (0, 0, phi, psi) through the model, target = qpos + mean delta
    s0 = jnp.concatenate([jnp.zeros(8), obs["phi"], obs["psi"]])
    pred = jax.jit(lambda s: model.denormalize(norm, model.predict(params, model.step(params, model.init_carry(cfg.model), model.normalize(norm, s))[1], how="mean")))(s0)
    np.testing.assert_allclose(np.asarray(action[:7]), np.asarray(obs["qpos"] + pred[:7]), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(action[7]), float(jnp.clip(pred[7], 0, 1)), atol=1e-6)
    # the next state uses the measured motion
    obs2 = dict(obs, qpos=obs["qpos"] + 0.05)
    action2, carry3 = apply(pp, obs2, carry2, jax.random.key(2))
    np.testing.assert_allclose(np.asarray(carry3.prev_qpos), np.asarray(obs2["qpos"]))
    # by hand, step 2: s_1 = (measured delta, last gripper command, phi, psi); the target
    # integrates the predicted delta onto the previous target (not onto the measured qpos)
    s1 = jnp.concatenate([obs2["qpos"] - obs["qpos"], jnp.clip(pred[7:8], 0, 1), obs["phi"], obs["psi"]])
    lstm1 = model.step(params, model.init_carry(cfg.model), model.normalize(norm, s0))[0]
    pred1 = model.denormalize(norm, model.predict(params, model.step(params, lstm1, model.normalize(norm, s1))[1], how="mean"))
    np.testing.assert_allclose(np.asarray(action2[:7]), np.asarray(action[:7] + pred1[:7]), rtol=1e-5, atol=1e-5)
    measured = policy.make_policy(cfg.model, how="mean", targets="measured")
    action2m, _ = measured.apply(pp, obs2, carry2, jax.random.key(2))
    np.testing.assert_allclose(np.asarray(action2m[:7]), np.asarray(obs2["qpos"] + pred1[:7]), rtol=1e-5, atol=1e-5)
    # vmap over environments works (what envs.rollout does)
    batched = jax.tree.map(lambda a: jnp.stack([a, a]), obs)
    c = jax.vmap(pol.init, in_axes=(None, 0, 0))(pp, batched, jax.random.split(jax.random.key(0), 2))
    a, _ = jax.vmap(pol.apply, in_axes=(None, 0, 0, 0))(pp, batched, c, jax.random.split(jax.random.key(1), 2))
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(action), rtol=1e-5, atol=1e-6)


def test_lr_scale_equals_scaled_learning_rate_and_vmaps():
    """Adam's step is linear in the learning rate: lr_scale s == learning_rate * s; a vmapped
    sweep over (seed, lr_scale) equals the separate runs."""
    data = _data()
    base, doubled = _config(n_steps=5), _config(n_steps=5)
    doubled = dataclasses.replace(doubled, learning_rate=2 * base.learning_rate)
    key = jax.random.key(3)
    a = jax.jit(train.make_train(base))(key, data, 2.0)
    b = jax.jit(train.make_train(doubled))(key, data)
    assert_trees_close(a.state.params, b.state.params, rtol=1e-4, atol=1e-6)
    keys = jnp.stack([jax.random.key(3), jax.random.key(4)])
    swept = jax.jit(jax.vmap(train.make_train(base), in_axes=(0, None, 0)))(keys, data, jnp.array([2.0, 0.5]))
    c = jax.jit(train.make_train(base))(jax.random.key(4), data, 0.5)
    assert_trees_close(jax.tree.map(lambda x: x[0], swept.state.params), a.state.params, rtol=1e-4, atol=1e-6)
    assert_trees_close(jax.tree.map(lambda x: x[1], swept.state.params), c.state.params, rtol=1e-4, atol=1e-6)


def test_old_checkpoint_configs_keep_their_state_layout():
    d = train.config_to_dict(_config())
    del d["model"]["delta"], d["model"]["phi_frame"]
    cfg = train.config_from_dict(d)
    assert (cfg.model.delta, cfg.model.phi_frame) == ("measured", "world")
    assert train.config_from_dict(train.config_to_dict(_config())) == _config()


def test_beta_nll_weights_each_pair_by_the_predicted_variance():
    """beta-NLL: loss = sum_t w_t NLL_t sg(sum_i alpha_i sigma_i^2)^beta; beta = 0 is the plain NLL;
    for one isotropic component and beta = 1 the gradient on the mean is the squared error's."""
    from armdn import mdn

    cfg = _config(v=0)
    data = _data()
    params = model.init(jax.random.key(0), cfg.model)
    x = model.normalize(train.fit_normalizer(data), data.states)
    key = jax.random.key(1)
    un = unroll.train_unroll(params, x, key, cfg.unroll)
    out = model.head(params, un.features[..., :-1, :])
    nll = -mdn.log_prob(out, x[..., 1:, :8])
    alpha = np.asarray(jax.nn.softmax(out.logits, axis=-1))
    var = np.sum(alpha * np.exp(2 * np.asarray(out.log_scales)), axis=-1)
    np.testing.assert_allclose(np.asarray(mdn.mean_variance(out)), var, rtol=1e-5)
    w = (np.arange(1, x.shape[1]) < np.asarray(data.lengths)[:, None])
    for beta in (0.0, 0.5, 1.0):
        tot, cnt = train.sequence_loss(params, x, data.lengths, key, cfg.unroll, beta)
        np.testing.assert_allclose(float(tot), float(np.sum(w * np.asarray(nll) * var ** beta)), rtol=1e-4)
    mix = mdn.Mixture(jnp.zeros((1,)), jnp.array([[0.3, -0.2]]), jnp.log(jnp.array([0.05])))
    target = jnp.array([0.1, 0.4])
    g = jax.grad(lambda mu: -mdn.log_prob(mix._replace(means=mu), target) * jax.lax.stop_gradient(mdn.mean_variance(mix)))(mix.means)
    np.testing.assert_allclose(np.asarray(g[0]), np.asarray(mix.means[0] - target), rtol=1e-5)
    with pytest.raises(ValueError, match="nll_beta"):
        train.TrainConfig(nll_beta=2.0)


def test_unit_features_after_phi_points_keep_a_std_floor():
    # phi = one xyz point + (cos, sin) of a yaw that barely varies: its std must not magnify
    rng = np.random.default_rng(0)
    N, Tn = 4, 12
    mc = model.ModelConfig(n_phi=5, n_phi_points=1, n_psi=2, hidden=4, n_components=2)
    states = rng.normal(size=(N, Tn, mc.state_dim)).astype(np.float32)
    yaw = 1e-3 * rng.normal(size=(N, Tn))
    start = mc.n_dq + mc.n_gripper
    states[..., start + 3] = np.cos(yaw)
    states[..., start + 4] = np.sin(yaw)
    states[..., -2:] = [0.0, 1.0]  # a constant one-hot psi
    data = train.prepare_data(states, np.full((N,), Tn, np.int32))
    cfg = train.TrainConfig(model=mc)
    norm = train.init_state(jax.random.key(0), data, cfg).norm
    std = np.asarray(norm.std)
    raw = states.reshape(-1, mc.state_dim).std(axis=0)
    assert std[start + 4] == pytest.approx(cfg.min_std_unit) and raw[start + 4] < 1e-2
    np.testing.assert_allclose(std[:start + 3], raw[:start + 3], rtol=1e-4)  # deltas, gripper and the point
    np.testing.assert_allclose(std[-2:], 1.0)
    np.testing.assert_allclose(train.std_floor(cfg)[start:start + 5], [1e-3, 1e-3, 1e-3, 0.1, 0.1])


def test_hold_at_end_holds_every_demonstration_at_rest_to_the_longest_plus_n():
    full = _data(n=3, t_max=12)
    data = train.TrainData(full.states, jnp.asarray([9, 12, 7], full.lengths.dtype))  # of different lengths
    lengths = np.asarray(data.lengths)
    held = train.hold_at_end(data, 5, n_dq=7)
    x, y = np.asarray(data.states), np.asarray(held.states)
    horizon = lengths.max() + 5
    assert y.shape == (3, 17, x.shape[-1]) and np.asarray(held.lengths).tolist() == [horizon] * 3
    for n, L in enumerate(lengths):
        np.testing.assert_array_equal(y[n, :L], x[n, :L])                      # the demonstration as it was
        rest = np.concatenate([np.zeros(7, x.dtype), x[n, L - 1, 7:]])          # no motion, the last gripper / phi / psi
        np.testing.assert_array_equal(y[n, L:horizon], np.broadcast_to(rest, (horizon - L, x.shape[-1])))
    assert train.hold_at_end(data, 0, 7) is data
    # the config's hold_steps: training on the held sequences, the normaliser fitted on the demonstrations
    data = full
    held = train.hold_at_end(data, 5, n_dq=7)
    res = jax.jit(train.make_train(_config(n_steps=3, hold_steps=5)))(jax.random.key(0), data)
    plain = _config(n_steps=3)
    k_init, k_loop = train.split_key(jax.random.key(0))
    direct = jax.jit(train.make_train_steps(plain, 3))(train.init_state(k_init, data, plain), held, k_loop)
    np.testing.assert_allclose(np.asarray(res.metrics["loss"]), np.asarray(direct.metrics["loss"]), rtol=1e-5)
    with pytest.raises(ValueError, match="hold_steps"):
        _config(hold_steps=-1)


def test_hold_to_horizon_is_hold_at_end_cut_at_the_horizon():
    full = _data(n=3, t_max=12)
    data = train.TrainData(full.states, jnp.asarray([9, 11, 7], full.lengths.dtype))  # longest 11 < T = 12
    for horizon in (11, 14, 20):  # cut, padded, padded past hold_at_end's array
        got = train.hold_to_horizon(data, horizon, 7)
        want = train.hold_at_end(data, horizon - 11, 7) if horizon > 11 else data
        assert got.states.shape == (3, horizon, full.states.shape[-1]) and np.asarray(got.lengths).tolist() == [horizon] * 3
        rows = min(horizon, want.states.shape[1])
        np.testing.assert_array_equal(np.asarray(got.states)[:, :rows], np.asarray(want.states)[:, :rows])
        np.testing.assert_array_equal(np.asarray(got.states)[:, rows:], np.asarray(got.states)[:, rows - 1:rows].repeat(
            horizon - rows, axis=1))
    # the config's hold_to trains as the equal hold_steps does (the normaliser fitted on the demonstrations)
    a = jax.jit(train.make_train(_config(n_steps=3, hold_steps=5)))(jax.random.key(0), data)
    b = jax.jit(train.make_train(_config(n_steps=3, hold_to=16)))(jax.random.key(0), data)
    np.testing.assert_allclose(np.asarray(a.metrics["loss"]), np.asarray(b.metrics["loss"]), rtol=1e-5)
    with pytest.raises(ValueError, match="two ways"):
        _config(hold_steps=2, hold_to=16)


def test_cosine_schedule_scales_adam_steps_by_the_closed_form():
    """With a constant gradient Adam's bias-corrected step is lr_k exactly: lr_k = lr (1 + cos(pi k / n)) / 2."""
    n = 10
    cfg = _config(n_steps=n, lr_schedule="cosine")
    opt = train.make_optimizer(cfg)
    params = {"w": jnp.zeros(3)}
    state = opt.init(params)
    grads = {"w": jnp.full(3, 0.1)}
    steps = []
    for _ in range(n):
        upd, state = opt.update(grads, state, params)
        steps.append(float(-upd["w"][0]))
    k = np.arange(n)
    np.testing.assert_allclose(steps, cfg.learning_rate * (1 + np.cos(np.pi * k / n)) / 2, rtol=1e-4, atol=1e-9)
    upd, _ = train.make_optimizer(_config(n_steps=n)).update(grads, train.make_optimizer(_config(n_steps=n)).init(params), params)
    np.testing.assert_allclose(float(-upd["w"][0]), cfg.learning_rate, rtol=1e-4)  # constant: lr at every step
    with pytest.raises(ValueError, match="lr_schedule"):
        _config(lr_schedule="linear")


def test_weight_decay_shrinks_only_the_weight_matrices_by_the_closed_form():
    """AdamW's decoupled decay: with Adam's step known (a constant gradient gives lr_k sign(g) at
    every step), the update is -lr_k (sign(g) + wd W) for matrices and -lr_k sign(g) for biases;
    weight_decay = 0 is plain Adam, update for update."""
    wd = 0.3
    params = {"W": jnp.full((2, 3), 2.0), "b": jnp.full(3, 2.0)}
    grads = {"W": jnp.full((2, 3), 0.1), "b": jnp.full(3, 0.1)}
    for schedule in ("constant", "cosine"):
        cfg = _config(n_steps=4, lr_schedule=schedule, weight_decay=wd)
        opt = train.make_optimizer(cfg)
        state, p = opt.init(params), params
        for k in range(4):
            lr_k = cfg.learning_rate * (1.0 if schedule == "constant" else (1 + np.cos(np.pi * k / 4)) / 2)
            upd, state = opt.update(grads, state, p)
            np.testing.assert_allclose(np.asarray(upd["W"]), -lr_k * (1.0 + wd * np.asarray(p["W"])), rtol=1e-4)
            np.testing.assert_allclose(np.asarray(upd["b"]), np.full(3, -lr_k), rtol=1e-4)
            p = optax.apply_updates(p, upd)
    plain = train.make_optimizer(_config(n_steps=4))
    no_decay = train.make_optimizer(_config(n_steps=4, weight_decay=0.0))
    assert_trees_close(plain.update(grads, plain.init(params), params)[0],
                       no_decay.update(grads, no_decay.init(params), params)[0], rtol=0, atol=0)
    for bad in (-1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="weight_decay"):
            _config(weight_decay=bad)


def test_auto_conditioning_switched_off_under_vmap_is_teacher_forcing():
    """One vmapped program trains auto-conditioned and teacher-forced points; the latter equal v = 0 runs."""
    data = _data()
    ac = _config(n_steps=4, v=3)
    tf = dataclasses.replace(ac, unroll=dataclasses.replace(ac.unroll, v=0))
    keys = jnp.stack([jax.random.key(0), jax.random.key(0)])
    both = jax.jit(jax.vmap(train.make_train(ac), in_axes=(0, None, None, 0)))(keys, data, 1.0, jnp.array([True, False]))
    alone_ac = jax.jit(train.make_train(ac))(jax.random.key(0), data)
    alone_tf = jax.jit(train.make_train(tf))(jax.random.key(0), data)
    assert_trees_close(jax.tree.map(lambda x: x[0], both.state.params), alone_ac.state.params, rtol=1e-4, atol=1e-6)
    assert_trees_close(jax.tree.map(lambda x: x[1], both.state.params), alone_tf.state.params, rtol=1e-4, atol=1e-6)
    assert not np.allclose(np.asarray(both.metrics["loss"][0]), np.asarray(both.metrics["loss"][1]))


def test_phi_from_feedback_trains_on_the_data_jacobian():
    """phi_input='fed': the Jacobian is validated before jit, held at rest with the states, put in
    normalised units, and a zero Jacobian trains exactly as phi taken from the data."""
    base = _data(n=4, t_max=12)
    mc = model.ModelConfig(n_layers=2, hidden=8, n_components=3)
    fed = train.TrainConfig(model=mc, unroll=unroll.UnrollConfig(u=2, v=3, phi_input="fed"), batch_size=4,
                            n_steps=3, learning_rate=5e-3, hold_steps=2)
    N, T, _ = base.states.shape
    jac = np.asarray(jax.random.normal(jax.random.key(1), (N, T, mc.n_phi, mc.n_dq)), np.float32)
    with pytest.raises(ValueError, match="phi_jacobian"):
        train.prepare_data(base.states, base.lengths, fed)
    with pytest.raises(ValueError, match="phi_jacobian"):
        train.prepare_data(base.states, base.lengths, fed, phi_jacobian=jac[:, :, :2])
    with pytest.raises(ValueError, match="phi_jacobian"):
        train.prepare_data(base.states, base.lengths, fed, phi_jacobian=np.where(jac > 1, np.nan, jac))
    with pytest.raises(ValueError, match="phi_jacobian"):
        jax.jit(train.make_train(fed))(jax.random.key(0), base)
    with pytest.raises(ValueError, match="predict"):
        dataclasses.replace(fed, model=dataclasses.replace(mc, predict="state"))
    # held at rest: the last valid step's Jacobian
    short = train.prepare_data(base.states, np.array([12, 7, 9, 12], np.int32), fed, phi_jacobian=jac)
    held = train.hold_at_end(short, 2, mc.n_dq)
    y = np.asarray(held.phi_jacobian)
    for n, L in enumerate([12, 7, 9, 12]):
        np.testing.assert_array_equal(y[n, :L], jac[n, :L])
        np.testing.assert_array_equal(y[n, L:], np.broadcast_to(jac[n, L - 1], (14 - L,) + jac.shape[2:]))
    # normalised units: a change dc of the commands moves normalised phi by Jn (dc / std_dq)
    norm = train.init_state(jax.random.key(0), short, fed).norm
    dc = np.linspace(-1, 1, mc.n_dq).astype(np.float32)
    start = mc.n_dq + mc.n_gripper
    std = np.asarray(norm.std)
    want = (jac[0, 0] @ dc) / std[start:start + mc.n_phi]
    got = np.asarray(train.normalized_jacobian(norm, jnp.asarray(jac[0, 0]), mc)) @ (dc / std[:mc.n_dq])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    # a zero Jacobian trains as phi from the data; a nonzero one changes the fed inputs and the loss
    data_cfg = dataclasses.replace(fed, unroll=unroll.UnrollConfig(u=2, v=3))
    zero = train.prepare_data(base.states, base.lengths, fed, phi_jacobian=np.zeros_like(jac))
    run = lambda cfg, d: np.asarray(jax.jit(train.make_train(cfg))(jax.random.key(0), d).metrics["loss"])
    np.testing.assert_allclose(run(fed, zero), run(data_cfg, base), rtol=1e-6)
    moved = run(fed, train.prepare_data(base.states, base.lengths, fed, phi_jacobian=jac))
    assert np.all(np.isfinite(moved)) and not np.allclose(moved, run(data_cfg, base))


def test_make_train_is_one_function_per_config():
    """Equal configs give the same function (so a jitted sweep of it compiles once); others do not."""
    base = _config(n_steps=5)
    assert train.make_train(base) is train.make_train(dataclasses.replace(base))
    assert train.make_train(base) is not train.make_train(dataclasses.replace(base, n_steps=6))
