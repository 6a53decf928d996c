"""Tests of the HSMM kernels against brute-force enumeration, explicit recursions and properties."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import norm

import hsmm
from hsmm import HSMMParams
from hsmm.kernels import LAYOUTS
from tests.helpers import assert_trees_close, enable_x64
from tests.hsmm import reference as ref

FORWARD_FIELDS = ("log_alpha", "log_occupancy", "log_likelihood")
EXPLICIT_LAYOUTS = tuple(lay for lay in LAYOUTS if lay != "auto")
POSTERIOR_FIELDS = ("log_gamma", "log_trans_counts", "log_dur_counts", "log_init_counts", "log_likelihood")


@pytest.fixture(params=EXPLICIT_LAYOUTS)
def layout(request):
    """The `layout` argument of `hsmm.forward` and `hsmm.viterbi`: a test that takes this fixture
    runs with every message layout and passes it to every forward / Viterbi call."""
    return request.param


def _params(rng, K, D, dtype=np.float64, zeros=True):
    return HSMMParams(*(np.asarray(p, dtype) for p in ref.random_params(rng, K, D, zeros=zeros)))


def _mask(kind, T, L, rng):
    if kind == "all":
        return np.ones(T, bool)
    if kind == "random":
        m = rng.random(T) < 0.6
        m[0] = True
        return m
    if kind == "first_last":  # the modified Viterbi of the sequencing paper
        return np.isin(np.arange(T), [0, L - 1])
    raise ValueError(kind)


def _garbage(ll, mask, L):
    """Fill what the kernels must ignore (unobserved steps, padding) with NaN and inf."""
    ll = ll.copy()
    ll[~mask] = np.nan
    ll[~mask, 0] = np.inf
    ll[L:] = np.nan
    return ll


def _check_viterbi(params, ll, mask, L, censored, res, expected_log_prob, rtol):
    states = np.asarray(res.states)
    assert states.dtype == np.int32
    assert np.all(states[L:] == -1)
    np.testing.assert_allclose(float(res.log_prob), expected_log_prob, rtol=rtol, atol=rtol)
    segs = ref.segments_of(states[:L])
    assert sum(d for _, d in segs) == L
    assert all(1 <= d <= params.log_dur.shape[1] for _, d in segs)
    used = np.where(mask[:L, None], np.nan_to_num(ll[:L], nan=0.0, posinf=0.0), 0.0)
    attained = ref.segmentation_logprob(params, used, segs, censored)
    np.testing.assert_allclose(attained, expected_log_prob, rtol=rtol, atol=rtol)


# ----------------------------------------------------------------------------------------------
# brute force

@pytest.mark.parametrize("censored", [False, True])
@pytest.mark.parametrize("mask_kind", ["all", "random", "first_last"])
@pytest.mark.parametrize("L", [7, 5])
def test_matches_brute_force(x64, censored, mask_kind, L, layout):
    rng = np.random.default_rng(100 * L + 10 * censored + len(mask_kind))
    T, K, D = 7, 3, 3
    params = _params(rng, K, D)
    mask = _mask(mask_kind, T, L, rng)
    ll = _garbage(rng.normal(size=(T, K)) * 2, mask, L)
    bf = ref.brute_force(params, ll, mask, L, censored)
    assert np.isfinite(bf["log_likelihood"])

    fw = hsmm.forward(params, ll, mask, L, censored, layout=layout)
    po = hsmm.posterior(params, ll, mask, L, censored)
    vi = hsmm.viterbi(params, ll, mask, L, censored, layout=layout)
    tol = dict(rtol=1e-9, atol=1e-9)
    assert_trees_close({f: getattr(fw, f) for f in FORWARD_FIELDS}, {f: bf[f] for f in FORWARD_FIELDS}, **tol)
    assert_trees_close({f: getattr(po, f) for f in POSTERIOR_FIELDS}, {f: bf[f] for f in POSTERIOR_FIELDS}, **tol)
    _check_viterbi(params, ll, mask, L, censored, vi, bf["viterbi_log_prob"], 1e-9)
    # The spec's identities: the censored likelihood is logsumexp_k of the last occupancy row,
    # and alpha / occupancy do not depend on `censored`.
    np.testing.assert_allclose(logsumexp(np.asarray(fw.log_occupancy)[L - 1]),
                               ref.brute_force(params, ll, mask, L, True)["log_likelihood"], rtol=1e-9)
    other = hsmm.forward(params, ll, mask, L, not censored, layout=layout)
    assert_trees_close(other.log_alpha, fw.log_alpha, rtol=0, atol=0)
    assert_trees_close(other.log_occupancy, fw.log_occupancy, rtol=0, atol=0)


@pytest.mark.parametrize("K,D,T", [(2, 1, 5), (3, 5, 4), (1, 4, 4)])
def test_brute_force_edge_sizes(x64, K, D, T, layout):
    """D = 1 (a forced alternation), D > T (also censored), a single state (one segment)."""
    rng = np.random.default_rng(K * 100 + D * 10 + T)
    params = _params(rng, K, D, zeros=False)
    ll = rng.normal(size=(T, K))
    mask = np.ones(T, bool)
    for censored in (False, True) if D > T else (False,):
        bf = ref.brute_force(params, ll, mask, T, censored)
        fw = hsmm.forward(params, ll, censored=censored, layout=layout)
        po = hsmm.posterior(params, ll, censored=censored)
        assert_trees_close({f: getattr(fw, f) for f in FORWARD_FIELDS}, {f: bf[f] for f in FORWARD_FIELDS},
                           rtol=1e-9, atol=1e-9)
        assert_trees_close({f: getattr(po, f) for f in POSTERIOR_FIELDS}, {f: bf[f] for f in POSTERIOR_FIELDS},
                           rtol=1e-9, atol=1e-9)
        _check_viterbi(params, ll, mask, T, censored,
                       hsmm.viterbi(params, ll, censored=censored, layout=layout), bf["viterbi_log_prob"], 1e-9)


def test_brute_force_float32(layout):
    rng = np.random.default_rng(7)
    T, K, D, L = 7, 3, 3, 6
    params = _params(rng, K, D, np.float32)
    mask = _mask("random", T, L, rng)
    ll = _garbage((rng.normal(size=(T, K)) * 2).astype(np.float32), mask, L)
    bf = ref.brute_force(params, ll, mask, L, False)
    fw = hsmm.forward(params, ll, mask, L, layout=layout)
    po = hsmm.posterior(params, ll, mask, L)
    assert fw.log_alpha.dtype == jnp.float32 and po.log_gamma.dtype == jnp.float32
    assert_trees_close({f: getattr(fw, f) for f in FORWARD_FIELDS}, {f: bf[f] for f in FORWARD_FIELDS},
                       rtol=1e-5, atol=1e-5)
    assert_trees_close({f: getattr(po, f) for f in POSTERIOR_FIELDS}, {f: bf[f] for f in POSTERIOR_FIELDS},
                       rtol=1e-5, atol=1e-5)
    _check_viterbi(params, ll, mask, L, False, hsmm.viterbi(params, ll, mask, L, layout=layout),
                   bf["viterbi_log_prob"], 1e-5)


# ----------------------------------------------------------------------------------------------
# -inf handling

def test_zero_probability_parameters_give_no_nan(x64, layout):
    """-inf rows of log_trans, zero initial and zero duration probabilities; a finite diagonal
    given under jit (no value checks there) is ignored as the spec says."""
    rng = np.random.default_rng(3)
    T, K, D = 6, 4, 3
    params = _params(rng, K, D)
    lt = np.asarray(params.log_trans).copy()
    lt[1] = -np.inf  # a second state without successor
    params = params._replace(log_trans=lt)
    ll = rng.normal(size=(T, K))
    bf = ref.brute_force(params, ll)
    fw, po = hsmm.forward(params, ll, layout=layout), hsmm.posterior(params, ll)
    assert_trees_close({f: getattr(fw, f) for f in FORWARD_FIELDS}, {f: bf[f] for f in FORWARD_FIELDS},
                       rtol=1e-9, atol=1e-9)
    assert_trees_close({f: getattr(po, f) for f in POSTERIOR_FIELDS}, {f: bf[f] for f in POSTERIOR_FIELDS},
                       rtol=1e-9, atol=1e-9)
    finite_diag = params._replace(log_trans=np.where(np.eye(K, dtype=bool), 0.0, lt))
    jitted = jax.jit(lambda p, x: (hsmm.forward(p, x, layout=layout), hsmm.posterior(p, x),
                                   hsmm.viterbi(p, x, layout=layout)))
    out = jitted(finite_diag, ll)
    assert_trees_close(out, (fw, po, hsmm.viterbi(params, ll, layout=layout)), rtol=1e-12, atol=1e-12)


def test_impossible_sequence_is_minus_inf_without_nan(x64, layout):
    """Two states, D = 1, the first segment is in state 1 (pi_0 = 0), which has no successor:
    no segmentation of T = 4 steps has probability > 0."""
    params = HSMMParams(np.array([-np.inf, 0.0]), np.array([[-np.inf, 0.0], [-np.inf, -np.inf]]), np.zeros((2, 1)))
    ll = np.zeros((4, 2))
    assert not np.isfinite(ref.brute_force(params, ll)["log_likelihood"])
    for censored in (False, True):
        fw = hsmm.forward(params, ll, censored=censored, layout=layout)
        po = hsmm.posterior(params, ll, censored=censored)
        vi = hsmm.viterbi(params, ll, censored=censored, layout=layout)
        for leaf in jax.tree_util.tree_leaves((fw, po, vi)):
            assert not np.isnan(np.asarray(leaf)).any()
        assert fw.log_likelihood == -np.inf and po.log_likelihood == -np.inf and vi.log_prob == -np.inf
        assert np.all(np.asarray(po.log_gamma) == -np.inf)


def test_minus_inf_emissions_at_observed_steps(x64, layout):
    """log b = -inf (a zero likelihood) at observed steps is allowed and means probability 0."""
    rng = np.random.default_rng(11)
    T, K, D = 6, 3, 3
    params = _params(rng, K, D, zeros=False)
    ll = rng.normal(size=(T, K))
    ll[2, 1] = ll[4, 0] = -np.inf
    bf = ref.brute_force(params, ll)
    po = hsmm.posterior(params, ll)
    assert_trees_close({f: getattr(po, f) for f in POSTERIOR_FIELDS}, {f: bf[f] for f in POSTERIOR_FIELDS},
                       rtol=1e-9, atol=1e-9)
    assert np.asarray(po.log_gamma)[2, 1] == -np.inf
    fw = hsmm.forward(params, ll, layout=layout)
    assert_trees_close({f: getattr(fw, f) for f in FORWARD_FIELDS}, {f: bf[f] for f in FORWARD_FIELDS},
                       rtol=1e-9, atol=1e-9)
    mask = np.ones(T, bool)
    _check_viterbi(params, ll, mask, T, False, hsmm.viterbi(params, ll, layout=layout), bf["viterbi_log_prob"],
                   1e-9)


def test_minus_inf_emissions_medium_size(x64, layout):
    """-inf emissions scattered over T = 200 (segments of D = 40 cut short, in several chunks of
    the ring layout): forward and Viterbi agree with the explicit recursion."""
    rng = np.random.default_rng(12)
    T, K, D = 200, 10, 40
    params = _params(rng, K, D)
    ll = rng.normal(size=(T, K)) * 3
    ll[rng.random((T, K)) < 0.05] = -np.inf
    mask = np.ones(T, bool)
    fr = ref.forward_ref(params, ll, mask, T, False)
    vr = ref.viterbi_ref(params, ll, mask, T, False)
    fw = hsmm.forward(params, ll, layout=layout)
    assert np.isfinite(fr["log_likelihood"])
    assert_trees_close({f: getattr(fw, f) for f in FORWARD_FIELDS}, {f: fr[f] for f in FORWARD_FIELDS},
                       rtol=1e-8, atol=1e-8)
    _check_viterbi(params, ll, mask, T, False, hsmm.viterbi(params, ll, layout=layout), vr["log_prob"], 1e-9)


# ----------------------------------------------------------------------------------------------
# explicit recursion at medium size

@pytest.mark.parametrize("censored,mask_kind,L", [(False, "random", 200), (True, "all", 173),
                                                  (False, "first_last", 150)])
def test_matches_explicit_recursion(x64, censored, mask_kind, L, layout):
    rng = np.random.default_rng(L)
    T, K, D = 200, 10, 40
    params = _params(rng, K, D)
    mask = _mask(mask_kind, T, L, rng)
    ll = _garbage(rng.normal(size=(T, K)) * 3, mask, L)
    fr = ref.forward_ref(params, ll, mask, L, censored)
    pr = ref.posterior_ref(params, ll, mask, L, censored)
    vr = ref.viterbi_ref(params, ll, mask, L, censored)
    fw = hsmm.forward(params, ll, mask, L, censored, layout=layout)
    po = hsmm.posterior(params, ll, mask, L, censored)
    vi = hsmm.viterbi(params, ll, mask, L, censored, layout=layout)
    tol = dict(rtol=1e-8, atol=1e-8)
    assert_trees_close({f: getattr(fw, f) for f in FORWARD_FIELDS}, {f: fr[f] for f in FORWARD_FIELDS}, **tol)
    assert_trees_close({f: getattr(po, f) for f in POSTERIOR_FIELDS}, {f: pr[f] for f in POSTERIOR_FIELDS}, **tol)
    np.testing.assert_allclose(float(vi.log_prob), vr["log_prob"], rtol=1e-10)
    used = np.where(mask[:L, None], np.nan_to_num(ll[:L], nan=0.0, posinf=0.0), 0.0)
    attained = ref.segmentation_logprob(params, used, ref.segments_of(np.asarray(vi.states)), censored)
    np.testing.assert_allclose(attained, vr["log_prob"], rtol=1e-10)
    # gamma is summed from segment posteriors, not normalised afterwards: its rows must sum to 1
    np.testing.assert_allclose(logsumexp(np.asarray(po.log_gamma)[:L], axis=1), 0.0, atol=1e-10)
    # float32 against the float64 reference
    p32 = HSMMParams(*(np.asarray(x, np.float32) for x in params))
    po32 = jax.jit(hsmm.posterior, static_argnames="censored")(p32, ll.astype(np.float32), mask, L, censored)
    g32, g64 = np.exp(np.asarray(po32.log_gamma, np.float64)), np.exp(pr["log_gamma"])
    assert np.max(np.abs(g32 - g64)) < 1e-4
    assert abs(float(po32.log_likelihood) - pr["log_likelihood"]) < 1e-5 * abs(pr["log_likelihood"]) + 1e-3


def test_modified_viterbi_left_right_chain(layout):
    """Only the start and the goal observed: a left-right chain must be traversed in order, with
    durations that maximise prod p_k(d_k) (checked by enumerating the duration splits)."""
    K, D, L = 4, 12, 20
    mu, sigma = np.array([3.0, 6.0, 4.0, 5.0]), np.array([1.0, 2.0, 1.0, 1.5])
    log_dur = np.asarray(hsmm.duration_logpmf(mu, sigma, D), np.float64)
    lt = np.full((K, K), -np.inf)
    for k in range(K - 1):
        lt[k, k + 1] = 0.0
    params = HSMMParams(np.where(np.arange(K) == 0, 0.0, -np.inf), lt, log_dur)
    ll = np.full((L, K), np.nan)
    ll[0] = [0.0, -30.0, -30.0, -30.0]  # start: state 0
    ll[L - 1] = [-30.0, -30.0, -30.0, 0.0]  # goal: state 3
    mask = np.isin(np.arange(L), [0, L - 1])
    vi = hsmm.viterbi(params, ll, mask, layout=layout)
    best, best_split = -np.inf, None
    for d in np.ndindex(D, D, D):
        d4 = L - (np.array(d) + 1).sum()
        if 1 <= d4 <= D:
            split = [*(np.array(d) + 1), d4]
            lp = sum(log_dur[k, s - 1] for k, s in enumerate(split))
            if lp > best:
                best, best_split = lp, split
    expected = np.repeat(np.arange(K), best_split)
    np.testing.assert_array_equal(np.asarray(vi.states), expected)
    np.testing.assert_allclose(float(vi.log_prob), best, rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# batching, tracing, gradients

def test_vmap_over_padded_batch_equals_single_calls(layout):
    rng = np.random.default_rng(5)
    T, K, D = 7, 3, 3  # the sizes of test_brute_force_float32, whose single-call kernels are compiled
    params = _params(rng, K, D, np.float32)
    lengths = np.array([7, 5, 2], np.int32)
    masks = np.stack([_mask(kind, T, L, rng) for kind, L in zip(["all", "random", "first_last"], lengths)])
    lls = np.stack([_garbage(rng.normal(size=(T, K)).astype(np.float32), m, L) for m, L in zip(masks, lengths)])
    for censored in (False, True):
        def run(x, m, n):
            if censored:  # one kernel suffices to check that `censored` survives vmap
                return hsmm.posterior(params, x, m, n, censored)
            return (hsmm.forward(params, x, m, n, censored, layout=layout),
                    hsmm.posterior(params, x, m, n, censored),
                    hsmm.viterbi(params, x, m, n, censored, layout=layout))

        batched = jax.vmap(run)(lls, masks, lengths)
        for b in range(len(lengths)):
            single = run(lls[b], masks[b], int(lengths[b]))
            assert_trees_close(jax.tree_util.tree_map(lambda a: a[b], batched), single, rtol=1e-5, atol=1e-5)


def test_traced_length_under_jit(layout):
    rng = np.random.default_rng(8)
    params = _params(rng, 3, 4, np.float32)
    ll = rng.normal(size=(9, 3)).astype(np.float32)
    f = jax.jit(lambda x, n: hsmm.forward(params, x, length=n, layout=layout).log_likelihood)
    for n in (9, 4, 1):
        np.testing.assert_allclose(float(f(ll, n)), ref.forward_ref(params, ll, length=n)["log_likelihood"],
                                   rtol=1e-5)


def test_gradient_matches_finite_differences(x64, layout):
    """jax.grad of the log-likelihood (through the scan) equals central differences, and stays
    finite with -inf parameters and NaN in the ignored parts of log_lik."""
    rng = np.random.default_rng(21)
    T, K, D, L = 12, 3, 4, 10
    params = _params(rng, K, D)
    mask = _mask("random", T, L, rng)
    ll = _garbage(rng.normal(size=(T, K)), mask, L)
    for censored in (False, True):
        f = jax.jit(lambda p, x: hsmm.forward(p, x, mask, L, censored, layout=layout).log_likelihood)
        grads = jax.grad(f, argnums=(0, 1))(params, ll)
        for g in jax.tree_util.tree_leaves(grads):
            assert np.all(np.isfinite(np.asarray(g)))
        assert np.all(np.asarray(grads[1])[~mask] == 0) and np.all(np.asarray(grads[1])[L:] == 0)
        # directional derivatives along random directions over the finite entries
        args = (params, np.where(np.isfinite(ll), ll, 0.0))
        for i in range(2):
            dirs = jax.tree_util.tree_map(lambda a: np.where(np.isfinite(a), rng.normal(size=np.shape(a)), 0.0), args)
            h = 1e-6
            plus = jax.tree_util.tree_map(lambda a, d: np.where(np.isfinite(a), a + h * d, a), args, dirs)
            minus = jax.tree_util.tree_map(lambda a, d: np.where(np.isfinite(a), a - h * d, a), args, dirs)
            fd = (float(f(*plus)) - float(f(*minus))) / (2 * h)
            an = sum(float(np.sum(np.asarray(g) * d)) for g, d in
                     zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(dirs)))
            np.testing.assert_allclose(an, fd, rtol=1e-6, atol=1e-8)


# ----------------------------------------------------------------------------------------------
# stability

def _sample_hsmm(rng, log_init, log_trans, log_dur, T):
    K, D = log_dur.shape
    states, k = [], rng.choice(K, p=np.exp(log_init))
    while len(states) < T:
        d = rng.choice(D, p=np.exp(log_dur[k])) + 1
        states += [k] * d
        k = rng.choice(K, p=np.exp(log_trans[k]))
    return np.array(states[:T])


def test_stability_long_sequence_float32(layout):
    """T = 10,000, K = 50, float32: finite results, gamma rows sum to 1, and the float32
    log-likelihood, filtered occupancy and last smoothed marginal agree with a float64 run (no
    precision lost as T grows)."""
    rng = np.random.default_rng(0)
    T, K, D = 10_000, 50, 30
    params = _params(rng, K, D, zeros=False)
    states = _sample_hsmm(rng, *params, T)
    centres = rng.normal(size=K) * 3
    x = centres[states] + rng.normal(size=T)
    ll64 = -0.5 * (x[:, None] - centres[None, :]) ** 2 - 0.5 * np.log(2 * np.pi)
    p32 = HSMMParams(*(np.asarray(a, np.float32) for a in params))
    ll32 = ll64.astype(np.float32)
    fw = hsmm.forward(p32, ll32, layout=layout)
    po = hsmm.posterior(p32, ll32)
    vi = hsmm.viterbi(p32, ll32, layout=layout)
    assert np.isfinite(float(fw.log_likelihood)) and np.isfinite(float(vi.log_prob))
    assert not np.isnan(np.asarray(fw.log_occupancy)).any() and not np.isnan(np.asarray(po.log_gamma)).any()
    np.testing.assert_allclose(logsumexp(np.asarray(po.log_gamma, np.float64), axis=1), 0.0, atol=1e-3)
    occ = np.asarray(fw.log_occupancy, np.float64)
    assert np.all(np.isfinite(logsumexp(occ, axis=1)))
    with enable_x64():
        fw64 = hsmm.forward(params, ll64, layout=layout)
        ll_ref = float(fw64.log_likelihood)
        occ_ref = np.asarray(fw64.log_occupancy)
        alpha_last = np.asarray(fw64.log_alpha)[-1]
    assert abs(float(fw.log_likelihood) - ll_ref) < 1e-5 * abs(ll_ref)
    assert abs(float(po.log_likelihood) - ll_ref) < 1e-5 * abs(ll_ref)
    # at the last step (complete ending) the smoothed marginal is alpha_{T-1} normalised (float64)
    np.testing.assert_allclose(np.exp(np.asarray(po.log_gamma, np.float64)[-1]),
                               np.exp(alpha_last - logsumexp(alpha_last)), atol=1e-4)
    filt = np.exp(occ - logsumexp(occ, axis=1, keepdims=True))
    filt_ref = np.exp(occ_ref - logsumexp(occ_ref, axis=1, keepdims=True))
    assert np.max(np.abs(filt - filt_ref)) < 1e-3
    s = np.asarray(vi.states)
    assert s.min() >= 0 and s.max() < K
    assert all(1 <= d <= D for _, d in ref.segments_of(s))
    # the decoded segmentation attains log_prob, which is at least that of the generating one
    attained = ref.segmentation_logprob(params, ll64, ref.segments_of(s), False)
    assert abs(attained - float(vi.log_prob)) < 1e-5 * abs(attained)
    true_lp = ref.segmentation_logprob(params, ll64, ref.segments_of(states), False)
    assert float(vi.log_prob) >= true_lp - 1e-5 * abs(true_lp)


# ----------------------------------------------------------------------------------------------
# durations

def test_duration_logpmf_matches_normalised_gaussian(x64):
    mu, sigma, D = np.array([3.0, 10.0, 1.5]), np.array([1.0, 4.0, 0.5]), 12
    got = np.asarray(hsmm.duration_logpmf(mu, sigma, D))
    pdf = norm.pdf(np.arange(1, D + 1)[None, :], mu[:, None], sigma[:, None])
    np.testing.assert_allclose(np.exp(got), pdf / pdf.sum(1, keepdims=True), rtol=1e-10)


def test_duration_logpmf_far_outside_support():
    """mu far outside 1..D (the Gaussian pdf underflows to 0 everywhere): still finite and
    normalised, with log-ratios of neighbours as in closed form, -((d+1-mu)^2-(d-mu)^2)/(2 s^2)."""
    mu, sigma, D = np.array([500.0, -300.0]), np.array([2.0, 3.0]), 8
    got = np.asarray(hsmm.duration_logpmf(mu, sigma, D), np.float64)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(logsumexp(got, axis=1), 0.0, atol=1e-5)
    d = np.arange(1, D)
    ratio = -((d[None] + 1 - mu[:, None]) ** 2 - (d[None] - mu[:, None]) ** 2) / (2 * sigma[:, None] ** 2)
    np.testing.assert_allclose(np.diff(got, axis=1), ratio, rtol=1e-4)


@pytest.mark.parametrize("args,match", [
    ((np.array([1.0]), np.array([0.0]), 5), "sigma"),
    ((np.array([1.0]), np.array([1.0]), 0), "D"),
    ((np.array([1.0, 2.0]), np.array([1.0]), 5), "sigma"),
])
def test_duration_logpmf_rejects_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        hsmm.duration_logpmf(*args)


# ----------------------------------------------------------------------------------------------
# validation

def _valid(K=3, D=4, T=6):
    rng = np.random.default_rng(1)
    return _params(rng, K, D, np.float32), rng.normal(size=(T, K)).astype(np.float32)


def _bad_cases():
    p, ll = _valid()
    K, D, T = 3, 4, 6
    unnorm_init = p._replace(log_init=p.log_init + 0.1)
    lt = np.asarray(p.log_trans).copy()
    lt[0, 1] += 0.5
    ld = np.asarray(p.log_dur).copy()
    ld[2] -= 1.0
    diag = np.asarray(p.log_trans).copy()
    diag[1, 1] = -3.0
    nan_ll = ll.copy()
    nan_ll[2, 0] = np.nan
    return [
        ("K mismatch", (p, ll[:, :2]), {}, "K"),
        ("D < 1", (p._replace(log_dur=np.zeros((K, 0), np.float32)), ll), {}, "D >= 1"),
        ("mask length", (p, ll), {"mask": np.ones(T + 1, bool)}, "mask"),
        ("mask dtype", (p, ll), {"mask": np.ones(T)}, "mask"),
        ("length > T", (p, ll), {"length": T + 1}, "length"),
        ("length < 1", (p, ll), {"length": 0}, "length"),
        ("length float", (p, ll), {"length": 2.5}, "length"),
        ("init not normalised", (unnorm_init, ll), {}, "log_init"),
        ("trans row not normalised", (p._replace(log_trans=lt), ll), {}, "log_trans"),
        ("dur row not normalised", (p._replace(log_dur=ld), ll), {}, "log_dur"),
        ("finite diagonal", (p._replace(log_trans=diag), ll), {}, "diagonal"),
        ("NaN observed", (p, nan_ll), {}, "log_lik"),
        ("log_lik rank", (p, ll[:, 0]), {}, "log_lik"),
        ("not params", ((p.log_init, p.log_trans), ll), {}, "params"),
        ("empty sequence", (p, ll[:0]), {}, "log_lik"),
    ]


@pytest.mark.parametrize("fn", [hsmm.forward, hsmm.viterbi, hsmm.posterior], ids=["forward", "viterbi", "posterior"])
@pytest.mark.parametrize("case", _bad_cases(), ids=lambda c: c[0])
def test_bad_input_raises_value_error(fn, case):
    _, args, kwargs, match = case
    with pytest.raises(ValueError, match=match):
        fn(*args, **kwargs)


def test_nan_where_ignored_is_accepted():
    p, ll = _valid()
    mask = np.ones(6, bool)
    mask[2] = False
    ll = ll.copy()
    ll[2] = np.nan
    ll[5] = np.nan
    out = hsmm.posterior(p, ll, mask, length=5)
    assert np.isfinite(float(out.log_likelihood))


# ----------------------------------------------------------------------------------------------
# the benchmark's baselines and GPU path (at CPU-sized problems)

def test_benchmark_baselines_and_batched_suite_run():
    from experiments import bench_hsmm

    params, ll = bench_hsmm.make_problem(40, 4, 8)
    alpha, occ, loglik = bench_hsmm.numpy_forward_vectorised(params, ll)
    fr = ref.forward_ref(params, ll)
    np.testing.assert_allclose(alpha, fr["log_alpha"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(occ, fr["log_occupancy"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(loglik, fr["log_likelihood"], rtol=1e-12)
    saved = []
    records = bench_hsmm.run_gpu(n_runs=2, size=(16, 3, 4), batches_by_kernel={"viterbi": (3,)}, ceiling_n=1 << 12,
                                 layout_batches=(2,), unrolls=(1,), on_record=lambda r: saved.append(len(r)))
    assert [r["sizes"]["B"] for r in records] == [3, 2, 2, 2, 2, 2, 2, 2]
    # the window product is a forward layout only (a Viterbi runs it as "blocked")
    assert [r["name"] for r in records[1:]] == (
        [f"forward {lay} layout, unroll 1" for lay in ("shifted", "ring", "blocked", "blocked_product")]
        + [f"viterbi {lay} layout, unroll 1" for lay in ("shifted", "ring", "blocked")])
    assert saved == [1, 2, 3, 4, 5, 6, 7, 8]
    for r in records:
        assert "error" not in r and r["sequences_per_s"] > 0 and r["flops"] > 0 and r["bytes_floor"] > 0


def test_auto_layout_matches_every_layout(x64):
    """The default layout ("auto", chosen per platform when lowered) gives the results of every
    explicit layout, also under vmap and in gradients."""
    rng = np.random.default_rng(31)
    T, K, D = 30, 4, 6
    params = _params(rng, K, D)
    lls = rng.normal(size=(3, T, K))
    lengths = np.array([30, 17, 9], np.int32)
    masks = np.ones((3, T), bool)
    out = {}
    for layout in ("auto",) + EXPLICIT_LAYOUTS:
        fw = jax.vmap(lambda x, m, n, lay=layout: hsmm.forward(params, x, m, n, layout=lay))(lls, masks, lengths)
        vi = jax.vmap(lambda x, m, n, lay=layout: hsmm.viterbi(params, x, m, n, layout=lay))(lls, masks, lengths)
        g = jax.grad(lambda x, lay=layout: hsmm.forward(params, x, masks[0], 30, True, layout=lay).log_likelihood)(
            lls[0])
        out[layout] = (fw, vi, g)
    assert_trees_close(hsmm.forward(params, lls[0]), hsmm.forward(params, lls[0], layout="auto"), rtol=0)  # default
    for layout in EXPLICIT_LAYOUTS:
        assert_trees_close(out["auto"], out[layout], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("fn", [hsmm.forward, hsmm.viterbi], ids=["forward", "viterbi"])
@pytest.mark.parametrize("bad", ["Ring", "", None, 1])
def test_unknown_layout_is_a_value_error_naming_it(fn, bad):
    p, ll = _valid()
    with pytest.raises(ValueError, match=r"layout: expected one of \('auto', 'shifted', 'ring', 'blocked', 'blocked_product'\)"):
        fn(p, ll, layout=bad)
