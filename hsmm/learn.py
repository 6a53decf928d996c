"""TP-HSMM skill models: TP-GMM emissions, HSMM transitions without self-loops, Gaussian durations.

A skill (Tanwani & Calinon 2016; eq. (1) of the sequencing paper, Rozo et al.) is

    M = { {a_kh}_h, (mu_k^D, sigma_k^D), pi_k, {mu_k^(p), Sigma_k^(p)}_p }_k,

with emission b_k(xi_t) = prod_p N(x_t^(p) | mu_k^(p), Sigma_k^(p)) on the demonstration seen from
its P frames. It is learned by explicit-duration Baum-Welch on the kernels' `posterior`
(`fit`), or by gradient ascent on the kernels' `forward` log-likelihood (`fit_sgd`). The skill
also records how likely each state is to start and to end a demonstration, which is what
`hsmm.sequence.cascade` needs to join skills, and its frame names, so that skills can share frames.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.scipy.special import logsumexp

from hsmm import gaussian, tpgmm
from hsmm.inference import duration_logpmf, forward, posterior
from hsmm.kernels import HSMMParams
from lfd_common import linalg
from lfd_common.masks import valid_mask
from lfd_common.validate import check_int, check_positive

MIN_TRANSITIONS = 1e-3  # expected number of transitions out of a state below which it is terminal


@flax.struct.dataclass
class Skill:
    """One TP-HSMM skill: arrays are pytree leaves, the metadata is static (hashable, jit-friendly).

    Fields:
      emissions: TPGMMParams with means [K, P, d] and covs [K, P, d, d] (frame-local mu_k^(p),
        Sigma_k^(p)); its log_weights [K] are the states' occupancy fractions (unused by the HSMM).
      log_init: [K] log pi_k, the first segment's state.
      log_trans: [K, K] log a_kh, the next state given the last; -inf diagonal; a row of -inf for
        a state that only ever ends demonstrations.
      dur_mean: [K] mu_k^D (steps).
      dur_std: [K] sigma_k^D (steps).
      log_start: [K] log p(s_0 = k) over the demonstrations (equal to log_init after EM).
      log_end: [K] log p(s_{L-1} = k): how often state k ends a demonstration.
      log_exit: [K] log of the probability that a segment in k is the demonstration's last,
        e_k = E[#segments of k that end a demo] / E[#segments of k].
      mean_length: scalar, the mean demonstration length (steps).
      frame_names: (static) P names of the frames, e.g. ("world", "block").
      start_states: (static) states with p(s_0 = k) above the threshold used in fitting.
      end_states: (static) states with p(s_{L-1} = k) above that threshold.
      max_duration: (static) D, the largest segment duration.
    """

    emissions: tpgmm.TPGMMParams
    log_init: jax.Array
    log_trans: jax.Array
    dur_mean: jax.Array
    dur_std: jax.Array
    log_start: jax.Array
    log_end: jax.Array
    log_exit: jax.Array
    mean_length: jax.Array
    frame_names: tuple[str, ...] = flax.struct.field(pytree_node=False)
    start_states: tuple[int, ...] = flax.struct.field(pytree_node=False)
    end_states: tuple[int, ...] = flax.struct.field(pytree_node=False)
    max_duration: int = flax.struct.field(pytree_node=False)

    @property
    def n_states(self) -> int:
        return self.log_init.shape[0]


class SkillFit(NamedTuple):
    """Result of `fit` / `fit_sgd`.

    Fields:
      skill: the fitted Skill.
      log_likelihood: sum over demos of log p(demo | model): [n_iter + 1] for `fit` (before each
        M-step, then at the result), [n_steps] for `fit_sgd` (before each Adam step).
    """

    skill: Skill
    log_likelihood: jax.Array


def hsmm_params(skill: Skill) -> HSMMParams:
    """The skill's HSMM for the kernels: log_dur[k, d-1] = log N(d | mu_k^D, sigma_k^D), normalised over d = 1..D."""
    return HSMMParams(skill.log_init, skill.log_trans,
                      duration_logpmf(skill.dur_mean, skill.dur_std, skill.max_duration))


def demo_log_lik(emissions: tpgmm.TPGMMParams, x_local: jax.Array) -> jax.Array:
    """log b_k(xi_t) = sum_p log N(x_t^(p) | mu_k^(p), Sigma_k^(p)): [T, P, d] -> [T, K]."""
    return tpgmm.component_log_lik(emissions, x_local)


# --------------------------------------------------------------------------- EM


class _Stats(NamedTuple):
    log_init: jax.Array  # [K] log sum_n p(k_1 = k)
    log_trans: jax.Array  # [K, K] log expected transition counts
    log_dur: jax.Array  # [K, D] log expected duration counts
    log_end: jax.Array  # [K] log sum_n p(s_{L-1} = k)
    gamma: jax.Array  # [N, T, K] state marginals (0 at padding)
    log_likelihood: jax.Array  # scalar sum over demos


def _e_step(params: HSMMParams, emissions, x_local, lengths) -> _Stats:
    T = x_local.shape[1]

    def one(x, L):
        post = posterior(params, demo_log_lik(emissions, x), length=L)
        return post, post.log_gamma[L - 1]

    post, last = jax.vmap(one)(x_local, lengths)
    mask = valid_mask(lengths, T)
    gamma = jnp.where(mask[..., None], jnp.exp(post.log_gamma), 0.0)
    return _Stats(logsumexp(post.log_init_counts, 0), logsumexp(post.log_trans_counts, 0),
                  logsumexp(post.log_dur_counts, 0), logsumexp(last, 0), gamma, jnp.sum(post.log_likelihood))


def _normalize_rows(log_counts: jax.Array) -> jax.Array:
    """Rows of log counts to log probabilities; a row with no counts stays all -inf (no NaN)."""
    tot = logsumexp(log_counts, axis=-1, keepdims=True)
    finite = jnp.isfinite(tot)
    return jnp.where(finite, log_counts - jnp.where(finite, tot, 0.0), -jnp.inf)


def _duration_moments(log_dur_counts: jax.Array, min_std: float):
    """Gaussian duration M-step by moment matching: mu = E[d], sigma^2 = Var[d] + min_std^2."""
    D = log_dur_counts.shape[-1]
    d = jnp.arange(1, D + 1, dtype=log_dur_counts.dtype)
    w = jnp.exp(_normalize_rows(log_dur_counts))
    w = jnp.where(jnp.isfinite(log_dur_counts).any(-1, keepdims=True), w, 1.0 / D)  # unused state: flat
    mu = w @ d
    var = w @ (d ** 2) - mu ** 2
    return mu, jnp.sqrt(jnp.maximum(var, 0.0) + min_std ** 2)


def _log_exit(stats: _Stats) -> jax.Array:
    n_out = logsumexp(stats.log_trans, axis=-1)
    denom = jnp.logaddexp(n_out, stats.log_end)
    return jnp.where(jnp.isfinite(denom), stats.log_end - jnp.where(jnp.isfinite(denom), denom, 0.0), -jnp.inf)


def _m_step(stats: _Stats, x_local, n_demos, reg, min_std, trans_prior):
    K = stats.log_init.shape[0]
    log_init = stats.log_init - jnp.log(n_demos)
    counts = stats.log_trans
    if trans_prior > 0:
        off = ~jnp.eye(K, dtype=bool)
        counts = jnp.where(off, jnp.logaddexp(counts, jnp.log(trans_prior)), -jnp.inf)
    # a state left (in expectation) fewer than MIN_TRANSITIONS times over all demos is terminal:
    # normalising numerically tiny counts would invent transitions the data do not support
    used = logsumexp(counts, axis=-1, keepdims=True) > jnp.log(MIN_TRANSITIONS)
    log_trans = jnp.where(jnp.eye(K, dtype=bool) | ~used, -jnp.inf, _normalize_rows(counts))
    mu, std = _duration_moments(stats.log_dur, min_std)
    emissions = tpgmm.m_step(x_local, stats.gamma, reg)
    return log_init, log_trans, mu, std, emissions


@functools.partial(jax.jit, static_argnames=("n_states", "max_duration", "n_iter", "init", "reg", "min_std",
                                             "trans_prior", "kmeans_iter", "time_weight"))
def _fit_em(demos, lengths, frames, key, *, n_states, max_duration, n_iter, init, reg, min_std, trans_prior,
            kmeans_iter, time_weight):
    N, T = demos.shape[:2]
    K, D = n_states, max_duration
    x_local = tpgmm.local_data(demos, frames)
    mask = valid_mask(lengths, T)
    if init == "kbins":
        w0 = tpgmm.kbins_weights(lengths, T, K, demos.dtype)
    else:
        w0 = tpgmm.kmeans_weights(x_local, mask, K, key, kmeans_iter, time_weight)
    emissions = tpgmm.m_step(x_local, w0, reg)
    # HSMM initialisation: uniform start and transitions, durations from the initial occupancy
    occ = jnp.sum(w0, (0, 1))
    visits = jnp.maximum(jnp.sum(jnp.any(w0 > 0, axis=1), 0), 1.0)
    dur_mu = jnp.clip(occ / visits, 1.0, D)
    dur_std = jnp.maximum(0.5 * dur_mu, min_std)
    log_init = jnp.full((K,), -jnp.log(K), demos.dtype)
    off = ~jnp.eye(K, dtype=bool)
    log_trans = jnp.where(off, -jnp.log(max(K - 1, 1)), -jnp.inf).astype(demos.dtype)

    def step(carry, _):
        log_init, log_trans, dur_mu, dur_std, emissions = carry
        params = HSMMParams(log_init, log_trans, duration_logpmf(dur_mu, dur_std, D))
        stats = _e_step(params, emissions, x_local, lengths)
        new = _m_step(stats, x_local, N, reg, min_std, trans_prior)
        return new, stats.log_likelihood

    carry, lls = jax.lax.scan(step, (log_init, log_trans, dur_mu, dur_std, emissions), None, length=n_iter)
    log_init, log_trans, dur_mu, dur_std, emissions = carry
    params = HSMMParams(log_init, log_trans, duration_logpmf(dur_mu, dur_std, D))
    stats = _e_step(params, emissions, x_local, lengths)
    lls = jnp.concatenate([lls, stats.log_likelihood[None]])
    return carry, stats.log_init - jnp.log(N), stats.log_end - jnp.log(N), _log_exit(stats), lls


def _finish(carry, log_start, log_end, log_exit, lengths, frame_names, threshold, D) -> Skill:
    log_init, log_trans, dur_mu, dur_std, emissions = carry
    start = tuple(int(k) for k in np.flatnonzero(np.exp(np.asarray(log_start)) > threshold))
    end = tuple(int(k) for k in np.flatnonzero(np.exp(np.asarray(log_end)) > threshold))
    return Skill(emissions=emissions, log_init=log_init, log_trans=log_trans, dur_mean=dur_mu, dur_std=dur_std,
                 log_start=log_start, log_end=log_end, log_exit=log_exit,
                 mean_length=jnp.mean(lengths.astype(dur_mu.dtype)), frame_names=tuple(frame_names),
                 start_states=start, end_states=end, max_duration=int(D))


def _check_common(demos, lengths, frames, n_states, frame_names, max_duration):
    demos, lengths, frames = tpgmm.check_demos(demos, lengths, frames)
    check_int("n_states", n_states, low=2)
    P = frames.A.shape[1]
    frame_names = tuple(frame_names)
    if len(frame_names) != P or not all(isinstance(n, str) for n in frame_names):
        raise ValueError(f"frame_names: expected {P} names (one per frame), got {frame_names!r}")
    if len(set(frame_names)) != P:
        raise ValueError(f"frame_names: expected distinct names, got {frame_names!r}")
    D = int(np.max(np.asarray(lengths))) if max_duration is None else check_int("max_duration", max_duration, low=1)
    return demos, lengths, frames, frame_names, D


def fit(demos, lengths, frames: gaussian.Frames, n_states: int, frame_names: Sequence[str], *,
        max_duration: int | None = None, n_iter: int = 30, init: str = "kbins", reg: float = 1e-4,
        min_duration_std: float = 1.0, trans_prior: float = 0.0, threshold: float = 0.05,
        key: jax.Array | None = None, kmeans_iter: int = 20, time_weight: float = 1.0, n_init: int = 1) -> SkillFit:
    """Learn a TP-HSMM skill by explicit-duration Baum-Welch (EM on `hsmm.inference.posterior`).

    E-step: per demo, the posterior of the HSMM with emissions prod_p N(x_t^(p) | mu_k^(p), Sigma_k^(p)).
    M-step: pi_k ~ sum_n p(k_1 = k); a_kh ~ expected k -> h transitions (diagonal excluded);
    (mu_k^D, sigma_k^D) the mean and standard deviation of the expected duration counts of k
    (sigma^2 + min_duration_std^2); mu_k^(p), Sigma_k^(p) the gamma-weighted moments + reg I.

    Args:
      demos: [N, T, d] padded world-frame demonstrations (position + gripper).
      lengths: [N] valid lengths in [1, T].
      frames: Frames with A [N, P, d, d], b [N, P, d].
      n_states: K.
      frame_names: P names, one per frame.
      max_duration: D (default: the longest demonstration).
      n_iter: EM iterations.
      init: "kbins" (left-to-right time bins) or "kmeans" (for multi-modal skills).
      reg: covariance regularisation.
      min_duration_std: added (in quadrature) to every duration standard deviation.
      trans_prior: Dirichlet pseudo-count added to every off-diagonal transition (0: none).
      threshold: p(s_0 = k) and p(s_{L-1} = k) above it make k a start / end state.
      key: PRNG key for k-means.
      kmeans_iter: Lloyd iterations of the k-means initialisation.
      time_weight: weight of the phase t / L as a k-means feature (0: positions only).
      n_init: k-means restarts, run in parallel with `jax.vmap`; the fit of highest final
        log-likelihood is kept (EM only finds a local optimum; multi-modal skills need restarts).
    Returns:
      SkillFit(skill, log_likelihood [n_iter + 1]: before each M-step, then at the result).
    """
    demos, lengths, frames, frame_names, D = _check_common(demos, lengths, frames, n_states, frame_names,
                                                           max_duration)
    check_int("n_iter", n_iter, low=1)
    if init not in ("kbins", "kmeans"):
        raise ValueError(f"init: expected 'kbins' or 'kmeans', got {init!r}")
    key = jax.random.key(0) if key is None else key
    check_int("n_init", n_init, low=1)
    if init == "kbins" and n_init > 1:
        raise ValueError(f"n_init: restarts need init='kmeans' (k-bins is deterministic), got n_init = {n_init}")
    run = functools.partial(
        _fit_em, demos, lengths, frames, n_states=n_states, max_duration=D, n_iter=n_iter, init=init,
        reg=check_positive("reg", reg, allow_zero=True), min_std=check_positive("min_duration_std", min_duration_std),
        trans_prior=check_positive("trans_prior", trans_prior, allow_zero=True), kmeans_iter=kmeans_iter,
        time_weight=check_positive("time_weight", time_weight, allow_zero=True))
    if n_init == 1:
        out = run(key)
    else:  # restarts in parallel (vmap over k-means seeds), keep the most likely
        outs = jax.vmap(run)(jax.random.split(key, n_init))
        final = jnp.where(jnp.isfinite(outs[-1][:, -1]), outs[-1][:, -1], -jnp.inf)
        best = int(jnp.argmax(final))
        out = jax.tree.map(lambda x: x[best], outs)
    carry, log_start, log_end, log_exit, lls = out
    return SkillFit(_finish(carry, log_start, log_end, log_exit, lengths, frame_names, threshold, D), lls)


def log_likelihood(skill: Skill, demos, lengths, frames: gaussian.Frames) -> jax.Array:
    """sum over demos of log p(demo | skill) (complete segmentations), through `forward`."""
    demos, lengths, frames = tpgmm.check_demos(demos, lengths, frames)
    return _total_ll(skill, tpgmm.local_data(demos, frames), lengths)


@jax.jit
def _total_ll(skill, x_local, lengths):
    params = hsmm_params(skill)
    return jnp.sum(jax.vmap(lambda x, L: forward(params, demo_log_lik(skill.emissions, x), length=L).log_likelihood)(
        x_local, lengths))


# --------------------------------------------------------------------------- gradient ascent


class _Unconstrained(NamedTuple):
    init_logits: jax.Array  # [K]
    trans_logits: jax.Array  # [K, K] (diagonal unused)
    dur_mean: jax.Array  # [K]
    dur_std_raw: jax.Array  # [K], sigma = softplus(raw) + min_std
    means: jax.Array  # [K, P, d]
    chol_raw: jax.Array  # [K, P, d, d], Sigma = L L^T + reg I, L lower with softplus diagonal


def _inv_softplus(y):
    return y + jnp.log(-jnp.expm1(-y))


def _to_unconstrained(skill: Skill, reg: float, min_std: float) -> _Unconstrained:
    d = skill.emissions.means.shape[-1]
    cov = skill.emissions.covs - reg * jnp.eye(d, dtype=skill.emissions.covs.dtype)
    L = linalg.cholesky(cov + 1e-9 * jnp.eye(d))
    diag = jnp.diagonal(L, axis1=-2, axis2=-1)
    raw = L - jnp.einsum("...i,ij->...ij", diag, jnp.eye(d)) + jnp.einsum("...i,ij->...ij", _inv_softplus(diag),
                                                                             jnp.eye(d))
    finite = jnp.isfinite(skill.log_trans)
    return _Unconstrained(jnp.maximum(skill.log_init, -30.0), jnp.where(finite, skill.log_trans, -30.0),
                          skill.dur_mean, _inv_softplus(jnp.maximum(skill.dur_std - min_std, 1e-3)),
                          skill.emissions.means, raw)


def _constrain(u: _Unconstrained, reg: float, min_std: float):
    K = u.init_logits.shape[0]
    d = u.means.shape[-1]
    eye_k = jnp.eye(K, dtype=bool)
    log_init = jax.nn.log_softmax(u.init_logits)
    log_trans = jnp.where(eye_k, -jnp.inf, jax.nn.log_softmax(jnp.where(eye_k, -1e9, u.trans_logits), axis=-1))
    std = jax.nn.softplus(u.dur_std_raw) + min_std
    tril = jnp.tril(u.chol_raw, -1)
    diag = jax.nn.softplus(jnp.diagonal(u.chol_raw, axis1=-2, axis2=-1))
    L = tril + jnp.einsum("...i,ij->...ij", diag, jnp.eye(d, dtype=diag.dtype))
    covs = L @ jnp.swapaxes(L, -1, -2) + reg * jnp.eye(d, dtype=diag.dtype)
    return log_init, log_trans, u.dur_mean, std, covs


@functools.partial(jax.jit, static_argnames=("n_steps", "learning_rate", "reg", "min_std"))
def _fit_sgd(skill, x_local, lengths, *, n_steps, learning_rate, reg, min_std):
    n_points = jnp.sum(lengths)

    def build(u):
        log_init, log_trans, mu, std, covs = _constrain(u, reg, min_std)
        em = tpgmm.TPGMMParams(skill.emissions.log_weights, u.means, covs)
        return skill.replace(emissions=em, log_init=log_init, log_trans=log_trans, dur_mean=mu, dur_std=std)

    def loss(u):
        return -_total_ll(build(u), x_local, lengths) / n_points

    opt = optax.adam(learning_rate)
    u0 = _to_unconstrained(skill, reg, min_std)

    def step(carry, _):
        u, state = carry
        value, grad = jax.value_and_grad(loss)(u)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        upd, state = opt.update(grad, state, u)
        return (optax.apply_updates(u, upd), state), -value * n_points

    (u, _), lls = jax.lax.scan(step, (u0, opt.init(u0)), None, length=n_steps)
    new = build(u)
    # start / end statistics of the new model
    params = hsmm_params(new)
    stats = _e_step(params, new.emissions, x_local, lengths)
    N = x_local.shape[0]
    return new, stats.log_init - jnp.log(N), stats.log_end - jnp.log(N), _log_exit(stats), lls


def fit_sgd(skill: Skill, demos, lengths, frames: gaussian.Frames, *, n_steps: int = 200, learning_rate: float = 1e-2,
            reg: float = 1e-4, min_duration_std: float = 1.0, threshold: float = 0.05) -> SkillFit:
    """Maximise sum_n log p(demo_n | skill) by Adam through the kernels' `forward` (differentiable).

    Constraints by reparameterisation: pi = softmax, a_k. = softmax over h != k, sigma^D =
    softplus + min_duration_std, Sigma^(p) = L L^T + reg I with L lower-triangular and a softplus
    diagonal. Starts from `skill` (e.g. an EM or k-bins initialisation).

    Args:
      skill: the initial model (its frame names and D are kept).
      demos, lengths, frames: as in `fit`.
      n_steps: Adam steps (one lax.scan).
      learning_rate: Adam step size.
    Returns:
      SkillFit(skill, log_likelihood [n_steps]: the total log-likelihood before each step).
    """
    demos, lengths, frames = tpgmm.check_demos(demos, lengths, frames)
    if frames.A.shape[1] != len(skill.frame_names):
        raise ValueError(f"frames: expected {len(skill.frame_names)} frames per demo for {skill.frame_names}, "
                         f"got {frames.A.shape[1]}")
    check_int("n_steps", n_steps, low=1)
    x_local = tpgmm.local_data(demos, frames)
    new, log_start, log_end, log_exit, lls = _fit_sgd(
        skill, x_local, lengths, n_steps=n_steps, learning_rate=check_positive("learning_rate", learning_rate),
        reg=check_positive("reg", reg, allow_zero=True), min_std=check_positive("min_duration_std", min_duration_std))
    carry = (new.log_init, new.log_trans, new.dur_mean, new.dur_std, new.emissions)
    return SkillFit(_finish(carry, log_start, log_end, log_exit, lengths, skill.frame_names, threshold,
                            skill.max_duration), lls)
