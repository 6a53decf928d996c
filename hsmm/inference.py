"""HSMM inference: forward, Viterbi and forward-backward of one sequence, arguments checked first.

Definitions follow `hsmm/SPEC.md` (segmentations, complete vs censored ending, masks, padding
with `length`). A segmentation (k_1, d_1) ... (k_n, d_n) of steps 0..L-1 has probability

    P = pi_{k_1} p_{k_1}(d_1) prod_{i>=2} a_{k_{i-1} k_i} p_{k_i}(d_i) prod_{t observed} b_{s_t}(xi_t),

with p_{k_n}(d_n) replaced by the survival S_{k_n}(d_n) = sum_{d >= d_n} p_{k_n}(d) when
`censored=True`. Emissions stay outside: callers pass log_lik[t, k] = log b_k(xi_t).

The recursions themselves (message layouts, scaling, backtracking) are `hsmm.kernels`; this
module checks the arguments before anything is traced and calls them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hsmm.kernels import (ForwardResult, HSMMParams, Posterior, ViterbiResult, check_layout, forward_kernel,
                          posterior_kernel, viterbi_kernel)
from lfd_common.validate import check_array, check_int, is_concrete

Array = jax.Array

# Probabilities of concrete parameters must sum to 1 within this (|sum - 1| <= tol).
NORMALISATION_TOL = 1e-3


def _check_log_probs(name: str, x: np.ndarray, axis: int, allow_zero_rows: bool = False) -> None:
    """Concrete log-probabilities: no NaN or +inf, and normalised along `axis`."""
    if np.isnan(x).any() or np.isposinf(x).any():
        bad = np.argwhere(np.isnan(x) | np.isposinf(x))[0]
        raise ValueError(f"{name}: expected log-probabilities (finite or -inf), got "
                         f"{x[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    with np.errstate(divide="ignore"):
        total = np.exp(x.astype(np.float64)).sum(axis=axis)
    bad = np.abs(total - 1.0) > NORMALISATION_TOL
    if allow_zero_rows:
        bad &= total != 0.0
    if bad.any():
        i = np.argwhere(np.atleast_1d(bad))[0]
        where = "" if x.ndim == 1 else f" row {int(i[0])}"
        raise ValueError(f"{name}:{where} probabilities sum to {np.atleast_1d(total)[tuple(i)]:.6g}, "
                         f"expected 1 (within {NORMALISATION_TOL})")


def _validate(params, log_lik, mask, length):
    if not isinstance(params, HSMMParams):
        if isinstance(params, tuple) and len(params) == 3:
            params = HSMMParams(*params)
        else:
            raise ValueError(f"params: expected HSMMParams(log_init, log_trans, log_dur), got {type(params).__name__}")
    dims: dict[str, int] = {}
    check_array("log_lik", log_lik, ("T", "K"), dims=dims, finite=False)
    check_array("params.log_init", params.log_init, ("K",), dims=dims, finite=False)
    check_array("params.log_trans", params.log_trans, ("K", "K"), dims=dims, finite=False)
    check_array("params.log_dur", params.log_dur, ("K", "D"), dims=dims, finite=False)
    T, K, D = dims["T"], dims["K"], dims["D"]
    if T < 1:
        raise ValueError(f"log_lik: expected at least one time step, got shape [{T}, {K}]")
    if K < 1:
        raise ValueError(f"log_lik: expected at least one state, got shape [{T}, {K}]")
    if D < 1:
        raise ValueError(f"params.log_dur: expected a maximum duration D >= 1, got shape [{K}, {D}]")
    if mask is None:
        mask = np.ones((T,), bool)
    else:
        check_array("mask", mask, ("T",), dtype="bool", dims=dims)
    if length is None:
        length = T
    elif isinstance(length, (int, np.integer)) and not isinstance(length, bool):
        check_int("length", length, low=1, high=T)
    else:
        check_array("length", length, (), dtype="int", finite=False)
        if is_concrete(length):
            check_int("length", int(np.asarray(length)), low=1, high=T)

    if all(is_concrete(x) for x in params):
        _check_log_probs("params.log_init", np.asarray(params.log_init), axis=0)
        lt = np.asarray(params.log_trans)
        diag = np.diagonal(lt)
        if np.isfinite(diag).any():
            i = int(np.argwhere(np.isfinite(diag))[0, 0])
            raise ValueError(f"params.log_trans: expected a -inf diagonal (no self-transitions), "
                             f"got {diag[i]} at index ({i}, {i})")
        _check_log_probs("params.log_trans", lt, axis=1, allow_zero_rows=True)
        _check_log_probs("params.log_dur", np.asarray(params.log_dur), axis=1)
    if is_concrete(log_lik) and is_concrete(mask) and is_concrete(length):
        ll = np.asarray(log_lik)
        used = (np.asarray(mask, bool) & (np.arange(T) < int(np.asarray(length))))[:, None]
        bad = used & (np.isnan(ll) | np.isposinf(ll))
        if bad.any():
            i = tuple(int(j) for j in np.argwhere(bad)[0])
            raise ValueError(f"log_lik: expected finite values or -inf at observed steps, got {ll[i]} at index {i}")
    return params, mask, length


def forward(params: HSMMParams, log_lik: Array, mask: Array | None = None,
            length: Array | int | None = None, censored: bool = False, *, layout: str = "auto") -> ForwardResult:
    """HSMM forward recursion: alpha, occupancy and the log-likelihood of one sequence.

    alpha_t(k) = sum_{d=1..D} start_{t-d+1}(k) p_k(d) prod_{u=t-d+1..t} b_k(xi_u), with
    start_0 = pi and start_s(k) = sum_h alpha_{s-1}(h) a_hk (eq. (2) of the sequencing paper,
    written with explicit segment starts). Unobserved steps (mask False) contribute b = 1, which
    gives the paper's prediction of future states without observations.

    Args:
      params: HSMMParams with log_init [K], log_trans [K, K], log_dur [K, D].
      log_lik: [T, K] log b_k(xi_t); ignored where `mask` is False and at t >= length.
      mask: [T] bool, True where xi_t is observed (default all True).
      length: int (may be traced under vmap), 1 <= length <= T; steps >= length are padding.
      censored: if True the last segment may continue past length - 1 (survival S instead of p).
      layout: how the in-progress segment messages [K, D] are kept from step to step, which
        changes the speed, not the results: "shifted" (moved by one duration slot per step),
        "ring" (a ring buffer, one row written per step: fewer bytes moved, faster on GPUs),
        "blocked" (the older messages reduced once per block of 16 steps, the steps within a
        block carrying [K, 16]), "blocked_product" (the same, each block's reduction of the
        older messages one matrix product per state in the linear domain, max-shifted: half the
        ring's time on a GPU; exact to rounding unless a state's every older segment lies more
        than about 87 nats below the largest message plus the largest duration weight, where that
        share reads -inf, `hsmm.kernels._window_product`) or "auto" (shifted on CPUs, the ring
        elsewhere, chosen when the kernel is lowered).

    Returns:
      ForwardResult(log_alpha [T, K], log_occupancy [T, K], log_likelihood []).

    Raises:
      ValueError: on shapes that disagree, D < 1, a wrong mask, length outside [1, T], a layout
        not in `hsmm.kernels.LAYOUTS`, or (for concrete arrays) probabilities that do
        not normalise, a finite diagonal of log_trans, NaN or +inf at observed steps of log_lik.
    """
    layout = check_layout(layout)
    params, mask, length = _validate(params, log_lik, mask, length)
    return forward_kernel(params, log_lik, mask, length, censored=bool(censored), layout=layout)


def viterbi(params: HSMMParams, log_lik: Array, mask: Array | None = None,
            length: Array | int | None = None, censored: bool = False, *, layout: str = "auto") -> ViterbiResult:
    """Most probable segmentation (HSMM Viterbi): delta_t(k) = max_d max_h delta_{t-d}(h) a_hk
    p_k(d) prod_{u=t-d+1..t} b_k(xi_u), then backtracking.

    With mask True only at 0 and length - 1 this is the modified Viterbi of the sequencing paper
    (observations only at the start and the goal): the jointly most probable state sequence.
    Arguments as in `forward` (`layout`: one of `hsmm.kernels.LAYOUTS`, the same results;
    "blocked_product" is "blocked" here, a max having no product form); returns
    ViterbiResult(states [T] int32, log_prob []).
    """
    layout = check_layout(layout)
    params, mask, length = _validate(params, log_lik, mask, length)
    return viterbi_kernel(params, log_lik, mask, length, censored=bool(censored), layout=layout)


def posterior(params: HSMMParams, log_lik: Array, mask: Array | None = None,
              length: Array | int | None = None, censored: bool = False) -> Posterior:
    """HSMM forward-backward: state marginals and the expected counts of EM.

    With beta_t(k) = p(data after t | a segment of k ends at t) and
    xi(k, s, d) = start_s(k) p_k(d) prod_{u=s..s+d-1} b_k(xi_u) beta_{s+d-1}(k) / p(data), the
    posterior of a segment of k covering s..s+d-1: gamma_t(k) sums xi over segments covering t,
    the duration counts sum xi over s, the transition counts sum alpha_{s-1}(h) a_hk
    bstart_s(k) / p(data) over s. Memory O(T K D) (the forward messages are kept).
    Arguments as in `forward`; returns a Posterior.
    """
    params, mask, length = _validate(params, log_lik, mask, length)
    return posterior_kernel(params, log_lik, mask, length, censored=bool(censored))


def duration_logpmf(mu: Array, sigma: Array, D: int) -> Array:
    """[K, D] log p_k(d) = log N(d | mu_k, sigma_k^2) / sum_{d'=1..D} N(d' | mu_k, sigma_k^2).

    The Gaussian duration model of the HSMM papers (N(tau | mu_k^D, sigma_k^D)), discretised on
    d = 1..D and normalised in log space (log-softmax), so it stays finite for mu_k far outside
    1..D.

    Args:
      mu: [K] duration means (in steps).
      sigma: [K] duration standard deviations, > 0.
      D: maximum duration, a Python int >= 1.
    """
    D = check_int("D", D, low=1)
    dims = check_array("mu", mu, ("K",))
    check_array("sigma", sigma, ("K",), dims=dims)
    if is_concrete(sigma) and np.any(np.asarray(sigma) <= 0):
        raise ValueError(f"sigma: expected values > 0, got minimum {np.min(np.asarray(sigma))}")
    mu = jnp.asarray(mu)
    dtype = jnp.result_type(mu, sigma, jnp.float32)
    d = jnp.arange(1, D + 1, dtype=dtype)
    z = (d[None, :] - jnp.asarray(mu, dtype)[:, None]) / jnp.asarray(sigma, dtype)[:, None]
    return jax.nn.log_softmax(-0.5 * z * z, axis=1)
