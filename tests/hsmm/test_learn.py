"""hsmm.learn: EM recovers a known TP-HSMM, monotone likelihood, gradient fitting, bad input."""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest

from hsmm import gaussian, learn

# a branching skill: 0 -> 1 (0.7) or 0 -> 2 (0.3), then 1, 2 -> 3, which ends every demonstration
MEANS = np.array([[0.0, 0.0], [2.0, 1.0], [2.0, -1.0], [4.0, 0.0]])
COVS = np.stack([np.eye(2) * 0.05, np.diag([0.08, 0.03]), np.eye(2) * 0.04, np.array([[0.06, 0.02], [0.02, 0.05]])])
TRANS = np.array([[0, 0.7, 0.3, 0], [0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0]])
DUR_MU = np.array([10.0, 14.0, 8.0, 12.0])
DUR_SD = np.array([1.5, 2.0, 1.0, 2.0])


def _sample(rng, N):
    """Demos seen through one moving frame with a general (non-orthonormal) A per demo."""
    segs, demos = [], []
    A = rng.normal(size=(N, 1, 2, 2)) * 0.3 + np.eye(2)
    b = rng.normal(size=(N, 1, 2))
    for n in range(N):
        k, seq = 0, []
        while True:
            seq += [k] * max(1, int(round(rng.normal(DUR_MU[k], DUR_SD[k]))))
            if TRANS[k].sum() == 0:
                break
            k = rng.choice(4, p=TRANS[k])
        x = np.stack([rng.multivariate_normal(MEANS[j], COVS[j]) for j in seq])
        demos.append(x @ A[n, 0].T + b[n, 0])
        segs.append(seq)
    L = np.array([len(x) for x in demos])
    pad = np.full((N, L.max(), 2), np.nan)
    for n, x in enumerate(demos):
        pad[n, :len(x)] = x
    return pad, L, gaussian.Frames(A, b), segs


@pytest.fixture(scope="module")
def data():
    return _sample(np.random.default_rng(0), 40)


@pytest.fixture(scope="module")
def small():
    return _sample(np.random.default_rng(1), 10)


@pytest.fixture(scope="module")
def kbins1(small):
    demos, L, frames, _ = small
    return learn.fit(demos, L, frames, 4, ("moving",), init="kbins", n_iter=1)


def test_em_recovers_known_tp_hsmm(data, x64):
    demos, L, frames, _ = data
    fit = learn.fit(demos, L, frames, 4, ("moving",), init="kmeans", n_iter=15, reg=1e-6, key=jax.random.key(0))
    ll = np.asarray(fit.log_likelihood)
    # EM is monotone; the Gaussian-duration M-step matches moments (not the exact MLE of the
    # discretised Gaussian), which may cost a tiny fraction of a nat
    assert np.all(np.diff(ll) > -1e-3), np.diff(ll)
    assert ll[-1] > ll[0]
    s = fit.skill
    est = np.asarray(s.emissions.means[:, 0])
    perm = list(min(itertools.permutations(range(4)), key=lambda p: np.sum((est[list(p)] - MEANS) ** 2)))
    np.testing.assert_allclose(est[perm], MEANS, atol=0.05)
    np.testing.assert_allclose(np.asarray(s.emissions.covs[:, 0])[perm], COVS, atol=0.02)
    trans = np.exp(np.asarray(s.log_trans))[np.ix_(perm, perm)]
    np.testing.assert_allclose(trans, TRANS, atol=0.15)  # 40 demos: branch frequency within sampling error
    # durations: rounding a normal sample adds 1/12 to the variance; min_duration_std adds 1 in quadrature
    np.testing.assert_allclose(np.asarray(s.dur_mean)[perm], DUR_MU, atol=0.8)
    np.testing.assert_allclose(np.asarray(s.dur_std)[perm], np.sqrt(DUR_SD ** 2 + 1 / 12 + 1.0), atol=0.6)
    assert s.start_states == (perm[0],) and s.end_states == (perm[3],)
    np.testing.assert_allclose(np.exp(np.asarray(s.log_exit))[perm], [0, 0, 0, 1], atol=1e-3)
    # the reported likelihood is the kernels' forward likelihood at the fitted model
    np.testing.assert_allclose(ll[-1], float(learn.log_likelihood(s, demos, L, frames)), rtol=1e-6)


def test_kbins_init_and_restarts_are_valid(small, kbins1):
    demos, L, frames, _ = small
    one = kbins1
    many = learn.fit(demos, L, frames, 4, ("moving",), init="kmeans", n_iter=5, n_init=3, key=jax.random.key(3))
    singles = [learn.fit(demos, L, frames, 4, ("moving",), init="kmeans", n_iter=5, key=k)
               for k in jax.random.split(jax.random.key(3), 3)]
    # restarts keep the best of the single runs with the same keys
    np.testing.assert_allclose(many.log_likelihood[-1], max(float(f.log_likelihood[-1]) for f in singles),
                               rtol=1e-4, atol=1e-3)  # float32: vmapped and single runs round differently
    for f in (one, many):
        lt = np.exp(np.asarray(f.skill.log_trans))
        assert np.all(np.diag(lt) == 0)
        rows = lt.sum(1)
        assert np.all((np.abs(rows - 1) < 1e-5) | (rows == 0))


def test_skill_passes_through_jit(kbins1):
    s = kbins1.skill
    out = jax.jit(lambda sk: learn.hsmm_params(sk).log_dur.sum(-1))(s)  # static metadata, array leaves
    np.testing.assert_allclose(np.exp(np.asarray(learn.hsmm_params(s).log_dur)).sum(-1), 1.0, rtol=1e-5)
    assert out.shape == (4,)
    leaves = jax.tree.leaves(s)
    assert all(hasattr(x, "shape") for x in leaves)


def test_fit_sgd_improves_likelihood(small, kbins1):
    demos, L, frames, _ = small
    init = kbins1
    base = float(learn.log_likelihood(init.skill, demos, L, frames))
    sgd = learn.fit_sgd(init.skill, demos, L, frames, n_steps=40, learning_rate=0.05)
    ll = np.asarray(sgd.log_likelihood)
    np.testing.assert_allclose(ll[0], base, rtol=1e-4)  # the trace starts at the initial model
    final = float(learn.log_likelihood(sgd.skill, demos, L, frames))
    assert np.isfinite(final) and final > base + 0.05 * abs(base), (base, final)
    lt = np.exp(np.asarray(sgd.skill.log_trans))
    np.testing.assert_allclose(lt.sum(1), 1.0, rtol=1e-5)
    assert np.all(np.diag(lt) == 0)
    assert np.all(np.linalg.eigvalsh(np.asarray(sgd.skill.emissions.covs)) > 0)


@pytest.mark.parametrize("case", ["names", "dup_names", "nan", "zero", "singular", "restarts_kbins", "states"])
def test_bad_input(case):
    rng = np.random.default_rng(1)
    demos = rng.normal(size=(3, 12, 2))
    L = np.array([12, 10, 8])
    frames = gaussian.Frames(np.tile(np.eye(2), (3, 2, 1, 1)), np.zeros((3, 2, 2)))
    names, kw, K = ("world", "block"), {}, 3
    match = {"names": "frame_names", "dup_names": "frame_names.*distinct", "nan": "demos.*demo 0, step 2",
             "zero": r"lengths\[1\] = 0", "singular": "frames.A.*singular", "restarts_kbins": "n_init",
             "states": "n_states"}[case]
    if case == "names":
        names = ("world",)
    elif case == "dup_names":
        names = ("world", "world")
    elif case == "nan":
        demos[0, 2, 1] = np.nan
    elif case == "zero":
        L[1] = 0
    elif case == "singular":
        frames.A[2, 1] = 0.0
    elif case == "restarts_kbins":
        kw = dict(init="kbins", n_init=2)
    else:
        K = 1
    with pytest.raises(ValueError, match=match):
        learn.fit(demos, L, frames, K, names, n_iter=1, **kw)
