"""`lax.scan` kernels: the auto-conditioned training unroll and trajectory generation.

Auto-conditioning (Zhou et al. 2018; Zhang et al. 2019, Sec. III-C): along a training
sequence, u steps whose input is the demonstration's state alternate with v steps whose input
is the model's own previous prediction. `schedule_mask(T, u, v)[t]` is True where the input of
step t is the ground truth; v = 0 is teacher forcing. Fed back is the predicted part of the
state (`ModelConfig.out_dim` leading entries: delta q and the gripper command by default); the
task description psi always comes from the data. The task input phi comes from the data
(`phi_input="data"`), or (`phi_input="fed"`) is moved to where the fed-back commands would have
put it: over a run of self-fed steps the commanded joint targets drift from the demonstration's
by e_t = sum_k (delta q_k - delta q*_k), and phi_t = phi*_t + (d phi / d c)_t e_t, linearised at
the demonstration with the Jacobian the data supplies (for a point relative to the end effector,
-J_ee(q*_t) while the point stays put in the world, 0 while the hand carries it).

Speed: the input projections W_in s_t + b of all layers and all time steps are one matmul
outside the scan. On a fed-back step only the correction (pred - s*_t) W_in[:D] is added
inside, since the projection is linear. Under teacher forcing the head is applied after the
scan to all steps at once, and the layers run on a wavefront (layer l at time k - l in
iteration k), one batched matmul per iteration, as cuDNN's multi-layer kernels do.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from armdn import model
from lfd_common.validate import check_array, check_int


@dataclasses.dataclass(frozen=True)
class UnrollConfig:
    """The training schedule (static)."""

    u: int = dataclasses.field(default=5, metadata={"help": "ground-truth steps per period"})
    v: int = dataclasses.field(default=5, metadata={"help": "self-fed steps per period (0: teacher forcing)"})
    feedback: str = dataclasses.field(default="mean", metadata={"help": "fed-back prediction", "choices": ("mean", "sample", "mode")})
    stop_gradient: bool = dataclasses.field(
        default=True,
        metadata={"help": "treat fed-back predictions as constants (True, Zhou et al.'s auto-conditioning) "
                          "or backpropagate through them (False, a differentiable multi-step rollout)"})
    temperature: float = dataclasses.field(default=1.0, metadata={"help": "sampling temperature for feedback='sample'"})
    phi_input: str = dataclasses.field(default="data", metadata={
        "help": "phi on self-fed steps: the demonstration's (data), or moved by the fed-back commands' drift from "
                "it (fed; needs the data's phi Jacobian)", "choices": ("data", "fed")})
    wavefront: bool = dataclasses.field(
        default=True, metadata={"help": "teacher forcing: advance all layers at once on a skewed (wavefront) schedule"})
    scan_unroll: int = dataclasses.field(default=1, metadata={"help": "time steps per scan iteration (lax.scan unroll)"})
    replay: bool = dataclasses.field(
        default=True,
        metadata={"help": "with stop_gradient: differentiate a teacher-forced (wavefront) pass over the inputs the "
                          "auto-conditioned pass fed (same loss and gradient, faster)"})

    def __post_init__(self):
        if not isinstance(self.u, int) or self.u < 1:
            raise ValueError(f"UnrollConfig.u: expected an integer >= 1, got {self.u!r}")
        if not isinstance(self.v, int) or self.v < 0:
            raise ValueError(f"UnrollConfig.v: expected an integer >= 0, got {self.v!r}")
        if self.feedback not in ("mean", "sample", "mode"):
            raise ValueError(f"UnrollConfig.feedback: expected 'mean', 'sample' or 'mode', got {self.feedback!r}")
        if self.phi_input not in ("data", "fed"):
            raise ValueError(f"UnrollConfig.phi_input: expected 'data' or 'fed', got {self.phi_input!r}")
        if not self.temperature > 0:
            raise ValueError(f"UnrollConfig.temperature: expected > 0, got {self.temperature!r}")
        if not isinstance(self.scan_unroll, int) or self.scan_unroll < 1:
            raise ValueError(f"UnrollConfig.scan_unroll: expected an integer >= 1, got {self.scan_unroll!r}")


def schedule_mask(T: int, u: int, v: int) -> np.ndarray:
    """Ground-truth mask [T] bool: True at t when (t mod (u + v)) < u (so step 0 is always fed
    the data); v = 0 gives all True (teacher forcing)."""
    T, u, v = check_int("T", T, low=0), check_int("u", u, low=1), check_int("v", v, low=0)
    return (np.arange(T) % (u + v)) < u


class Unrolled(NamedTuple):
    """Result of a training unroll (leading batch dims `..`, T steps, S state dim, D predicted).

    Fields:
      features: [.., T, L*H] [h^1_t, .., h^L_t] after feeding input x_t; the head on it gives
        p(s_{t+1} | x_0..x_t).
      inputs: [.., T, S] the inputs x_t actually fed: s*_t where the mask is True, else
        (prediction from step t-1, s*_t[D:]).
      ground_truth: [T] bool, the schedule mask.
    """

    features: jax.Array
    inputs: jax.Array
    ground_truth: jax.Array


def train_unroll(params: model.Params, states: jax.Array, key: jax.Array, config: UnrollConfig,
                 self_fed: jax.Array | bool = True, phi_jacobian: jax.Array | None = None) -> Unrolled:
    """Unroll over normalised sequences `states` [.., T, S] under the u/v schedule.

    Teacher forcing (v = 0): x_t = s*_t. Auto-conditioning: x_t = s*_t on ground-truth steps,
    and on the others x_t[:D] = pred_{t-1}, the mean / mode / sample (`config.feedback`) of the
    head output of step t-1, x_t[D:] = s*_t[D:]. With `stop_gradient` the fed-back prediction
    is a constant for the gradient. Samples at step t use fold_in(key, t) (independent across
    the batch dims).

    Replay (`stop_gradient` and `replay`): the fed inputs x_t are then constants for the
    gradient, so the features are those of a teacher-forced unroll over x_t; the kernel runs
    the auto-conditioned pass without gradient to find x_t, and returns the features of a
    teacher-forced (wavefront) pass over them, whose gradient is the auto-conditioned one.

    `self_fed` (a traced bool, v > 0 only): False feeds the data at every step, teacher forcing
    computed by the auto-conditioned kernel, so that a sweep can vmap over auto-conditioning on
    and off (the loss and gradient are those of v = 0).

    `phi_jacobian` [.., T, n_phi, n_dq] (normalised units: d phi_n / d delta-q_n summed over the
    run) is needed with `phi_input="fed"`: on a self-fed step x_t[phi] = s*_t[phi] + J_t e_t, with
    e_t the sum of the fed-back minus the demonstrated delta q since the last ground-truth step.
    """
    if config.v > 0 and config.phi_input == "fed":
        if params.config.predict != "control":
            raise ValueError("UnrollConfig.phi_input='fed' needs a model that predicts the control only (predict='control')")
        if phi_jacobian is None:
            raise ValueError("phi_jacobian: phi_input='fed' needs the Jacobian of phi [.., T, n_phi, n_dq]")
        check_array("phi_jacobian", phi_jacobian, states.shape[:-1] + (params.config.n_phi, params.config.n_dq))
    else:
        phi_jacobian = None
    if config.v > 0 and config.stop_gradient and config.replay:
        fed = _train_unroll(jax.lax.stop_gradient(params), states, key, config, self_fed, phi_jacobian)
        inputs = jax.lax.stop_gradient(fed.inputs)
        tf = dataclasses.replace(config, v=0)
        return Unrolled(_train_unroll(params, inputs, key, tf).features, inputs, fed.ground_truth)
    return _train_unroll(params, states, key, config, self_fed, phi_jacobian)


def _train_unroll(params: model.Params, states: jax.Array, key: jax.Array, config: UnrollConfig,
                  self_fed: jax.Array | bool = True, phi_jacobian: jax.Array | None = None) -> Unrolled:
    mcfg = params.config
    T, D = states.shape[-2], mcfg.out_dim
    batch = states.shape[:-2]
    pre_all = jnp.moveaxis(model.input_projection(params, states), -2, 0)  # [T, L, .., 4H]
    carry0 = model.init_carry(mcfg, batch, states.dtype)
    mask = schedule_mask(T, config.u, config.v)
    time_major = lambda x: jnp.moveaxis(x, -2, 0)  # noqa: E731
    batch_major = lambda x: jnp.moveaxis(x, 0, -2)  # noqa: E731

    if config.v == 0:
        if config.wavefront and mcfg.n_layers > 1:
            feats = wavefront_features(params, pre_all, config.scan_unroll)
        else:
            def body(carry, pre):
                carry = model.stack_step(params, carry, pre)
                return carry, model.features(carry)

            _, feats = jax.lax.scan(body, carry0, pre_all, unroll=config.scan_unroll)
        return Unrolled(batch_major(feats), states, jnp.asarray(mask))

    n_dq, n_phi = mcfg.n_dq, mcfg.n_phi
    n_fb = D if phi_jacobian is None else D + n_phi  # the input entries feedback changes
    w_fb = params.w_in[:, :n_fb, :]  # [L, n_fb, 4H]

    def body(c, xs):
        carry, pred, drift = c
        pre, s_t, gt, t, jac = xs
        delta = jnp.where(gt, jnp.zeros_like(pred), pred - s_t[..., :D])
        if jac is not None:  # commanded-target drift e_t since the last ground-truth step, and phi's response
            drift = jnp.where(gt, jnp.zeros_like(drift), drift + delta[..., :n_dq])
            delta = jnp.concatenate([delta, jnp.einsum("...pj,...j->...p", jac, drift)], axis=-1)
        pre = pre + jnp.einsum("...d,ldg->l...g", delta, w_fb)
        x_t = s_t.at[..., :n_fb].add(delta)
        carry = model.stack_step(params, carry, pre)
        f = model.features(carry)
        if config.feedback == "mean":
            nxt = model.point_head(params, f)
        else:
            nxt = model.predict(params, model.head(params, f), jax.random.fold_in(key, t), how=config.feedback,
                                temperature=config.temperature)
        if config.stop_gradient:
            nxt = jax.lax.stop_gradient(nxt)
        return (carry, nxt, drift), (f, x_t)

    pred0 = jnp.zeros(batch + (D,), states.dtype)
    drift0 = jnp.zeros(batch + (n_dq,), states.dtype)
    gt_mask = jnp.asarray(mask) | ~jnp.asarray(self_fed, bool)
    jac_t = None if phi_jacobian is None else jnp.moveaxis(phi_jacobian, -3, 0)  # [T, .., n_phi, n_dq]
    xs = (pre_all, time_major(states), gt_mask, jnp.arange(T), jac_t)
    _, (feats, inputs) = jax.lax.scan(body, (carry0, pred0, drift0), xs, unroll=config.scan_unroll)
    return Unrolled(batch_major(feats), batch_major(inputs), gt_mask)


def wavefront_features(params: model.Params, pre_all: jax.Array, scan_unroll: int = 1) -> jax.Array:
    """Teacher-forced LSTM stack on a skewed schedule: features [T, .., L*H] from the input
    pre-activations pre_all [T, L, .., 4H].

    Iteration k advances layer l to time k - l, all layers in one batched matmul
    [L, .., 2H] x [L, 2H, 4H] on x_k = [h^{l-1}, h^l] (layer l - 1 was brought to time k - l by
    the previous iteration): T + L - 1 iterations of one matmul each instead of T iterations of
    L dependent ones. The backward pass (`_wave_scan`'s custom VJP) runs the recurrence in
    reverse for the gate cotangents only and forms the weight gradient sum_k x_k^T dgates_k as
    one matmul over all iterations, outside the loop.
    """
    L, H = params.config.n_layers, params.config.hidden
    T = pre_all.shape[0]
    dt = pre_all.dtype
    w_below = jnp.concatenate([jnp.zeros((1, H, 4 * H), dt), params.w_below], axis=0)
    w = jnp.concatenate([w_below, params.w_h], axis=1)  # [L, 2H, 4H]; layer 0 has no layer below
    pad = [(0, 0)] * (pre_all.ndim - 2)
    pre = jnp.stack([jnp.pad(pre_all[:, l], [(l, L - 1 - l)] + pad) for l in range(L)], axis=1)  # [K, L, .., 4H]
    k = np.arange(T + L - 1)[:, None] - np.arange(L)[None, :]
    active = jnp.asarray((k >= 0) & (k < T))  # [K, L]
    hs = _wave_scan(w, pre, active, scan_unroll)  # [K, L, .., H]
    return jnp.concatenate([hs[l:l + T, l] for l in range(L)], axis=-1)


def _wave_inputs(h: jax.Array) -> jax.Array:
    """x_k = [h^{l-1}, h^l] for every layer: [L, .., 2H] (zeros below layer 0)."""
    below = jnp.concatenate([jnp.zeros_like(h[:1]), h[:-1]], axis=0)
    return jnp.concatenate([below, h], axis=-1)


def _bcast(a: jax.Array, ndim: int) -> jax.Array:
    return a.reshape(a.shape + (1,) * (ndim - a.ndim))


def _wave_forward(w, pre, active, scan_unroll, save):
    L = w.shape[0]
    H = w.shape[-1] // 4
    z = jnp.zeros(pre.shape[1:-1] + (H,), pre.dtype)

    def body(carry, xs):
        h, c = carry
        p, act = xs
        x = _wave_inputs(h)
        gates = jnp.einsum("l...k,lkg->l...g", x, w) + p
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        i, f, g, o = jax.nn.sigmoid(i), jax.nn.sigmoid(f), jnp.tanh(g), jax.nn.sigmoid(o)
        c_new = f * c + i * g
        tc = jnp.tanh(c_new)
        a = _bcast(act, h.ndim)
        h_k = jnp.where(a, o * tc, h)
        c_k = jnp.where(a, c_new, c)
        res = (x, c, jnp.concatenate([i, f, g, o], axis=-1), tc) if save else None
        return (h_k, c_k), (h_k, res)

    assert pre.shape[1] == L
    _, (hs, res) = jax.lax.scan(body, (z, z), (pre, active), unroll=scan_unroll)
    return hs, res


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def _wave_scan(w, pre, active, scan_unroll):
    return _wave_forward(w, pre, active, scan_unroll, save=False)[0]


def _wave_scan_fwd(w, pre, active, scan_unroll):
    hs, res = _wave_forward(w, pre, active, scan_unroll, save=True)
    return hs, (w, active, res)


def _wave_scan_bwd(scan_unroll, saved, d_hs):
    w, active, (xs, cs, acts, tcs) = saved
    H = w.shape[-1] // 4

    def body(carry, inp):
        dh, dc = carry  # cotangents of h_k, c_k from later iterations
        d_out, act, x, c_prev, ifgo, tc = inp
        a = _bcast(act, dh.ndim).astype(dh.dtype)
        dh = dh + d_out
        i, f, g, o = jnp.split(ifgo, 4, axis=-1)
        dh_new, dc_new = a * dh, a * dc
        do = dh_new * tc
        dc_new = dc_new + dh_new * o * (1.0 - tc * tc)
        dgates = jnp.concatenate([dc_new * g * i * (1.0 - i), dc_new * c_prev * f * (1.0 - f),
                                  dc_new * i * (1.0 - g * g), do * o * (1.0 - o)], axis=-1)
        dx = jnp.einsum("l...g,lkg->l...k", dgates, w)  # [L, .., 2H]
        d_below, d_self = dx[..., :H], dx[..., H:]
        dh_prev = (1.0 - a) * dh + d_self
        dh_prev = dh_prev + jnp.concatenate([d_below[1:], jnp.zeros_like(d_below[:1])], axis=0)
        dc_prev = (1.0 - a) * dc + dc_new * f
        return (dh_prev, dc_prev), dgates

    z = jnp.zeros_like(d_hs[0])
    _, dpre = jax.lax.scan(body, (z, z), (d_hs, active, xs, cs, acts, tcs), reverse=True, unroll=scan_unroll)
    dw = jnp.einsum("kl...i,kl...g->lig", xs, dpre)
    return dw, dpre, None


_wave_scan.defvjp(_wave_scan_fwd, _wave_scan_bwd)


class Generated(NamedTuple):
    """A generated trajectory of `horizon` steps (n_dq joints, S state dim).

    Fields:
      q: [horizon + 1, n_dq] joint positions, q_0 the start, q_{t+1} = q_t + delta q_{t+1}
        (open loop) or the measured position (closed loop).
      targets: [horizon, n_dq] joint targets sent at step t: the previous target + the predicted
        delta q_{t+1} (starting from q_0) for a model with `delta="commanded"`, q_t + delta q_{t+1}
        for `delta="measured"` (the same in open loop, where q_t is the previous target).
      gripper: [horizon, n_gripper] predicted gripper commands, clipped to [0, 1].
      states: [horizon + 1, S] the (unnormalised) states s_0 .. s_horizon fed to the model.
    """

    q: jax.Array
    targets: jax.Array
    gripper: jax.Array
    states: jax.Array


def generate(
    params: model.Params,
    norm: model.Normalizer,
    key: jax.Array,
    s0: jax.Array,
    q0: jax.Array,
    horizon: int,
    phi: jax.Array | Callable[[jax.Array, jax.Array], jax.Array] | None = None,
    *,
    how: str = "sample",
    temperature: float = 1.0,
    robot_fn: Callable[[Any, jax.Array, jax.Array], tuple[Any, jax.Array]] | None = None,
    robot_state: Any = None,
) -> Generated:
    """Unroll the model from the start state s0 [S] (unnormalised) at joint position q0 [n_dq].

    Step t feeds s_t, predicts (delta q, gripper) of s_{t+1} (`how`: "sample", "mean", "mode")
    and sends a joint target advanced by delta q (below). The next state's phi comes from `phi`:
    an array [horizon, n_phi] (phi of s_1 .. s_horizon; a goal schedule), a callable
    phi(t, q_t) -> [n_phi] evaluated for t = 1 .. horizon, or None (phi of s0 held). psi is held
    from s0.
    Open loop (`robot_fn` None): q_{t+1} = target, and delta q comes from the model. Closed loop:
    `robot_fn(robot_state, target, gripper) -> (robot_state, q_measured)` gives q_{t+1}, and the
    next state follows the model's layout (`ModelConfig.delta`, as `armdn.policy` with
    `targets="integrate"`): with `"commanded"` its delta q is the predicted increment (the
    command just sent) and the targets integrate the increments from q_0, target_t =
    target_{t-1} + delta q, whatever the robot reached; with `"measured"` its delta q is
    q_measured - q_t, the measured motion, and target_t = q_t + delta q. phi is fed as given: for
    a model with `phi_frame="ee"` supply it relative to the end effector (a callable computing
    the forward kinematics of q_t, e.g. `envs.sawyer.fk`, does this).
    """
    mcfg = params.config
    dims = {"S": mcfg.state_dim, "J": mcfg.n_dq}
    check_array("s0", s0, ("S",), dims=dims)
    check_array("q0", q0, ("J",), dims=dims)
    horizon = check_int("horizon", horizon, low=1)
    if isinstance(phi, (np.ndarray, jax.Array)):
        check_array("phi", phi, (horizon, mcfg.n_phi))
    elif phi is not None and not callable(phi):
        raise ValueError(f"phi: expected an array [horizon, n_phi], a callable or None, got {type(phi).__name__}")
    return _generate(params, norm, key, jnp.asarray(s0), jnp.asarray(q0), horizon, phi, how, temperature,
                     robot_fn, robot_state)


def _generate(params, norm, key, s0, q0, horizon, phi, how, temperature, robot_fn, robot_state):
    mcfg = params.config
    nq, ng, npf = mcfg.n_dq, mcfg.n_gripper, mcfg.n_phi
    psi = s0[nq + ng + npf:]
    schedule = phi if isinstance(phi, (np.ndarray, jax.Array)) else jnp.zeros((horizon, npf), s0.dtype)

    commanded = mcfg.delta == "commanded"

    def body(c, xs):
        carry, s_t, q_t, prev_target, rs = c
        t, phi_sched = xs
        carry, out = model.step(params, carry, model.normalize(norm, s_t))
        pred = model.denormalize(norm, model.predict(params, out, jax.random.fold_in(key, t), how=how, temperature=temperature))
        dq, grip = pred[:nq], jnp.clip(pred[nq:nq + ng], 0.0, 1.0)
        # commanded layout: the commands integrate (the state's delta is the last command's
        # increment); measured layout: each command is relative to where the arm is
        target = (prev_target if commanded else q_t) + dq
        if robot_fn is None:
            q_next = target
        else:
            rs, q_next = robot_fn(rs, target, grip)
        delta_next = dq if commanded else q_next - q_t
        if callable(phi):
            phi_next = phi(t + 1, q_next)
        elif phi is None:
            phi_next = s_t[nq + ng:nq + ng + npf]
        else:
            phi_next = phi_sched
        s_next = jnp.concatenate([delta_next.astype(s_t.dtype), grip, phi_next, psi])
        return (carry, s_next, q_next, target, rs), (q_next, target, grip, s_next)

    c0 = (model.init_carry(mcfg, (), s0.dtype), s0, q0, q0, robot_state)
    _, (q, targets, grip, states) = jax.lax.scan(body, c0, (jnp.arange(horizon), schedule))
    return Generated(jnp.concatenate([q0[None], q]), targets, grip, jnp.concatenate([s0[None], states]))
