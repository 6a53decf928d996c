"""The state transition model p(s_{t+1} | s_t): a stack of LSTM layers and a mixture head.

State layout (contract with `envs`): s_t = (delta q_t [n_dq], gripper command [n_gripper],
phi_t [n_phi] task-specific input, psi [n_psi] task description), dimension S. Two config
fields fix what the entries mean (`armdn.train.states_from_arrays` builds them from demos,
`armdn.policy` from observations, both from these fields):

- `delta="commanded"` (default): delta q_t = c_{t-1} - c_{t-2}, the last joint-target increment
  sent, and the gripper entry is the last command g_{t-1} (c_{-1} = c_{-2} = q_0, g_{-1} = 0), so
  the prediction for s_{t+1} is exactly the command to send at step t. With position servos the
  measured motion lags the commands; predicting the commands reproduces the demonstrator's
  speed. `delta="measured"`: delta q_t = q_t - q_{t-1}, the measured motion, and the gripper
  command g_t.
- `phi_frame="ee"` (default): phi_t holds the task points (goal, block, target: the first
  `n_phi_points` xyz triples of the scene's phi) relative to the end effector, p - x_ee, the
  error the motion must close, which is what lets the closed loop correct itself; the entries
  after the points (e.g. cos and sin of a block's yaw) stay as given; `phi_frame="world"`:
  phi_t as the scene gives it. The model
predicts the first `out_dim` entries of s_{t+1}: the controlled part (delta q, gripper) by
default (`predict="control"`; phi and psi are measured / given, never generated), or the whole
state (`predict="state"`, the paper's literal p(s_{t+1} | s_t)).

Architecture (Zhang et al. 2019, Fig. 1, after Graves 2013): the input s_t feeds every layer,
layer l > 0 also gets the new hidden state of layer l - 1, and the head reads all layers'
hidden states concatenated, [h^1_t, .., h^L_t]. Each layer is a standard LSTM cell,

    [i, f, g, o] = W_in^l s_t + W_below^l h^{l-1}_t + W_h^l h^l_{t-1} + b^l,
    c^l_t = sigmoid(f) c^l_{t-1} + sigmoid(i) tanh(g),   h^l_t = sigmoid(o) tanh(c^l_t).

The head is a mixture density network of m Gaussians (`armdn.mdn`, isotropic or diagonal) or a
deterministic linear head trained by mean squared error (the paper's "LSTM" ablation).

The input projections of all layers are stored stacked (`w_in` [L, S, 4H]) so that kernels can
apply them to all time steps at once outside a scan (`armdn.unroll`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from armdn import mdn


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Static description of the model (hashable; part of every checkpoint)."""

    n_dq: int = dataclasses.field(default=7, metadata={"help": "joint deltas in the state"})
    n_gripper: int = dataclasses.field(default=1, metadata={"help": "gripper command entries in the state"})
    n_phi: int = dataclasses.field(default=3, metadata={"help": "task-specific input entries (reach 3, pick_place / stack 8)"})
    n_phi_points: int = dataclasses.field(default=-1, metadata={
        "help": "leading xyz points of phi (-1: all of phi, n_phi / 3); phi_frame='ee' moves only these"})
    n_psi: int = dataclasses.field(default=3, metadata={"help": "task description entries (task, then grasp mode)"})
    n_layers: int = dataclasses.field(default=3, metadata={"help": "LSTM layers"})
    hidden: int = dataclasses.field(default=256, metadata={"help": "hidden units per LSTM layer"})
    n_components: int = dataclasses.field(default=20, metadata={"help": "mixture components m"})
    covariance: str = dataclasses.field(default="isotropic", metadata={"help": "kernel covariance", "choices": ("isotropic", "diagonal")})
    head: str = dataclasses.field(default="mdn", metadata={"help": "output head", "choices": ("mdn", "mse")})
    predict: str = dataclasses.field(default="control", metadata={"help": "predicted part of s_{t+1}", "choices": ("control", "state")})
    delta: str = dataclasses.field(default="commanded", metadata={
        "help": "joint deltas in the state: last commanded target increment, or measured motion",
        "choices": ("commanded", "measured")})
    phi_frame: str = dataclasses.field(default="ee", metadata={
        "help": "task points in phi: relative to the end effector (ee) or as given (world)", "choices": ("ee", "world")})
    min_scale: float = dataclasses.field(default=1e-3, metadata={
        "help": "lower bound on sigma (normalised units); it caps the NLL's precision weight 1/sigma^2 "
                "(the scene variants use armdn.scenes.Hyper.min_scale)"})
    forget_bias: float = dataclasses.field(default=1.0, metadata={"help": "initial forget-gate bias"})

    def __post_init__(self):
        for name in ("n_dq", "n_layers", "hidden", "n_components"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name}: expected an integer >= 1, got {getattr(self, name)!r}")
        for name in ("n_gripper", "n_phi", "n_psi"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"ModelConfig.{name}: expected an integer >= 0, got {getattr(self, name)!r}")
        if self.covariance not in ("isotropic", "diagonal"):
            raise ValueError(f"ModelConfig.covariance: expected 'isotropic' or 'diagonal', got {self.covariance!r}")
        if self.head not in ("mdn", "mse"):
            raise ValueError(f"ModelConfig.head: expected 'mdn' or 'mse', got {self.head!r}")
        if self.predict not in ("control", "state"):
            raise ValueError(f"ModelConfig.predict: expected 'control' or 'state', got {self.predict!r}")
        if self.delta not in ("commanded", "measured"):
            raise ValueError(f"ModelConfig.delta: expected 'commanded' or 'measured', got {self.delta!r}")
        if self.phi_frame not in ("ee", "world"):
            raise ValueError(f"ModelConfig.phi_frame: expected 'ee' or 'world', got {self.phi_frame!r}")
        if not isinstance(self.n_phi_points, int) or not -1 <= self.n_phi_points <= self.n_phi // 3:
            raise ValueError(f"ModelConfig.n_phi_points: expected -1 or 0 .. n_phi / 3 = {self.n_phi // 3}, "
                             f"got {self.n_phi_points!r}")
        if self.phi_frame == "ee" and self.n_phi_points == -1 and self.n_phi % 3:
            raise ValueError(f"ModelConfig.phi_frame='ee': n_phi must hold xyz triples unless n_phi_points says how "
                             f"many lead, got n_phi = {self.n_phi}")
        if not self.min_scale > 0:
            raise ValueError(f"ModelConfig.min_scale: expected > 0, got {self.min_scale!r}")

    @property
    def phi_points(self) -> int:
        """The number of leading xyz points of phi."""
        return self.n_phi // 3 if self.n_phi_points == -1 else self.n_phi_points

    @property
    def state_dim(self) -> int:
        """S = n_dq + n_gripper + n_phi + n_psi."""
        return self.n_dq + self.n_gripper + self.n_phi + self.n_psi

    @property
    def out_dim(self) -> int:
        """D: the predicted leading entries of s_{t+1} (control part, or the whole state)."""
        return self.n_dq + self.n_gripper if self.predict == "control" else self.state_dim

    @property
    def head_dim(self) -> int:
        """Width of the head's linear output."""
        m, d = self.n_components, self.out_dim
        if self.head == "mse":
            return d
        return m + m * d + (m if self.covariance == "isotropic" else m * d)


def task_input(phi, ee_pos, frame: str, n_points: int | None = None):
    """phi as the state holds it: `frame="world"` returns phi; `frame="ee"` returns each of the
    first `n_points` xyz triples p of phi [.., F] (None: all, F / 3) relative to the end effector
    ee_pos [.., 3], p - x_ee, and the remaining entries unchanged."""
    if frame == "world":
        return phi
    if frame != "ee":
        raise ValueError(f"frame: expected 'ee' or 'world', got {frame!r}")
    xp = jnp if isinstance(phi, jax.Array) or isinstance(ee_pos, jax.Array) else np
    k = phi.shape[-1] // 3 if n_points is None else n_points
    pts = xp.reshape(phi[..., :3 * k], phi.shape[:-1] + (k, 3)) - ee_pos[..., None, :]
    return xp.concatenate([xp.reshape(pts, phi.shape[:-1] + (3 * k,)), phi[..., 3 * k:]], axis=-1)


@struct.dataclass
class Params:
    """Model parameters (L layers, H hidden, S state dim, P head width); `config` is static.

    Fields:
      w_in: [L, S, 4H] input-to-gates weights of every layer (gate order i, f, g, o).
      w_below: [L-1, H, 4H] weights from layer l-1's new hidden state into layer l.
      w_h: [L, H, 4H] recurrent weights.
      b: [L, 4H] gate biases.
      w_head: [L*H, P] head weights on the concatenated hidden states.
      b_head: [P] head bias.
      config: the ModelConfig (static pytree metadata).
    """

    w_in: jax.Array
    w_below: jax.Array
    w_h: jax.Array
    b: jax.Array
    w_head: jax.Array
    b_head: jax.Array
    config: ModelConfig = struct.field(pytree_node=False)


class Carry(NamedTuple):
    """LSTM state of every layer.

    Fields:
      h: [L, .., H] hidden states h^l_t.
      c: [L, .., H] cell states c^l_t.
    """

    h: jax.Array
    c: jax.Array


class Normalizer(NamedTuple):
    """Per-dimension affine normalisation of states, fitted on the training set.

    Fields:
      mean: [S] mean of each state entry over valid steps.
      std: [S] standard deviation (floored, 1 where an entry is constant).
    """

    mean: jax.Array
    std: jax.Array


def normalize(norm: Normalizer, s: jax.Array) -> jax.Array:
    """(s - mean) / std, for s [.., S]."""
    return (s - norm.mean) / norm.std


def denormalize(norm: Normalizer, x: jax.Array, start: int = 0) -> jax.Array:
    """Inverse of `normalize` for entries start .. start + x.shape[-1] of the state."""
    n = x.shape[-1]
    return x * norm.std[start:start + n] + norm.mean[start:start + n]


def identity_normalizer(config: ModelConfig, dtype=jnp.float32) -> Normalizer:
    """mean 0, std 1 (no normalisation)."""
    return Normalizer(jnp.zeros(config.state_dim, dtype), jnp.ones(config.state_dim, dtype))


def init(key: jax.Array, config: ModelConfig, dtype=jnp.float32) -> Params:
    """Initialise parameters: uniform(-1/sqrt(H), 1/sqrt(H)) LSTM weights (PyTorch's scheme),
    forget-gate bias `forget_bias`, a uniform(-1/sqrt(L H), 1/sqrt(L H)) head."""
    L, H, S, P = config.n_layers, config.hidden, config.state_dim, config.head_dim
    k = jax.random.split(key, 5)
    a = 1.0 / jnp.sqrt(H)
    u = lambda kk, shape, lim: jax.random.uniform(kk, shape, dtype, -lim, lim)
    b = u(k[3], (L, 4 * H), a)
    b = b.at[:, H:2 * H].add(config.forget_bias)
    ah = 1.0 / jnp.sqrt(L * H)
    return Params(
        w_in=u(k[0], (L, S, 4 * H), a),
        w_below=u(k[1], (L - 1, H, 4 * H), a),
        w_h=u(k[2], (L, H, 4 * H), a),
        b=b,
        w_head=u(k[4], (L * H, P), ah),
        b_head=jnp.zeros((P,), dtype),
        config=config,
    )


def init_carry(config: ModelConfig, batch_shape: tuple[int, ...] = (), dtype=jnp.float32) -> Carry:
    """Zero LSTM state: h, c [L, *batch_shape, H]."""
    z = jnp.zeros((config.n_layers, *batch_shape, config.hidden), dtype)
    return Carry(z, z)


def input_projection(params: Params, s: jax.Array) -> jax.Array:
    """Gate pre-activations from the input of every layer: W_in^l s + b^l, [L, .., 4H] for s [.., S].

    Linear in s, so a kernel can apply it to all time steps (or to the ground-truth and the
    fed-back parts separately) outside the recurrence.
    """
    pre = jnp.einsum("...s,lsg->l...g", s, params.w_in)
    return pre + params.b.reshape((params.b.shape[0],) + (1,) * (s.ndim - 1) + (params.b.shape[1],))


def lstm_cell(gates: jax.Array, c: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(h, c) from gate pre-activations [.., 4H] (order i, f, g, o) and the previous cell [.., H]."""
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    return jax.nn.sigmoid(o) * jnp.tanh(c), c


def stack_step(params: Params, carry: Carry, pre: jax.Array) -> Carry:
    """Advance all layers one step given the input pre-activations `pre` [L, .., 4H].

    The recurrent products h^l_{t-1} W_h^l of all layers depend only on the previous carry and
    are computed in one batched matmul; the below-layer products are sequential in depth.
    """
    rec = jnp.einsum("l...h,lhg->l...g", carry.h, params.w_h)
    hs, cs = [], []
    below = None
    for l in range(params.config.n_layers):
        gates = pre[l] + rec[l]
        if l > 0:
            gates = gates + below @ params.w_below[l - 1]
        h, c = lstm_cell(gates, carry.c[l])
        hs.append(h)
        cs.append(c)
        below = h
    return Carry(jnp.stack(hs), jnp.stack(cs))


def features(carry: Carry) -> jax.Array:
    """Head input: all layers' hidden states concatenated, [.., L*H]."""
    return jnp.concatenate(list(carry.h), axis=-1)


def head(params: Params, feats: jax.Array):
    """Head output for features [.., L*H]: a `mdn.Mixture` (means [.., M, D]) or, for the MSE
    head, the prediction [.., D]."""
    cfg = params.config
    raw = feats @ params.w_head + params.b_head
    if cfg.head == "mse":
        return raw
    m, d = cfg.n_components, cfg.out_dim
    batch = raw.shape[:-1]
    logits = raw[..., :m]
    means = raw[..., m:m + m * d].reshape(batch + (m, d))
    scales = raw[..., m + m * d:]
    if cfg.covariance == "diagonal":
        scales = scales.reshape(batch + (m, d))
    return mdn.from_raw(logits, means, scales, min_scale=cfg.min_scale)


def point_head(params: Params, feats: jax.Array) -> jax.Array:
    """The mixture mean sum_i alpha_i mu_i (or the MSE prediction) without the scales: [.., D]."""
    cfg = params.config
    if cfg.head == "mse":
        return feats @ params.w_head + params.b_head
    m, d = cfg.n_components, cfg.out_dim
    w = params.w_head[:, :m + m * d]
    raw = feats @ w + params.b_head[:m + m * d]
    alpha = jax.nn.softmax(raw[..., :m], axis=-1)
    means = raw[..., m:].reshape(raw.shape[:-1] + (m, d))
    return jnp.sum(alpha[..., None] * means, axis=-2)


def step(params: Params, carry: Carry, s_t: jax.Array):
    """One transition: feed s_t [.., S] (normalised) and return (carry, head output for s_{t+1})."""
    carry = stack_step(params, carry, input_projection(params, s_t))
    return carry, head(params, features(carry))


def predict(params: Params, output, key: jax.Array | None = None, *, how: str = "mean", temperature: float = 1.0) -> jax.Array:
    """A point prediction [.., D] from a head output: the mixture "mean", "mode" or a "sample"
    (needs `key`); the MSE head returns its prediction whatever `how` says."""
    if params.config.head == "mse":
        return output
    if how == "mean":
        return mdn.mean(output)
    if how == "mode":
        return mdn.mode(output)
    if how == "sample":
        if key is None:
            raise ValueError("predict: how='sample' needs a key")
        return mdn.sample(key, output, temperature=temperature)
    raise ValueError(f"predict: how must be 'mean', 'mode' or 'sample', got {how!r}")


def step_loss(params: Params, output, target: jax.Array) -> jax.Array:
    """Per-step loss [..] for target [.., D]: -log p(target) (MDN, the paper's e_MDN) or the
    mean squared error over D (MSE head)."""
    if params.config.head == "mse":
        return jnp.mean((output - target) ** 2, axis=-1)
    return -mdn.log_prob(output, target)


def count_params(params: Params) -> int:
    """Number of scalar parameters."""
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(params))
