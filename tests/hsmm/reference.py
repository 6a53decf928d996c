"""Independent numpy references for the HSMM kernels (float64, straight from hsmm/SPEC.md).

* `brute_force`: enumerates every segmentation of a tiny sequence and sums / maximises P.
* `forward_ref`, `posterior_ref`, `viterbi_ref`: the explicit O(T K D) recursions over segment
  starts and ends (Python loops over t and d, numpy over k), with emission products taken from
  float64 prefix sums. They share nothing with the jitted kernels (no in-progress messages,
  no scaling).
"""

from __future__ import annotations

import itertools
import warnings

import numpy as np
from scipy.special import logsumexp

NEG = -np.inf


def random_params(rng: np.random.Generator, K: int, D: int, *, zeros: bool = True):
    """Random normalised log-parameters (numpy float64); with `zeros`, some are exactly 0:
    state 0 cannot start, the last state has no successor, and some durations are impossible."""
    init = rng.dirichlet(np.ones(K))
    trans = rng.dirichlet(np.ones(K - 1), size=K) if K > 1 else np.zeros((K, 0))
    full = np.zeros((K, K))
    for h in range(K):
        full[h, [k for k in range(K) if k != h]] = trans[h]
    dur = rng.dirichlet(np.ones(D), size=K)
    if zeros:
        if K > 1:
            init[0] = 0.0
            init /= init.sum()
            full[K - 1] = 0.0
        if D > 1:
            dur[0, 0] = 0.0
            dur[0] /= dur[0].sum()
        if D > 2 and K > 1:
            dur[1, D - 1] = 0.0
            dur[1] /= dur[1].sum()
    with np.errstate(divide="ignore"):
        return np.log(init), np.log(full), np.log(dur)


def _lse(x, axis=None):
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        return logsumexp(x, axis=axis)


def _clean(log_trans):
    A = np.array(log_trans, np.float64)
    np.fill_diagonal(A, NEG)
    return A


def _used_lik(log_lik, mask, length):
    ll = np.asarray(log_lik, np.float64)[:length]
    m = np.ones(length, bool) if mask is None else np.asarray(mask, bool)[:length]
    return np.where(m[:, None], np.nan_to_num(ll, nan=0.0, posinf=0.0, neginf=NEG), 0.0)


def log_survival(log_dur):
    return np.stack([_lse(log_dur[:, d:], axis=1) for d in range(log_dur.shape[1])], axis=1)


# ----------------------------------------------------------------------------------------------
# brute force

def segmentations(n: int, K: int, D: int):
    """Every list of (state, duration) with durations 1..D summing to n, no repeated state."""
    def compositions(m):
        if m == 0:
            yield ()
            return
        for d in range(1, min(D, m) + 1):
            for rest in compositions(m - d):
                yield (d,) + rest

    for durs in compositions(n):
        for states in itertools.product(range(K), repeat=len(durs)):
            if all(a != b for a, b in zip(states, states[1:])):
                yield list(zip(states, durs))


def _scorer(params, censored):
    log_init, log_trans, log_dur = (np.asarray(p, np.float64) for p in params)
    A = _clean(log_trans)
    logS = log_survival(log_dur)

    def score(ll, segs):
        total, t = 0.0, 0
        for i, (k, d) in enumerate(segs):
            total += log_init[k] if i == 0 else A[segs[i - 1][0], k]
            last = i == len(segs) - 1
            total += logS[k, d - 1] if (censored and last) else log_dur[k, d - 1]
            total += ll[t:t + d, k].sum()
            t += d
        return total

    return score


def segmentation_logprob(params, ll, segs, censored):
    """log P of one segmentation of steps 0..len(ll)-1 (ll already masked, float64)."""
    return _scorer(params, censored)(np.asarray(ll, np.float64), segs)


def states_of(segs, T):
    s = np.full(T, -1, np.int64)
    t = 0
    for k, d in segs:
        s[t:t + d] = k
        t += d
    return s


def segments_of(states):
    """Runs of a state sequence (stops at the first -1)."""
    segs = []
    for k in states:
        if k < 0:
            break
        if segs and segs[-1][0] == k:
            segs[-1] = (k, segs[-1][1] + 1)
        else:
            segs.append((int(k), 1))
    return segs


def brute_force(params, log_lik, mask=None, length=None, censored=False):
    """Every field of forward, posterior and viterbi by enumeration. Returns a dict."""
    params = tuple(np.asarray(p, np.float64) for p in params)
    log_init, log_trans, log_dur = params
    T, K = np.asarray(log_lik).shape
    D = log_dur.shape[1]
    L = T if length is None else int(length)
    ll = _used_lik(log_lik, mask, L)

    alpha = np.full((T, K), NEG)
    occ = np.full((T, K), NEG)
    for t in range(L):
        for censor, out in ((False, alpha), (True, occ)):
            score = _scorer(params, censor)
            vals = [[] for _ in range(K)]
            for segs in segmentations(t + 1, K, D):
                vals[segs[-1][0]].append(score(ll[:t + 1], segs))
            out[t] = [_lse(np.array(v)) if v else NEG for v in vals]

    all_segs = list(segmentations(L, K, D))
    score = _scorer(params, censored)
    lp = np.array([score(ll, s) for s in all_segs])
    Z = _lse(lp)
    w = np.exp(lp - Z) if np.isfinite(Z) else np.zeros_like(lp)
    gamma = np.zeros((T, K))
    trans = np.zeros((K, K))
    dur = np.zeros((K, D))
    init = np.zeros(K)
    with np.errstate(divide="ignore", invalid="ignore"):
        S = np.exp(log_survival(log_dur))
        p = np.exp(log_dur)
    for wi, segs in zip(w, all_segs):
        if wi == 0.0:
            continue
        s = states_of(segs, L)
        gamma[np.arange(L), s] += wi
        init[segs[0][0]] += wi
        for (h, _), (k, _) in zip(segs, segs[1:]):
            trans[h, k] += wi
        for i, (k, d) in enumerate(segs):
            if censored and i == len(segs) - 1:
                dur[k, d - 1:] += wi * p[k, d - 1:] / S[k, d - 1]
            else:
                dur[k, d - 1] += wi
    best = int(np.argmax(lp))
    with np.errstate(divide="ignore"):
        lg = np.log(gamma)
        lg[L:] = NEG
        return dict(
            log_alpha=alpha, log_occupancy=occ, log_likelihood=Z,
            log_gamma=lg, log_trans_counts=np.log(trans), log_dur_counts=np.log(dur),
            log_init_counts=np.log(init),
            viterbi_log_prob=lp[best], viterbi_states=states_of(all_segs[best], T),
        )


# ----------------------------------------------------------------------------------------------
# explicit O(T K D) recursions

def _setup(params, log_lik, mask, length):
    log_init, log_trans, log_dur = (np.asarray(p, np.float64) for p in params)
    T, K = np.asarray(log_lik).shape
    L = T if length is None else int(length)
    ll = _used_lik(log_lik, mask, L)
    dead = ll == -np.inf
    C = np.concatenate([np.zeros((1, K)), np.cumsum(np.where(dead, 0.0, ll), axis=0)])  # sum_{u<t} ll[u]
    N = np.concatenate([np.zeros((1, K)), np.cumsum(dead, axis=0)])  # #(-inf) before t

    def seg(a, b):
        """[K] sum_{u=a..b-1} ll[u] (-inf where any term is -inf)."""
        return np.where(N[b] > N[a], -np.inf, C[b] - C[a])

    if not dead.any():  # the plain prefix-sum difference (as fast as the recursion can be)
        seg = lambda a, b: C[b] - C[a]  # noqa: E731

    return log_init, _clean(log_trans), log_dur, log_survival(log_dur), seg, T, K, L


def forward_ref(params, log_lik, mask=None, length=None, censored=False):
    """alpha, occupancy, start and log-likelihood by the definition of the spec."""
    log_init, A, logp, logS, seg, T, K, L = _setup(params, log_lik, mask, length)
    D = logp.shape[1]
    start = np.full((T, K), NEG)
    alpha = np.full((T, K), NEG)
    occ = np.full((T, K), NEG)
    start[0] = log_init
    for t in range(L):
        ta, to = [], []
        for d in range(1, min(D, t + 1) + 1):
            s = t - d + 1
            m = start[s] + seg(s, t + 1)
            ta.append(m + logp[:, d - 1])
            to.append(m + logS[:, d - 1])
        alpha[t] = _lse(np.array(ta), axis=0)
        occ[t] = _lse(np.array(to), axis=0)
        if t + 1 < L:
            start[t + 1] = _lse(alpha[t][:, None] + A, axis=0)
    Z = _lse(occ[L - 1] if censored else alpha[L - 1])
    return dict(log_alpha=alpha, log_occupancy=occ, log_likelihood=Z, start=start)


def posterior_ref(params, log_lik, mask=None, length=None, censored=False):
    """Forward-backward over explicit segments (start s, duration d, end e = s + d - 1)."""
    log_init, A, logp, logS, seg, T, K, L = _setup(params, log_lik, mask, length)
    D = logp.shape[1]
    fw = forward_ref(params, log_lik, mask, length, censored)
    start, alpha, Z = fw["start"], fw["log_alpha"], fw["log_likelihood"]

    def dur_factor(d, e):
        return logS[:, d - 1] if (censored and e == L - 1) else logp[:, d - 1]

    beta = np.full((T, K), NEG)
    bstart = np.full((T, K), NEG)
    beta[L - 1] = 0.0
    for s in reversed(range(L)):
        terms = [dur_factor(d, s + d - 1) + seg(s, s + d) + beta[s + d - 1]
                 for d in range(1, min(D, L - s) + 1)]
        bstart[s] = _lse(np.array(terms), axis=0)
        if s >= 1:
            beta[s - 1] = _lse(A + bstart[s][None, :], axis=1)

    gamma = np.full((T, K), NEG)
    dur = np.full((K, D), NEG)
    for s in range(L):
        for d in range(1, min(D, L - s) + 1):
            e = s + d - 1
            xi = start[s] + dur_factor(d, e) + seg(s, e + 1) + beta[e] - Z
            gamma[s:e + 1] = np.logaddexp(gamma[s:e + 1], xi[None, :])
            if censored and e == L - 1:
                spread = start[s] + seg(s, e + 1) - Z  # times p_k(d') for d' >= d
                dur[:, d - 1:] = np.logaddexp(dur[:, d - 1:], spread[:, None] + logp[:, d - 1:])
            else:
                dur[:, d - 1] = np.logaddexp(dur[:, d - 1], xi)
    trans = np.full((K, K), NEG)
    for s in range(1, L):
        trans = np.logaddexp(trans, alpha[s - 1][:, None] + A + bstart[s][None, :] - Z)
    init = log_init + bstart[0] - Z
    return dict(log_gamma=gamma, log_trans_counts=trans, log_dur_counts=dur,
                log_init_counts=init, log_likelihood=Z)


def viterbi_ref(params, log_lik, mask=None, length=None, censored=False):
    """Max-product over explicit segments, with backpointers (d, predecessor) and backtracking."""
    log_init, A, logp, logS, seg, T, K, L = _setup(params, log_lik, mask, length)
    D = logp.shape[1]
    vstart = np.full((T, K), NEG)
    vstart[0] = log_init
    pred = np.zeros((T, K), np.int64)
    delta = np.full((T, K), NEG)
    bestd = np.ones((T, K), np.int64)
    for t in range(L):
        dur = logS if (censored and t == L - 1) else logp
        cand = np.full((D, K), NEG)
        for d in range(1, min(D, t + 1) + 1):
            s = t - d + 1
            cand[d - 1] = vstart[s] + seg(s, t + 1) + dur[:, d - 1]
        bestd[t] = np.argmax(cand, axis=0) + 1
        delta[t] = cand.max(axis=0)
        if t + 1 < L:
            sc = delta[t][:, None] + A
            pred[t + 1] = np.argmax(sc, axis=0)
            vstart[t + 1] = sc.max(axis=0)
    states = np.full(T, -1, np.int64)
    k = int(np.argmax(delta[L - 1]))
    log_prob = delta[L - 1, k]
    t = L - 1
    while t >= 0:
        d = bestd[t, k]
        states[t - d + 1:t + 1] = k
        s = t - d + 1
        if s > 0:
            k = int(pred[s, k])
        t = s - 1
    return dict(states=states, log_prob=log_prob, delta=delta)
