"""HSMM message kernels: the jitted `lax.scan` recursions behind `hsmm.forward`, `hsmm.viterbi`
and `hsmm.posterior` (`hsmm.inference` checks the arguments and calls them), and the parameter
and result types.

How the recursions run (one `lax.scan` step per time step, O(K (D + K)) work each):

* Forward. The carry holds the in-progress segment messages
  M_t(k, d) = start_{t-d+1}(k) prod_{u=t-d+1..t} b_k(xi_u) for d = 1..D, where start_0 = pi and
  start_s(k) = sum_h alpha_{s-1}(h) a_hk. A step shifts M by one duration slot, inserts
  start_t, adds log b_k(xi_t), then alpha_t(k) = sum_d M_t(k, d) p_k(d) (eq. (2) of the
  sequencing paper), the occupancy sum_d M_t(k, d) S_k(d) and start_{t+1} = alpha_t a. No
  prefix sums of log-likelihoods are formed (they would lose precision as T grows); the
  messages are rescaled by c_t = max_k log start_{t+1}(k) at every step (the log of a true
  message is its scaled value plus o_t = sum_{u<t} c_u), so they stay O(1) and float32 at
  T = 10,000 agrees with float64 (tested).
* Backward (posterior). R_t(k, tau) = sum_{d >= tau} p_k(d) prod_{u=t+1..t-tau+d} b_k(xi_u)
  beta_{t-tau+d}(k) is the probability of the rest of the data given that state k has been
  occupied for tau steps at t; R_t(k, tau) = p_k(tau) beta_t(k) + b_k(xi_{t+1}) R_{t+1}(k, tau+1)
  and beta_t(k) = sum_j a_kj b_j(xi_{t+1}) R_{t+1}(j, 1). Then
  p(s_t = k, data) = sum_tau M_t(k, tau) R_t(k, tau). The backward messages are scaled with
  the forward's c_t, so posteriors never subtract large logs.
* Viterbi. The same forward recursion with max in place of sum, keeping delta_t(k) (the best
  segmentation of 0..t whose last segment is k and ends at t) and the start messages ([T, K]
  each); a loop over segments (not steps) backtracks from the end, recomputing for each
  chosen segment its best duration (from the start messages and a window sum of the last D
  log-likelihoods) and predecessor.
* Layouts. The forward and Viterbi recursions run with the messages either shifted by one
  slot per step (`_shifted_scan`), in a ring buffer written one row per step (`_ring_scan`),
  or in blocks of steps whose older messages are reduced once per block (`_blocked_scan`;
  "blocked_product" takes the forward pass's block reduction as matrix products, `_window_product`);
  the `layout` argument of `forward` and `viterbi` picks one ("auto", the default: shifted on
  CPUs, the ring on GPUs); all give the same results (tested) and `experiments/bench_hsmm.py`
  times them.

-inf is handled without NaN (never -inf - -inf, guarded log-sum-exp), also in gradients: the
kernels are differentiable in the parameters and in `log_lik`.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

Array = jax.Array

# Partial unroll of the forward and Viterbi time scans (fewer loop iterations, compile size
# independent of T); the posterior's scans, which stack [K, D] messages, run faster without.
_UNROLL = 2
# How the forward and Viterbi kernels may lay out the in-progress segment messages (the `layout`
# argument, see `_segment_scan`); the posterior always shifts (it keeps them).
LAYOUTS = ("auto", "shifted", "ring", "blocked", "blocked_product")
# Steps per block of the "blocked" layout (`_blocked_scan`; at most D)
BLOCK = 16


class HSMMParams(NamedTuple):
    """Parameters of an HSMM with K states and maximum duration D, in log space.

    Attributes:
      log_init: [K] log pi_k, the first segment is in state k.
      log_trans: [K, K] log a_hk, the next segment is in k given the last one was in h. The
        diagonal is -inf (no self-transitions); a row may be all -inf (no successor).
      log_dur: [K, D] log p_k(d) for d = 1..D, stored at index d - 1.
    """

    log_init: Array
    log_trans: Array
    log_dur: Array


class ForwardResult(NamedTuple):
    """Result of `forward` (L = length; rows t >= L hold -inf).

    Attributes:
      log_alpha: [T, K] log alpha_t(k) = log sum of P over segmentations of steps 0..t whose last
        segment is in k and ends exactly at t (eq. (2) of the sequencing paper).
      log_occupancy: [T, K] log p(s_t = k, observed xi_0..t)
        = log sum_{tau=1..min(D, t+1)} start_{t-tau+1}(k) S_k(tau) prod_{u=t-tau+1..t} b_k(xi_u);
        argmax_k gives the marginally most probable state at t.
      log_likelihood: [] log sum of P over all segmentations of 0..L-1 (complete or censored).
    """

    log_alpha: Array
    log_occupancy: Array
    log_likelihood: Array


class ViterbiResult(NamedTuple):
    """Result of `viterbi`.

    Attributes:
      states: [T] int32 s*_t, the state sequence of argmax over segmentations of P (ties: any);
        -1 at t >= length.
      log_prob: [] log P of that segmentation (max over segmentations); -inf when every
        segmentation has probability 0 (then `states` is arbitrary).
    """

    states: Array
    log_prob: Array


class Posterior(NamedTuple):
    """Result of `posterior` (forward-backward): the expected statistics that EM needs.

    Attributes:
      log_gamma: [T, K] log p(s_t = k | observed data), normalised over k; -inf rows at t >= L.
      log_trans_counts: [K, K] log E[#segment transitions h -> k | data].
      log_dur_counts: [K, D] log E[#segments of state k with duration d | data] (index d - 1).
        With `censored=True` the last segment, of observed length d_n, adds
        p_k(d) / S_k(d_n) of its probability at every d >= d_n.
      log_init_counts: [K] log p(k_1 = k | data).
      log_likelihood: [] log p(data), equal to `forward`'s.
    If the likelihood is 0, `log_likelihood` is -inf and every other field is -inf.
    """

    log_gamma: Array
    log_trans_counts: Array
    log_dur_counts: Array
    log_init_counts: Array
    log_likelihood: Array


# ----------------------------------------------------------------------------------------------
# numerics

def _finite_or_zero(x: Array) -> Array:
    return jnp.where(jnp.isfinite(x), x, jnp.zeros_like(x))


def _lse(x: Array, axis: int) -> Array:
    """log sum exp along `axis`; -inf for an all -inf slice, with finite (zero) gradients there."""
    m = lax.stop_gradient(_finite_or_zero(jnp.max(x, axis=axis, keepdims=True)))
    s = jnp.sum(jnp.exp(x - m), axis=axis)
    pos = s > 0
    out = jnp.log(jnp.where(pos, s, jnp.ones_like(s))) + jnp.squeeze(m, axis)
    return jnp.where(pos, out, -jnp.inf)


def _logaddexp(a: Array, b: Array) -> Array:
    """log(e^a + e^b) with -inf inputs giving -inf and no NaN in value or gradient."""
    hi = jnp.maximum(a, b)
    lo = jnp.minimum(a, b)
    finite = hi > -jnp.inf
    diff = jnp.where(finite, lo - jnp.where(finite, hi, jnp.zeros_like(hi)), -jnp.inf)
    # log(1 + e^diff) rather than log1p: the result is hi + O(e^diff), so log1p's extra
    # accuracy for tiny e^diff is below the rounding of hi, and XLA:CPU's log1p is slow in loops.
    return hi + jnp.log(1 + jnp.exp(diff))


def _log_survival(log_dur: Array) -> Array:
    """[K, D] log S_k(d) = log sum_{d' >= d} p_k(d')."""
    D = log_dur.shape[-1]
    upper = np.triu(np.ones((D, D), bool))  # upper[j, d] = d >= j
    x = jnp.where(upper[None], log_dur[:, None, :], -jnp.inf)
    return _lse(x, axis=2)


def _log_cumulative(x: Array) -> Array:
    """[K, D] log sum_{d' <= d} exp x(k, d')."""
    D = x.shape[1]
    lower = np.tril(np.ones((D, D), bool))  # lower[d, d'] = d' <= d
    return _lse(jnp.where(lower[None], x[:, None, :], -jnp.inf), axis=2)


def _shift_in(front: Array, M: Array) -> Array:
    """[K, D]: column 0 = front, column d = M[:, d - 1] (the oldest duration slot drops out)."""
    return jnp.concatenate([front[:, None], M[:, :-1]], axis=1)


def _shift_out(R: Array) -> Array:
    """[K, D]: column d = R[:, d + 1], last column -inf."""
    return jnp.concatenate([R[:, 1:], jnp.full_like(R[:, :1], -jnp.inf)], axis=1)


# ----------------------------------------------------------------------------------------------
# shared preparation (messages are laid out state-major, [K, D]: reductions over durations run
# along the minor axis, which is faster on CPUs and GPUs: experiments/studies/hsmm_forward_variants.py)

class _Prepared(NamedTuple):
    log_init: Array  # [K]
    log_trans: Array  # [K, K] (h, k), diagonal -inf
    log_dur: Array  # [K, D] log p_k(d)
    log_surv: Array  # [K, D] log S_k(d)
    ll: Array  # [T, K], 0 where unobserved or padding
    length: Array  # [] int32
    valid: Array  # [T] bool, t < length


def _prepare(params: HSMMParams, log_lik: Array, mask: Array, length: Array) -> _Prepared:
    dtype = jnp.result_type(params.log_init, params.log_trans, params.log_dur, log_lik, jnp.float32)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.float32
    T, K = log_lik.shape
    log_init = jnp.asarray(params.log_init, dtype)
    log_trans = jnp.where(jnp.eye(K, dtype=bool), -jnp.inf, jnp.asarray(params.log_trans, dtype))
    log_dur = jnp.asarray(params.log_dur, dtype)
    length = jnp.asarray(length, jnp.int32)
    valid = jnp.arange(T) < length
    keep = valid & jnp.asarray(mask, bool)
    ll = jnp.where(keep[:, None], jnp.asarray(log_lik, dtype), jnp.zeros((), dtype))
    return _Prepared(log_init, log_trans, log_dur, _log_survival(log_dur), ll, length, valid)


def _exclusive_cumsum(c: Array) -> Array:
    return jnp.concatenate([jnp.zeros_like(c[:1]), jnp.cumsum(c[:-1])])


# ----------------------------------------------------------------------------------------------
# the segment recursion, in two layouts of the in-progress messages

Reduce = Callable[[Array, int], Array]  # log-sum-exp (forward) or max (Viterbi) along an axis


class _Scan(NamedTuple):
    """Per-step outputs of a segment scan; a scaled value's true log is it plus o_t = sum_{u<t} c_u.

    red: [T, n, K] reduce_d M_t(k, d) + weights[i, k, d] (alpha for i = 0 with weights log p).
    start: [T, K] log start_t (start_0 = pi, start_t = reduce_h red_{t-1}[0, h] + log a_hk).
    c: [T] the rescaling after step t (max_k of the next start).
    M: [T, K, D] the messages (only with keep_messages).
    """

    red: Array
    start: Array
    c: Array
    M: Array | None


def _shifted_scan(p: _Prepared, weights: Array, reduce: Reduce, keep_messages: bool = False,
                  unroll: int | None = None) -> _Scan:
    """Segment recursion with the [K, D] messages shifted by one duration slot per step.

    M_t = shift(M_{t-1}) with start_t in slot 0, plus log b(xi_t) - c_{t-1} in every slot (the
    carry is rescaled lazily: the previous step's c enters this step's shift-and-add, so the
    messages are read and written once per step).
    """
    K, D = p.log_dur.shape
    dtype = p.log_dur.dtype

    def step(carry, ll_t):
        M, start, c_prev = carry
        M = _shift_in(start, M) + (ll_t - c_prev)[:, None]
        red = reduce(M[None] + weights, 2)
        nxt = reduce(red[0][:, None] + p.log_trans, 0)
        # any c gives the same result (it cancels exactly), so no gradient flows through it
        c = lax.stop_gradient(_finite_or_zero(jnp.max(nxt)))
        return (M, nxt, c), (red, start - c_prev, c, M if keep_messages else None)

    M0 = jnp.full((K, D), -jnp.inf, dtype)
    _, out = lax.scan(step, (M0, p.log_init, jnp.zeros((), dtype)), p.ll,
                      unroll=unroll or (1 if keep_messages else _UNROLL))
    return _Scan(*out)


def _ring_scan(p: _Prepared, weights: Array, reduce: Reduce, unroll: int | None = None) -> _Scan:
    """Segment recursion with the messages in a ring buffer: one [K] row written per step.

    M_t(k, d) = W(k, slot(t - d + 1)) + A_t(k): slot s mod D keeps log start_s(k) - A_{s-1}(k)
    and A_t(k) = sum_{u=r..t} (log b_k(xi_u) - c_{u-1}) accumulates since the last rebase at r.
    Every P <= D steps (one outer scan step) the buffer is rebased (W += A, A = 0), so A sums
    at most P log-likelihoods and float32 keeps the precision of the shifted layout. A -inf
    log-likelihood of k at t ends every segment of k covering t: tau(k) = t, slots that started
    at s <= tau(k) are masked, and A(k) restarts at 0 (no -inf enters A or W).
    """
    K, D = p.log_dur.shape
    T = p.ll.shape[0]
    dtype = p.ll.dtype
    n_chunks = -(-T // D)
    P = -(-T // n_chunks)  # chunk length <= D, padding < n_chunks steps
    ll = jnp.concatenate([p.ll, jnp.zeros((n_chunks * P - T, K), dtype)]).reshape(n_chunks, P, K)
    ts = jnp.arange(n_chunks * P, dtype=jnp.int32).reshape(n_chunks, P)
    # slot j at step t holds the start s_j = t - ((t - j) mod D), of duration d = t - s_j + 1:
    # its weight is weights[..., d - 1] = window[..., j + D - 1 - t mod D] of the reversed,
    # doubled weights
    rev = weights[:, :, ::-1]
    window = jnp.concatenate([rev, rev], axis=2)  # [n, K, 2D]
    slots = jnp.arange(D, dtype=jnp.int32)

    def step(carry, xs):
        W, A, start, c_prev, tau = carry
        t, ll_t = xs
        r = t % D
        W = lax.dynamic_update_slice(W, (start - A)[:, None], (jnp.int32(0), r))
        dead = ll_t == -jnp.inf
        A = jnp.where(dead, jnp.zeros_like(A), A + ll_t - c_prev)
        tau = jnp.where(dead, t, tau)
        s = t - (t - slots) % D
        M = jnp.where(s[None, :] <= tau[:, None], -jnp.inf, W + A[:, None])
        w = lax.dynamic_slice_in_dim(window, jnp.int32(D - 1) - r, D, axis=2)
        red = reduce(M[None] + w, 2)
        nxt = reduce(red[0][:, None] + p.log_trans, 0)
        c = lax.stop_gradient(_finite_or_zero(jnp.max(nxt)))
        return (W, A, nxt, c, tau), (red, start - c_prev, c)

    def chunk(carry, xs):
        W, A, start, c_prev, tau = carry
        return lax.scan(step, (W + A[:, None], jnp.zeros_like(A), start, c_prev, tau), xs, unroll=unroll or _UNROLL)

    init = (jnp.full((K, D), -jnp.inf, dtype), jnp.zeros((K,), dtype), p.log_init, jnp.zeros((), dtype),
            jnp.full((K,), -1, jnp.int32))
    _, out = lax.scan(chunk, init, (ts, ll))
    flat = lambda x: x.reshape((n_chunks * P,) + x.shape[2:])[:T]
    return _Scan(*(flat(x) for x in out), None)


def _block_windows(weights: Array, L: int) -> Array:
    """windows[:, i, :, e - 1] = weights[:, :, e + i] ([n, L, K, D]): the weight of a segment e
    steps old at a block's start, i + 1 steps into the block (durations beyond D: -inf)."""
    n, K, D = weights.shape
    padded = jnp.concatenate([weights, jnp.full((n, K, L), -jnp.inf, weights.dtype)], axis=2)
    return jnp.stack([padded[:, :, i + 1:i + 1 + D] for i in range(L)], axis=1)


def _window_product(windows: Array) -> Callable[[Array], Array]:
    """The blocked layout's window reduction for sums as matrix products (windows [n, L, K, D]
    from `_block_windows`): the map H [K, D] -> G [L, n, K],

        G_i(k) = h_k + w_ik + log sum_e exp(H(k, e) - h_k) exp(w(k, e + i + 1) - w_ik),

    h_k = max_e H(k, e), w_ik = the window's largest weight. The weights' exponentials are the
    same for every block (and every sequence of a batch), so a block takes K D exponentials and
    one [K, D] x [D, n L] product per state (full float32) instead of n L K D exponentials.
    Exact to rounding, except where every term of a sum lies more than about 87 nats (float32's
    smallest normal) below h_k + w_ik: that share of the older segments then reads -inf."""
    top = _finite_or_zero(jnp.max(windows, axis=3))  # [n, L, K]
    scaled = jnp.exp(windows - top[..., None])

    def reduce_windows(H: Array) -> Array:
        h = _finite_or_zero(jnp.max(H, axis=1))  # [K]
        s = jnp.einsum("ke,nike->ink", jnp.exp(H - h[:, None]), scaled, precision=lax.Precision.HIGHEST)
        return jnp.where(s > 0, h + jnp.swapaxes(top, 0, 1) + jnp.log(jnp.where(s > 0, s, 1)), -jnp.inf)

    return reduce_windows


def _blocked_scan(p: _Prepared, weights: Array, reduce: Reduce, block: int = BLOCK, unroll: int | None = None,
                  window_reducer: Callable[[Array], Callable[[Array], Array]] | None = None) -> _Scan:
    """Segment recursion in blocks of L = min(block, D) steps, the older messages read once a block.

    With H(k, e) = M_{T0-1}(k, e) the messages at the start of a block T0..T0+L-1, a segment
    that was e steps old then has, at t = T0 + i, M_t(k, e + i + 1) = H(k, e) + A_i(k) with
    A_i(k) = sum_{u=T0..t} (log b_k(xi_u) - c_{u-1}). Its share of step t's reduction is
    G_i(k) + A_i(k), G_i(k) = reduce_e H(k, e) + weights(k, e + i + 1) (weights -inf beyond
    D), all L of them computed from H in one pass before the block's steps. The steps then carry
    only the [K, L] messages of the segments that started inside the block (shifted as in
    `_shifted_scan`) and A; at the block's end H becomes those L messages followed by H + A,
    shifted by L slots. A sums at most L log-likelihoods, and no message is ever subtracted, so a
    -inf log-likelihood needs no masking. `window_reducer(windows)` (windows [n, L, K, D] from
    `_block_windows`) may give another map H [K, D] -> G [L, n, K] than `reduce` over e.
    """
    K, D = p.log_dur.shape
    T = p.ll.shape[0]
    dtype = p.ll.dtype
    L = max(1, min(block, D))
    n_blocks = -(-T // L)
    ll = jnp.concatenate([p.ll, jnp.zeros((n_blocks * L - T, K), dtype)]).reshape(n_blocks, L, K)
    windows = _block_windows(weights, L)
    reduce_windows = (window_reducer(windows) if window_reducer is not None
                      else lambda H: jnp.swapaxes(reduce(H[None, None] + windows, 3), 0, 1))
    inner = weights[:, :, :L]

    def step(carry, xs):
        Q, A, start, c_prev = carry
        ll_t, g = xs
        inc = ll_t - c_prev
        Q = _shift_in(start, Q) + inc[:, None]
        A = A + inc
        red = reduce(jnp.stack([reduce(Q[None] + inner, 2), g + A]), 0)
        nxt = reduce(red[0][:, None] + p.log_trans, 0)
        c = lax.stop_gradient(_finite_or_zero(jnp.max(nxt)))
        return (Q, A, nxt, c), (red, start - c_prev, c)

    def block_step(carry, ll_b):
        H, start, c_prev = carry
        G = reduce_windows(H)  # [L, n, K]
        init = (jnp.full((K, L), -jnp.inf, dtype), jnp.zeros((K,), dtype), start, c_prev)
        (Q, A, start, c_prev), out = lax.scan(step, init, (ll_b, G), unroll=True)
        return (jnp.concatenate([Q, H[:, :D - L] + A[:, None]], axis=1), start, c_prev), out

    _, out = lax.scan(block_step, (jnp.full((K, D), -jnp.inf, dtype), p.log_init, jnp.zeros((), dtype)), ll,
                      unroll=unroll or 1)
    flat = lambda x: x.reshape((n_blocks * L,) + x.shape[2:])[:T]
    return _Scan(*(flat(x) for x in out), None)


def auto_layout(platform: str) -> str:
    """The layout "auto" takes on a platform ("cpu", "cuda", ...)."""
    return "shifted" if platform == "cpu" else "ring"


def _segment_scan(p: _Prepared, weights: Array, reduce: Reduce, layout: str, unroll: int | None) -> _Scan:
    """The recursion in the given layout; "auto" is shifted on CPUs and the ring elsewhere (it
    moves fewer bytes, which is what a GPU's time goes to; on a CPU the shift is cheaper:
    `experiments/results/bench/hsmm_kernels_{cpu,gpu}.json`), chosen when the kernel is lowered."""
    scans = {"ring": lambda p, w: _ring_scan(p, w, reduce, unroll),
             "shifted": lambda p, w: _shifted_scan(p, w, reduce, unroll=unroll),
             "blocked": lambda p, w: _blocked_scan(p, w, reduce, unroll=unroll),
             # the window sums as products; a max (Viterbi) has no product form and stays exact
             "blocked_product": lambda p, w: _blocked_scan(p, w, reduce, unroll=unroll,
                                                           window_reducer=_window_product if reduce is _lse else None)}
    if layout == "auto":
        return lax.platform_dependent(p, weights, cpu=scans[auto_layout("cpu")], default=scans[auto_layout("gpu")])
    return scans[check_layout(layout)](p, weights)


def _max(x: Array, axis: int) -> Array:
    return jnp.max(x, axis=axis)


# ----------------------------------------------------------------------------------------------
# forward

@functools.partial(jax.jit, static_argnames=("censored", "layout", "unroll"))
def forward_kernel(params, log_lik, mask, length, censored: bool, layout: str,
                    unroll: int | None = None) -> ForwardResult:
    p = _prepare(params, log_lik, mask, length)
    red, _, c, _ = _segment_scan(p, jnp.stack([p.log_dur, p.log_surv]), _lse, layout, unroll)
    alpha, occ = red[:, 0], red[:, 1]
    o = _exclusive_cumsum(c)
    last = p.length - 1
    final = occ[last] if censored else alpha[last]
    log_likelihood = _lse(final, axis=0) + o[last]
    rows = p.valid[:, None]
    return ForwardResult(
        log_alpha=jnp.where(rows, alpha + o[:, None], -jnp.inf),
        log_occupancy=jnp.where(rows, occ + o[:, None], -jnp.inf),
        log_likelihood=log_likelihood,
    )


# ----------------------------------------------------------------------------------------------
# posterior (forward-backward)

@functools.partial(jax.jit, static_argnames=("censored",))
def posterior_kernel(params, log_lik, mask, length, censored: bool) -> Posterior:
    p = _prepare(params, log_lik, mask, length)
    T, K = p.ll.shape
    D = p.log_dur.shape[1]
    dtype = p.ll.dtype
    fw = _shifted_scan(p, p.log_dur[None], _lse, keep_messages=True)
    alpha, c, Ms = fw.red[:, 0], fw.c, fw.M  # [T, K], [T], [T, K, D]
    o = _exclusive_cumsum(c)
    last = p.length - 1
    M_last = Ms[last]
    zs = _lse(M_last + p.log_surv, axis=1) if censored else alpha[last]
    zs = _lse(zs, axis=0)  # log p(data) - o_{L-1}
    ok = zs > -jnp.inf
    zs_safe = jnp.where(ok, zs, jnp.zeros_like(zs))
    R_last = (p.log_surv if censored else p.log_dur) - zs_safe
    trans_T = p.log_trans.T  # (j, k) -> a_kj

    ll_next = jnp.concatenate([p.ll[1:], jnp.zeros_like(p.ll[:1])])
    ts = jnp.arange(T, dtype=jnp.int32)

    def step(R, xs):
        t, ll1, c_t, M_t = xs
        w = ll1 - c_t
        bs = w + R[:, 0]  # scaled log bstart_{t+1}
        beta = _lse(trans_T + bs[:, None], axis=0)
        R_new = _logaddexp(p.log_dur + beta[:, None], _shift_out(R) + w[:, None])
        is_last = t == last
        beta = jnp.where(is_last, -zs_safe, beta)
        R_new = jnp.where(is_last, R_last, R_new)
        return R_new, (_lse(M_t + R_new, axis=1), beta, bs)

    R_T = jnp.full((K, D), -jnp.inf, dtype)
    R0, (gamma, beta, bs) = lax.scan(step, R_T, (ts, ll_next, c, Ms), reverse=True)

    rows = p.valid[:, None]
    log_gamma = jnp.where(rows, gamma, -jnp.inf)
    # Segments of k with duration d ending at e: M_e(d, k) p_k(d) beta_e(k) / p(data).
    ends = (ts < last) if censored else p.valid
    beta = jnp.where(ends[:, None], beta, -jnp.inf)
    dur = _lse(Ms + p.log_dur[None] + beta[:, :, None], axis=0)
    if censored:  # the last segment, observed for d_n steps, counts p_k(d) / S_k(d_n) at d >= d_n
        dur = _logaddexp(dur, _log_cumulative(M_last) - zs_safe + p.log_dur)
    # Transitions h -> k into a segment starting at s = t + 1 <= L - 1.
    starts = (ts < last)[:, None, None]
    trans = _lse(jnp.where(starts, alpha[:, :, None] + p.log_trans[None] + bs[:, None, :], -jnp.inf), axis=0)
    init = p.log_init + p.ll[0] + R0[:, 0]
    none = jnp.full((), -jnp.inf, dtype)
    return Posterior(
        log_gamma=jnp.where(ok, log_gamma, none),
        log_trans_counts=jnp.where(ok, trans, none),
        log_dur_counts=jnp.where(ok, dur, none),
        log_init_counts=jnp.where(ok, init, none),
        log_likelihood=zs + o[last],
    )


# ----------------------------------------------------------------------------------------------
# Viterbi

@functools.partial(jax.jit, static_argnames=("censored", "layout", "unroll"))
def viterbi_kernel(params, log_lik, mask, length, censored: bool, layout: str,
                    unroll: int | None = None) -> ViterbiResult:
    p = _prepare(params, log_lik, mask, length)
    T, K = p.ll.shape
    D = p.log_dur.shape[1]
    dtype = p.ll.dtype
    last = p.length - 1
    ts = jnp.arange(T, dtype=jnp.int32)

    # Forward max-product; only maxima are kept (argmax reductions are costly in the loop):
    # the backtracking recomputes the best duration and predecessor of the chosen segments only.
    weights = jnp.stack([p.log_dur, p.log_surv]) if censored else p.log_dur[None]
    red, starts, c, _ = _segment_scan(p, weights, _max, layout, unroll)
    # delta[t]: the best segmentation of 0..t ending at t (censored: its last segment survives)
    delta = jnp.where((ts == last)[:, None], red[:, -1], red[:, 0])
    o = _exclusive_cumsum(c)
    final = delta[last]
    log_prob = jnp.max(final) + o[last]
    k_end = jnp.argmax(final).astype(jnp.int32)

    # Windows of the last D steps, state-major, padded in front: column t + j <-> step t - D + 1 + j.
    pad = lambda x, v: jnp.concatenate([jnp.full((D - 1,) + x.shape[1:], v, dtype), x]).T
    starts_w, ll_w, c_w = pad(starts, -jnp.inf), pad(p.ll, 0.0), pad(c[:, None], 0.0)[0]
    dur_p, dur_s = p.log_dur, p.log_surv  # [K, D]

    def best_duration(t, k):
        """argmax_d of log start_{t-d+1}(k) + sum_{u=t-d+1..t} log b_k(xi_u) + log p_k(d) (scaled)."""
        st = lax.dynamic_slice(starts_w, (k, t), (1, D))[0, ::-1]  # d = 1..D
        ll_sum = jnp.cumsum(lax.dynamic_slice(ll_w, (k, t), (1, D))[0, ::-1])
        c_rev = lax.dynamic_slice(c_w, (t,), (D,))[::-1]
        c_sum = jnp.cumsum(c_rev) - c_rev[0]  # sum_{u=t-d+1..t-1} c_u: rescaling inside the segment
        dur = jnp.where(t == last, dur_s[k], dur_p[k]) if censored else dur_p[k]
        return jnp.argmax(st + ll_sum - c_sum + dur).astype(jnp.int32)  # = d - 1

    def back(carry):
        """One segment, from its end t back: its best duration and state, then the predecessor."""
        t, k, states = carry
        s = t - best_duration(t, k)  # segment start = t - (d - 1)
        states = jnp.where((ts >= s) & (ts <= t), k, states)
        pred = jnp.argmax(delta[jnp.maximum(s - 1, 0)] + p.log_trans[:, k]).astype(jnp.int32)
        return s - 1, pred, states

    # a loop over segments, not steps (under vmap it runs until every sequence is done)
    _, _, states = lax.while_loop(lambda c: c[0] >= 0, back, (last, k_end, jnp.full((T,), -1, jnp.int32)))
    return ViterbiResult(states=states.astype(jnp.int32), log_prob=log_prob)


def check_layout(layout: str) -> str:
    """Return `layout` if it is one of LAYOUTS; ValueError naming `layout` otherwise."""
    if not isinstance(layout, str) or layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
    return layout
