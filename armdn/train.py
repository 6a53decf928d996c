"""Training: masked NLL / MSE, optax with gradient clipping, the whole loop in `lax.scan`.

    data = prepare_data(states, lengths)                  # validated, before any jit
    train = make_train(config)                            # train(key, data) -> TrainResult
    result = jax.jit(train)(key, data)
    sweep = jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, data)   # a seed sweep

A demonstration of length T_i gives the pairs (s_t, s_{t+1}) for t = 0 .. T_i - 2; padded steps
are masked out of the loss. The loss of a minibatch is the mean over its valid pairs of
e_MDN = -log p(s*_{t+1}[:D] | x_0..x_t) (Zhang et al. 2019, Sec. III-A) or of the squared
error (MSE head), with x_t the auto-conditioned inputs (`armdn.unroll.train_unroll`).

Minibatch indices of step k are drawn from `fold_in(loop_key, k)`, so a run resumed from a
checkpoint at step k reproduces the uninterrupted run exactly.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from armdn import mdn, model
from armdn.unroll import UnrollConfig, train_unroll
from lfd_common.masks import valid_mask
from lfd_common.validate import check_array, check_int, check_keys


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static training configuration (model, schedule, optimiser, loop)."""

    model: model.ModelConfig = dataclasses.field(default_factory=model.ModelConfig, metadata={"help": "model"})
    unroll: UnrollConfig = dataclasses.field(default_factory=UnrollConfig, metadata={"help": "training schedule"})
    batch_size: int = dataclasses.field(default=32, metadata={"help": "sequences per minibatch (drawn with replacement)"})
    n_steps: int = dataclasses.field(default=2000, metadata={"help": "optimiser steps"})
    learning_rate: float = dataclasses.field(default=1e-3, metadata={"help": "Adam learning rate"})
    lr_schedule: str = dataclasses.field(default="constant", metadata={
        "help": "learning rate over the run: constant, or cosine (decayed from learning_rate to 0 at n_steps)",
        "choices": ("constant", "cosine")})
    clip_norm: float = dataclasses.field(default=1.0, metadata={"help": "global gradient-norm clip"})
    weight_decay: float = dataclasses.field(default=0.0, metadata={
        "help": "decoupled weight decay (AdamW) on the weight matrices, not the biases: each step also subtracts "
                "lr_k * weight_decay * W; 0 is plain Adam"})
    min_std: float = dataclasses.field(default=1e-3, metadata={"help": "floor on normalisation std"})
    min_std_unit: float = dataclasses.field(default=0.1, metadata={
        "help": "floor on the normalisation std of phi's entries after its points (unit-scale features such as "
                "cos / sin of a block's yaw): one that barely varies in the demonstrations (a preset block's yaw) "
                "is not magnified into large inputs by the small rotations of a closed loop"})
    nll_beta: float = dataclasses.field(default=0.0, metadata={
        "help": "beta-NLL (MDN heads): weight each pair's NLL by stop_gradient(sum_i alpha_i sigma_i^2)^beta; "
                "0 is the plain NLL e_MDN, 1 gives the mean the gradient of the squared error"})
    hold_steps: int = dataclasses.field(default=0, metadata={
        "help": "training sequences go on to the longest demonstration's length + hold_steps, each with its final "
                "state held still (`hold_at_end`), so the model learns to stay at rest once the task is done"})
    hold_to: int = dataclasses.field(default=0, metadata={
        "help": "if > 0, training sequences go on to this many steps instead (at least the longest demonstration), "
                "each held still (`hold_to_horizon`): the same training as hold_steps = hold_to - the longest "
                "length, with data of one shape whatever the demonstrations' lengths"})

    def __post_init__(self):
        if self.unroll.phi_input == "fed" and self.model.predict != "control":
            raise ValueError("TrainConfig: unroll.phi_input='fed' needs model.predict='control' (phi is then measured, "
                             "not predicted)")
        check_int("TrainConfig.batch_size", self.batch_size, low=1)
        check_int("TrainConfig.hold_steps", self.hold_steps, low=0)
        check_int("TrainConfig.hold_to", self.hold_to, low=0)
        if self.hold_steps and self.hold_to:
            raise ValueError(f"TrainConfig: hold_steps ({self.hold_steps}) and hold_to ({self.hold_to}) are two ways "
                             "to set one horizon: set one of them")
        check_int("TrainConfig.n_steps", self.n_steps, low=0)
        if not 0.0 <= self.nll_beta <= 1.0:
            raise ValueError(f"TrainConfig.nll_beta: expected in [0, 1], got {self.nll_beta!r}")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"TrainConfig.lr_schedule: expected 'constant' or 'cosine', got {self.lr_schedule!r}")
        for name in ("learning_rate", "clip_norm", "min_std", "min_std_unit"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name}: expected > 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.weight_decay < float("inf"):
            raise ValueError(f"TrainConfig.weight_decay: expected a finite value >= 0, got {self.weight_decay!r}")


class TrainData(NamedTuple):
    """Padded training sequences (N demos, T_max steps, S state dim).

    Fields:
      states: [N, T, S] unnormalised states s_t = (delta q_t, gripper, phi_t, psi).
      lengths: [N] int32 number of valid steps of each demo (>= 2).
      phi_jacobian: [N, T, n_phi, n_dq] d phi_t / d c, phi's response to a change of the
        commanded joint targets at the demonstration's state (unnormalised), or None; needed by
        auto-conditioning with `UnrollConfig.phi_input="fed"`.
    """

    states: jax.Array
    lengths: jax.Array
    phi_jacobian: jax.Array | None = None


class TrainState(NamedTuple):
    """Everything a checkpoint holds besides the config.

    Fields:
      params: model parameters (`armdn.model.Params`).
      opt_state: the optax state.
      step: [] int32 optimiser steps taken.
      norm: `Normalizer` fitted on the training set (mean, std [S]).
    """

    params: model.Params
    opt_state: Any
    step: jax.Array
    norm: model.Normalizer


class TrainResult(NamedTuple):
    """Result of `train`.

    Fields:
      state: the final TrainState.
      metrics: dict of [n_steps] arrays: "loss" (masked mean loss of the minibatch, before the
        update), "grad_norm" (global gradient norm before clipping).
    """

    state: TrainState
    metrics: dict[str, jax.Array]


def states_from_arrays(qpos, gripper, phi, psi, lengths, *, action=None, ee_pos=None,
                       delta: str = "measured", phi_frame: str = "world", phi_points: int | None = None) -> np.ndarray:
    """States [N, T, S] from demo arrays (contract layout; `armdn.model` defines the layouts).

    qpos [N, T, J], gripper command [N, T] or [N, T, G], phi [N, T, n_phi], psi [N, n_psi]
    (broadcast over time), lengths [N]. `delta="measured"`: delta q_t = qpos_t - qpos_{t-1} (0
    at t = 0) and gripper g_t. `delta="commanded"` (needs `action` [N, T, J + G], the joint
    targets and gripper command sent at each step): delta q_t = c_{t-1} - c_{t-2} with
    c_{-1} = c_{-2} = qpos_0, and gripper g_{t-1} with g_{-1} = 0. `phi_frame="ee"` (needs
    `ee_pos` [N, T, 3]) makes phi's first `phi_points` xyz triples (None: all) relative to the end
    effector. Padding (t >=
    length) repeats the last valid row, so its delta is 0 beyond the first padded step."""
    dims: dict[str, int] = {}
    check_array("qpos", qpos, ("N", "T", "J"), dims=dims)
    gripper = np.asarray(gripper)
    if gripper.ndim == 2:
        gripper = gripper[..., None]
    check_array("gripper", gripper, ("N", "T", "G"), dims=dims)
    check_array("phi", phi, ("N", "T", None), dims=dims)
    check_array("psi", psi, ("N", None), dims=dims)
    check_array("lengths", lengths, ("N",), dtype="int", dims=dims, min_value=1, max_value=dims["T"])
    qpos, phi = np.asarray(qpos), np.asarray(phi, np.asarray(qpos).dtype)
    if delta == "measured":
        dq = np.concatenate([np.zeros_like(qpos[:, :1]), np.diff(qpos, axis=1)], axis=1)
        grip = gripper.astype(qpos.dtype)
    elif delta == "commanded":
        if action is None:
            raise ValueError("action: delta='commanded' needs the demonstrations' actions [N, T, J + G]")
        dims["A"] = dims["J"] + dims["G"]
        check_array("action", action, ("N", "T", "A"), dims=dims)
        action = np.asarray(action, qpos.dtype)
        c = np.concatenate([qpos[:, :1], qpos[:, :1], action[:, :-1, :dims["J"]]], axis=1)  # c_{t-2}, t = 0..T
        dq = c[:, 1:] - c[:, :-1]
        grip = np.concatenate([np.zeros_like(action[:, :1, dims["J"]:]), action[:, :-1, dims["J"]:]], axis=1)
    else:
        raise ValueError(f"delta: expected 'commanded' or 'measured', got {delta!r}")
    if phi_frame == "ee":
        if ee_pos is None:
            raise ValueError("ee_pos: phi_frame='ee' needs the end-effector positions [N, T, 3]")
        check_array("ee_pos", ee_pos, ("N", "T", 3), dims=dims)
        if phi_points is None and phi.shape[-1] % 3 or phi_points is not None and 3 * phi_points > phi.shape[-1]:
            raise ValueError(f"phi: phi_frame='ee' needs {'xyz triples' if phi_points is None else phi_points} "
                             f"xyz points, got {phi.shape[-1]} entries")
        phi = model.task_input(phi, np.asarray(ee_pos, qpos.dtype), "ee", phi_points)
    elif phi_frame != "world":
        raise ValueError(f"phi_frame: expected 'ee' or 'world', got {phi_frame!r}")
    psi = np.broadcast_to(np.asarray(psi)[:, None, :], qpos.shape[:2] + (np.shape(psi)[-1],))
    return np.concatenate([dq, grip, phi, psi.astype(qpos.dtype)], axis=-1)


def data_from_demos(demos, model_config: model.ModelConfig | None = None, dtype=np.float32,
                    phi_jacobian=None) -> TrainData:
    """TrainData from an object with the contract's demo fields (`envs.data.Demos`, a dict or
    an npz): qpos, gripper, phi, psi, lengths, and action / ee_pos where the state layout of
    `model_config` (default `ModelConfig()`: commanded deltas, phi relative to the end effector) needs them;
    `phi_jacobian` [N, T, n_phi, n_dq] (optional) as `TrainData` holds it."""
    mc = model.ModelConfig() if model_config is None else model_config
    get = (lambda k: demos[k]) if hasattr(demos, "keys") else (lambda k: getattr(demos, k))
    needed = ("qpos", "gripper", "phi", "psi", "lengths") + (("action",) if mc.delta == "commanded" else ()) \
        + (("ee_pos",) if mc.phi_frame == "ee" else ())
    if hasattr(demos, "keys"):
        check_keys("demos", demos, needed)
    extra = {"action": np.asarray(get("action")) if "action" in needed else None,
             "ee_pos": np.asarray(get("ee_pos")) if "ee_pos" in needed else None}
    states = states_from_arrays(*(np.asarray(get(k)) for k in needed[:5]), **extra,
                                delta=mc.delta, phi_frame=mc.phi_frame, phi_points=mc.phi_points)
    jac = None if phi_jacobian is None else np.asarray(phi_jacobian, dtype)
    return prepare_data(states.astype(dtype), np.asarray(get("lengths")).astype(np.int32), phi_jacobian=jac)


def prepare_data(states, lengths, config: TrainConfig | None = None, phi_jacobian=None) -> TrainData:
    """Validate (before jit) and wrap training data; with `config`, check S against the model
    (and that a config feeding phi back, `UnrollConfig.phi_input="fed"`, has `phi_jacobian`).

    Raises:
      ValueError: wrong shapes or dtypes, non-finite states or Jacobians, lengths outside [2, T].
    """
    dims: dict[str, int] = {}
    if config is not None:
        dims["S"] = config.model.state_dim
        dims["P"], dims["J"] = config.model.n_phi, config.model.n_dq
        if config.unroll.phi_input == "fed" and config.unroll.v > 0 and phi_jacobian is None:
            raise ValueError("phi_jacobian: the config feeds phi back (unroll.phi_input='fed') and needs the "
                             "Jacobian of phi [N, T, n_phi, n_dq]")
    check_array("states", states, ("N", "T", "S"), dims=dims)
    check_array("lengths", lengths, ("N",), dtype="int", dims=dims, min_value=2, max_value=dims["T"])
    if dims["N"] < 1:
        raise ValueError("states: expected at least one demonstration, got N = 0")
    if phi_jacobian is not None:
        check_array("phi_jacobian", phi_jacobian, ("N", "T", "P", "J"), dims=dims)
        phi_jacobian = jnp.asarray(phi_jacobian)
    return TrainData(jnp.asarray(states), jnp.asarray(lengths, jnp.int32), phi_jacobian)


def hold_at_end(data: TrainData, n_steps: int, n_dq: int) -> TrainData:
    """Every demonstration held at rest to one horizon, the longest one's length + `n_steps`:
    rows length .. horizon - 1 are its last state s_{L-1} with delta q = 0 (entries :n_dq), as if
    the demonstrator had held still until the episode ends; every length becomes the horizon and
    T grows by n_steps (jittable)."""
    if n_steps == 0:
        return data
    N, T, S = data.states.shape
    last = data.states[jnp.arange(N), data.lengths - 1].at[:, :n_dq].set(0.0)  # [N, S]
    states = jnp.concatenate([data.states, jnp.zeros((N, n_steps, S), data.states.dtype)], axis=1)
    held = ~valid_mask(data.lengths, T + n_steps)[..., None]
    horizon = jnp.max(data.lengths) + n_steps
    jac = data.phi_jacobian
    if jac is not None:  # held at the last state's Jacobian
        last_jac = jac[jnp.arange(N), data.lengths - 1]
        jac = jnp.concatenate([jac, jnp.zeros((N, n_steps) + jac.shape[2:], jac.dtype)], axis=1)
        jac = jnp.where(held[..., None], last_jac[:, None], jac)
    return TrainData(jnp.where(held, last[:, None, :], states), jnp.full_like(data.lengths, horizon), jac)


def hold_to_horizon(data: TrainData, horizon: int, n_dq: int) -> TrainData:
    """Every demonstration held at rest to `horizon` steps (static, >= every length): rows
    length .. horizon - 1 are its last state with delta q = 0, as in `hold_at_end`; the arrays are
    cut or padded to `horizon` steps and every length becomes it (jittable). Equals the first
    `horizon` rows of `hold_at_end(data, horizon - max(lengths))`."""
    N, T, S = data.states.shape
    pad = lambda x: jnp.concatenate([x, jnp.zeros((N, max(horizon - T, 0)) + x.shape[2:], x.dtype)], axis=1)[:, :horizon]
    held = ~valid_mask(data.lengths, horizon)[..., None]
    last = data.states[jnp.arange(N), data.lengths - 1].at[:, :n_dq].set(0.0)
    jac = data.phi_jacobian
    if jac is not None:
        jac = jnp.where(held[..., None], jac[jnp.arange(N), data.lengths - 1][:, None], pad(jac))
    return TrainData(jnp.where(held, last[:, None, :], pad(data.states)), jnp.full_like(data.lengths, horizon), jac)


def fit_normalizer(data: TrainData, min_std: float | jax.Array = 1e-3) -> model.Normalizer:
    """Mean and std of each state entry over the valid steps; std floored at `min_std` (a
    scalar, or [S] per entry), and set to 1 where an entry is (nearly) constant, so one-hot task
    descriptions stay as they are. An entry equal at every valid step gets that value as its mean,
    so that it normalises to exactly 0 (the rounding of a mean's sum would leave noise that Adam,
    which divides by the gradient's size, turns into steps of the learning rate's size)."""
    w = valid_mask(data.lengths, data.states.shape[1]).astype(data.states.dtype)[..., None]
    n = jnp.sum(w)
    first = data.states[0, 0]  # a valid step: lengths >= 2
    constant = jnp.all((w == 0) | (data.states == first), axis=(0, 1))
    mean = jnp.where(constant, first, jnp.sum(w * data.states, axis=(0, 1)) / n)
    var = jnp.sum(w * (data.states - mean) ** 2, axis=(0, 1)) / n
    std = jnp.sqrt(var)
    min_std = jnp.asarray(min_std, std.dtype)
    std = jnp.where(std < min_std * 1e-3, 1.0, jnp.maximum(std, min_std))
    return model.Normalizer(mean, std)


def std_floor(config: TrainConfig) -> np.ndarray:
    """[S] floor of each state entry's normalisation std: `min_std`, and `min_std_unit` on
    phi's entries after its xyz points."""
    m = config.model
    floor = np.full((m.state_dim,), config.min_std, np.float64)
    start = m.n_dq + m.n_gripper
    floor[start + 3 * m.phi_points:start + m.n_phi] = max(config.min_std, config.min_std_unit)
    return floor


def sequence_loss(params: model.Params, states: jax.Array, lengths: jax.Array, key: jax.Array, config: UnrollConfig,
                  nll_beta: float = 0.0, self_fed: jax.Array | bool = True, phi_jacobian: jax.Array | None = None):
    """(sum of per-pair losses, number of valid pairs) over normalised sequences [.., T, S]
    with lengths [..]: pairs (x_t -> s*_{t+1}) for t + 1 < length.

    `nll_beta` > 0 (MDN head) weights each pair's NLL by sg(sum_i alpha_i sigma_i^2)^beta
    (beta-NLL, Seitzer et al. 2022): plain NLL lets the model down-weight hard transitions (those
    right after a goal change) by predicting a large sigma there; beta = 1 gives each mean the
    squared-error gradient, weighted by its responsibility. `self_fed` and `phi_jacobian`
    (normalised units): as `train_unroll` takes them."""
    D = params.config.out_dim
    un = train_unroll(params, states, key, config, self_fed, phi_jacobian)
    out = model.head(params, un.features[..., :-1, :])
    per = model.step_loss(params, out, states[..., 1:, :D])  # [.., T-1]
    if nll_beta and params.config.head == "mdn":
        per = per * jax.lax.stop_gradient(mdn.mean_variance(out) ** nll_beta)
    w = (jnp.arange(1, states.shape[-2]) < lengths[..., None]).astype(per.dtype)
    return jnp.sum(per * w), jnp.sum(w)


def batch_loss(params: model.Params, states: jax.Array, lengths: jax.Array, key: jax.Array, config: UnrollConfig,
               nll_beta: float = 0.0, self_fed: jax.Array | bool = True,
               phi_jacobian: jax.Array | None = None) -> jax.Array:
    """Mean loss over the valid pairs of a normalised batch [B, T, S] (one batched unroll)."""
    tot, cnt = sequence_loss(params, states, lengths, key, config, nll_beta, self_fed, phi_jacobian)
    return tot / jnp.maximum(cnt, 1.0)


def _is_weight_matrix(params):
    return jax.tree.map(lambda p: p.ndim >= 2, params)


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """clip_by_global_norm(clip_norm) then Adam at learning_rate, constant or on the cosine
    schedule lr_k = learning_rate * (1 + cos(pi k / n_steps)) / 2; with weight_decay > 0, AdamW:
    the step also subtracts lr_k * weight_decay * W from every weight matrix (biases undecayed)."""
    lr = config.learning_rate if config.lr_schedule == "constant" else optax.cosine_decay_schedule(
        config.learning_rate, max(config.n_steps, 1))
    adam = optax.adam(lr) if config.weight_decay == 0 else optax.adamw(
        lr, weight_decay=config.weight_decay, mask=_is_weight_matrix)
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), adam)


def init_state(key: jax.Array, data: TrainData, config: TrainConfig) -> TrainState:
    """Fresh parameters, optimiser state, step 0 and the normaliser fitted on `data`."""
    params = model.init(key, config.model, data.states.dtype)
    return TrainState(params, make_optimizer(config).init(params), jnp.zeros((), jnp.int32),
                      fit_normalizer(data, std_floor(config)))


def _global_norm(tree) -> jax.Array:
    """sqrt(sum of squares) over all leaves (what clip_by_global_norm clips)."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree_util.tree_leaves(tree)))


def normalized_jacobian(norm: model.Normalizer, phi_jacobian: jax.Array, m: model.ModelConfig) -> jax.Array:
    """d phi_n / d delta-q_n = diag(1 / std_phi) (d phi / d c) diag(std_dq): the Jacobian in the
    units of the normalised states, so a drift of the normalised deltas maps to normalised phi."""
    start = m.n_dq + m.n_gripper
    std_phi, std_dq = norm.std[start:start + m.n_phi], norm.std[:m.n_dq]
    return phi_jacobian * std_dq / std_phi[:, None]


def make_train_step(config: TrainConfig):
    """train_step(state, batch_states [B, T, S] unnormalised, lengths [B], key, lr_scale=1,
    self_fed=True, phi_jacobian=None) -> (state, metrics). The update is multiplied by
    `lr_scale` (Adam's step is linear in the learning rate, so the step size is
    config.learning_rate * lr_scale) and `self_fed` switches auto-conditioning
    (`armdn.unroll.train_unroll`): traced arguments, so a sweep can vmap over learning rates and
    over auto-conditioning on and off. `phi_jacobian` [B, T, n_phi, n_dq] (unnormalised, as
    `TrainData` holds it) serves `UnrollConfig.phi_input="fed"`."""
    opt = make_optimizer(config)

    def train_step(state: TrainState, states: jax.Array, lengths: jax.Array, key: jax.Array, lr_scale=1.0,
                   self_fed=True, phi_jacobian=None):
        x = model.normalize(state.norm, states)
        jac = None if phi_jacobian is None else normalized_jacobian(state.norm, phi_jacobian, config.model)
        loss, grads = jax.value_and_grad(batch_loss)(state.params, x, lengths, key, config.unroll,
                                                       config.nll_beta, self_fed, jac)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        updates = jax.tree.map(lambda u: (u * lr_scale).astype(u.dtype), updates)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, "grad_norm": _global_norm(grads)}
        return TrainState(params, opt_state, state.step + 1, state.norm), metrics

    return train_step


def make_train_steps(config: TrainConfig, n_steps: int):
    """run(state, data, loop_key) -> TrainResult: `n_steps` steps in one `lax.scan`, from
    `state.step` on, on `data` held at rest to its longest length + `config.hold_steps` (`hold_at_end`)
    or to `config.hold_to` steps (`hold_to_horizon`); the normaliser of `init_state` is fit before;
    step k draws its minibatch and feedback noise from fold_in(loop_key, k)."""
    train_step = make_train_step(config)
    n_steps = check_int("n_steps", n_steps, low=0)

    def one(state: TrainState, data: TrainData, loop_key: jax.Array, lr_scale, self_fed):
        k = jax.random.fold_in(loop_key, state.step)
        k_idx, k_step = jax.random.split(k)
        idx = jax.random.randint(k_idx, (config.batch_size,), 0, data.states.shape[0])
        jac = None if data.phi_jacobian is None else data.phi_jacobian[idx]
        return train_step(state, data.states[idx], data.lengths[idx], k_step, lr_scale, self_fed, jac)

    def run(state: TrainState, data: TrainData, loop_key: jax.Array, lr_scale=1.0, self_fed=True) -> TrainResult:
        if config.hold_to:
            data = hold_to_horizon(data, config.hold_to, config.model.n_dq)
        else:
            data = hold_at_end(data, config.hold_steps, config.model.n_dq)
        state, metrics = jax.lax.scan(lambda s, _: one(s, data, loop_key, lr_scale, self_fed), state, None,
                                      length=n_steps)
        return TrainResult(state, metrics)

    return run


def split_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(init_key, loop_key) used by `train`; `resume` needs the same loop_key."""
    k_init, k_loop = jax.random.split(key)
    return k_init, k_loop


@functools.lru_cache(maxsize=32)
def make_train(config: TrainConfig):
    """train(key, data, lr_scale=1, self_fed=True) -> TrainResult: init and `config.n_steps`
    steps, all jittable, so `jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, data)` is a seed
    sweep, `in_axes=(0, None, 0)` sweeps seeds and learning rates (config.learning_rate *
    lr_scale) together, and `in_axes=(0, None, 0, 0)` also auto-conditioning on / off (v > 0):
    a self_fed=False point trains as `dataclasses.replace(config, unroll=v=0)` does. One function
    per config (cached), so that jitted sweeps of it compile once."""
    init, chunk = make_init(config), make_train_chunk(config, config.n_steps)

    def train(key: jax.Array, data: TrainData, lr_scale=1.0, self_fed=True) -> TrainResult:
        return chunk(init(key, data, lr_scale, self_fed), key, data, lr_scale, self_fed)

    return train


@functools.lru_cache(maxsize=32)
def make_init(config: TrainConfig):
    """init(key, data, lr_scale=1, self_fed=True) -> TrainState: the state `make_train(config)`
    starts from (the same arguments, so one `in_axes` serves both)."""

    def init(key: jax.Array, data: TrainData, lr_scale=1.0, self_fed=True) -> TrainState:
        check_array("data.states", data.states, (None, None, config.model.state_dim))
        return init_state(split_key(key)[0], data, config)

    return init


@functools.lru_cache(maxsize=32)
def make_train_chunk(config: TrainConfig, n_steps: int):
    """chunk(state, key, data, lr_scale=1, self_fed=True) -> TrainResult: the next `n_steps`
    steps of `make_train(config)(key, data, lr_scale, self_fed)` from `state` (`make_init`'s, or
    an earlier chunk's). Chunks that add up to config.n_steps give the run of `make_train`."""
    run = make_train_steps(config, n_steps)

    def chunk(state: TrainState, key: jax.Array, data: TrainData, lr_scale=1.0, self_fed=True) -> TrainResult:
        return run(state, data, split_key(key)[1], lr_scale, self_fed)

    return chunk


def resume(config: TrainConfig, state: TrainState, data: TrainData, key: jax.Array, n_steps: int,
           lr_scale: float = 1.0) -> TrainResult:
    """Continue a run of `make_train(config)(key, data, lr_scale)` from `state` (e.g. restored)
    for `n_steps` more steps; the result equals the uninterrupted run's at the same step."""
    return jax.jit(make_train_chunk(config, n_steps))(state, key, data, lr_scale)


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """JSON-able dict of a TrainConfig."""
    return dataclasses.asdict(config)


def config_from_dict(d: dict[str, Any]) -> TrainConfig:
    """Inverse of `config_to_dict`; unknown keys are an error."""
    try:
        d = dict(d)
        fields = dict(d.pop("model"))
        # a config without the state-layout fields has measured deltas and world-frame phi
        fields.setdefault("delta", "measured")
        fields.setdefault("phi_frame", "world")
        return TrainConfig(model=model.ModelConfig(**fields), unroll=UnrollConfig(**d.pop("unroll")), **d)
    except (TypeError, KeyError) as e:
        raise ValueError(f"checkpoint config: not a TrainConfig ({e})") from None
