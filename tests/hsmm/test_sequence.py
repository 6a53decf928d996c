"""hsmm.sequence: cascade structure, planning vs brute force, reproduction, and a two-skill task."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from experiments import hsmm_skills
from hsmm import learn, lqt, sequence, tpgmm
from hsmm.inference import duration_logpmf
from tests.helpers import enable_x64


def _skill(means, covs, trans, init, dur_mean, dur_std, names, start, end, D, exit_prob, dtype=jnp.float32):
    K = len(init)
    with np.errstate(divide="ignore"):
        lt = np.log(np.asarray(trans, np.float64))
        li = np.log(np.asarray(init, np.float64))
        le = np.log(np.asarray(exit_prob, np.float64))
    np.fill_diagonal(lt, -np.inf)
    em = tpgmm.TPGMMParams(jnp.full((K,), -np.log(K), dtype), jnp.asarray(means, dtype), jnp.asarray(covs, dtype))
    f = lambda x: jnp.asarray(x, dtype)
    return learn.Skill(emissions=em, log_init=f(li), log_trans=f(lt), dur_mean=f(dur_mean), dur_std=f(dur_std),
                       log_start=f(li), log_end=f(le), log_exit=f(le), mean_length=f(10.0), frame_names=tuple(names),
                       start_states=tuple(start), end_states=tuple(end), max_duration=D)


def _np_kl(m0, c0, m1, c1):
    d = len(m0)
    i1 = np.linalg.inv(c1)
    return 0.5 * (np.trace(i1 @ c0) + (m1 - m0) @ i1 @ (m1 - m0) - d + np.log(np.linalg.det(c1) / np.linalg.det(c0)))


def _two_skills(D=3, dtype=jnp.float32):
    rng = np.random.default_rng(0)
    cov = lambda: (lambda m: m @ m.T + 0.05 * np.eye(2))(rng.normal(size=(2, 2)) * 0.3)
    # A: 0 -> 1 or 2 (two modes), both end the skill; frames (world, block)
    mA = rng.normal(size=(3, 2, 2))
    cA = np.stack([np.stack([cov(), cov()]) for _ in range(3)])
    A = _skill(mA, cA, [[0, .6, .4], [0, 0, 0], [0, 0, 0]], [1, 0, 0], [2, 1.5, 2], [0.7, 0.7, 0.7],
               ("world", "block"), (0,), (1, 2), D, [0, 1, 1], dtype)
    # B: starts in 0 or 1, both go to 2; frames (block, goal)
    mB = rng.normal(size=(3, 2, 2))
    cB = np.stack([np.stack([cov(), cov()]) for _ in range(3)])
    B = _skill(mB, cB, [[0, 0, 1], [0, 0, 1], [0, 0, 0]], [.5, .5, 0], [1.5, 2, 2], [0.7, 0.7, 0.7],
               ("block", "goal"), (0, 1), (2,), D, [0, 0, 1], dtype)
    return A, B


@pytest.mark.parametrize("normalize", ["pairs", "rows"])
def test_cascade_transitions_match_kl_formula(normalize):
    A, B = _two_skills()
    alpha = 0.7
    casc = sequence.cascade([A, B], alpha, normalize=normalize)
    P = np.exp(np.asarray(casc.params.log_trans, np.float64))
    K = 7 if normalize == "pairs" else 6
    assert P.shape == (K, K)
    rows = P.sum(1)
    assert np.all((np.abs(rows - 1) < 1e-5) | (rows == 0)), rows
    assert np.all(np.diag(P) == 0)
    # KL in the shared frame "block" (A's frame 1, B's frame 0), for final states 1, 2 and starts 0, 1
    em_a, em_b = A.emissions, B.emissions
    kl = np.array([[_np_kl(*(np.asarray(x, np.float64) for x in (em_a.means[f, 1], em_a.covs[f, 1], em_b.means[i, 0],
                                                                 em_b.covs[i, 0]))) for i in (0, 1)] for f in (1, 2)])
    np.testing.assert_allclose(np.asarray(casc.kl[0])[np.ix_([1, 2], [0, 1])], kl, rtol=1e-4)
    w = np.exp(-alpha * kl)
    w = w / w.sum() if normalize == "pairs" else w / w.sum(1, keepdims=True)
    np.testing.assert_allclose(P[np.ix_([1, 2], [3, 4])], w, rtol=1e-4, atol=1e-7)
    assert np.all(P[[1, 2], 5] == 0)  # only starting states of B are entered
    if normalize == "pairs":
        np.testing.assert_allclose(P[[1, 2], 6], 1 - w.sum(1), rtol=1e-4, atol=1e-7)  # the failure state
        assert int(casc.skill_of_state[-1]) == -1
    np.testing.assert_allclose(P[0, :3], [0, .6, .4], rtol=1e-5)  # within A unchanged
    np.testing.assert_allclose(P[3:6, 3:6], np.exp(np.asarray(B.log_trans)), rtol=1e-5)
    assert np.all(P[3:, :3] == 0)  # never back to an earlier skill
    np.testing.assert_allclose(np.exp(np.asarray(casc.params.log_init))[:3], [1, 0, 0])
    assert casc.final_states == (5,)


def test_cascade_bad_input():
    A, B = _two_skills()
    B2 = B.replace(frame_names=("table", "goal"))
    with pytest.raises(ValueError, match="no shared frame"):
        sequence.cascade([A, B2], 1.0)
    sequence.cascade([A, B2], 0.0)  # alpha = 0 needs no shared frame
    with pytest.raises(ValueError, match="alpha"):
        sequence.cascade([A, B], -1.0)
    with pytest.raises(ValueError, match="skills"):
        sequence.cascade([], 1.0)
    with pytest.raises(ValueError, match="normalize"):
        sequence.cascade([A, B], 1.0, normalize="softmax")


def _task():
    rot = lambda t: np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    return {"world": (jnp.eye(2), jnp.zeros(2)), "block": (jnp.asarray(rot(0.4) * 1.3, jnp.float32), jnp.array([1.0, 0.5])),
            "goal": (jnp.asarray(rot(-1.0), jnp.float32), jnp.array([2.0, -1.0]))}


def _brute_force_plan(P, pi, logdur, ll0, llT, T, D, allowed=None):
    """max over all segmentations of 0..T-1 (visiting only `allowed` states) of log P with
    observations only at 0 and T-1."""
    K = len(pi)
    allowed = np.ones(K, bool) if allowed is None else allowed
    best = -np.inf

    def rec(t, k, acc):  # a segment of k starts at t
        nonlocal best
        for d in range(1, D + 1):
            if t + d > T or not np.isfinite(logdur[k, d - 1]):
                continue
            a = acc + logdur[k, d - 1] + (ll0[k] if t == 0 else 0.0) + (llT[k] if t + d == T else 0.0)
            if not np.isfinite(a):
                continue
            if t + d == T:
                best = max(best, a)
            else:
                for h in range(K):
                    if np.isfinite(P[k, h]) and allowed[h]:
                        rec(t + d, h, a + P[k, h])

    for k in range(K):
        if np.isfinite(pi[k]) and allowed[k]:
            rec(0, k, pi[k])
    return best


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_plan_is_the_brute_force_optimum(dtype):
    with enable_x64(dtype == "float64"):
        _check_plan_brute_force(jnp.float64 if dtype == "float64" else jnp.float32)


def _check_plan_brute_force(dtype):
    A, B = _two_skills(D=3, dtype=dtype)
    casc = sequence.cascade([A, B], 0.5)
    task = {k: (jnp.asarray(a, dtype), jnp.asarray(b, dtype)) for k, (a, b) in _task().items()}
    world = sequence.cascade_gaussians(casc, task)
    start = np.asarray(world.mean[0]) + 0.1
    goal = np.asarray(world.mean[5]) - 0.1
    T = 8
    plan = sequence.plan(casc, task, start, goal, T)
    from scipy.stats import multivariate_normal as mvn
    K = casc.params.log_init.shape[0]
    ll0 = np.array([mvn(world.mean[k], world.cov[k]).logpdf(start) if k < K - 1 else -np.inf for k in range(K)])
    llT = np.full(K, -np.inf)
    llT[5] = mvn(world.mean[5], world.cov[5]).logpdf(goal)  # only the last skill's end state may end the plan
    ref = _brute_force_plan(np.asarray(casc.params.log_trans, np.float64), np.asarray(casc.params.log_init, np.float64),
                            np.asarray(casc.params.log_dur, np.float64), ll0, llT, T, 3)
    assert plan.means.dtype == dtype
    np.testing.assert_allclose(float(plan.log_prob), ref, rtol=1e-4 if dtype == jnp.float32 else 1e-10)
    path = lqt.track(plan.means, plan.covs, order=2, dt=0.1, r=1e-3)
    assert path.y.dtype == dtype and np.all(np.isfinite(np.asarray(path.y)))
    s = np.asarray(plan.skill)
    assert s[0] == 0 and s[-1] == 1 and np.all(np.diff(s) >= 0)
    np.testing.assert_allclose(plan.means, np.asarray(world.mean)[np.asarray(plan.states)], rtol=1e-6)


def test_plan_restricted_to_allowed_states_is_the_brute_force_optimum():
    """`allowed` removes states: the best path of the full model among those avoiding them."""
    A, B = _two_skills(D=3)
    casc = sequence.cascade([A, B], 0.5)
    task = _task()
    world = sequence.cascade_gaussians(casc, task)
    start, goal, T = np.asarray(world.mean[0]) + 0.1, np.asarray(world.mean[5]) - 0.1, 8
    from scipy.stats import multivariate_normal as mvn
    K = casc.params.log_init.shape[0]
    ll0 = np.array([mvn(world.mean[k], world.cov[k]).logpdf(start) if k < K - 1 else -np.inf for k in range(K)])
    llT = np.full(K, -np.inf)
    llT[5] = mvn(world.mean[5], world.cov[5]).logpdf(goal)
    free = sequence.plan(casc, task, start, goal, T)
    visited = np.unique(np.asarray(free.states))
    banned = next(k for k in visited if k not in (0, 5) and k < K - 1)  # a state of the free optimum
    allowed = np.ones(K, bool)
    allowed[banned] = False
    out = sequence.plan(casc, task, start, goal, T, allowed=allowed)
    ref = _brute_force_plan(*(np.asarray(x, np.float64) for x in (casc.params.log_trans, casc.params.log_init,
                                                                   casc.params.log_dur)), ll0, llT, T, 3, allowed)
    np.testing.assert_allclose(float(out.log_prob), ref, rtol=1e-4)
    assert banned not in np.asarray(out.states) and float(out.log_prob) <= float(free.log_prob)
    with pytest.raises(ValueError, match="allowed"):
        sequence.plan(casc, task, start, goal, T, allowed=np.ones(K - 1, bool))
    with pytest.raises(ValueError, match="allowed"):
        sequence.plan(casc, task, start, goal, T, allowed=np.zeros(K, bool))


def test_reproduce_follows_durations():
    """A left-to-right skill with near-deterministic durations: argmax occupancy = the durations."""
    K, D = 3, 12
    means = np.array([[[0.0, 0.0]], [[1.0, 0.0]], [[2.0, 0.0]]])
    covs = np.tile(np.eye(2) * 0.01, (3, 1, 1, 1))
    s = _skill(means, covs, [[0, 1, 0], [0, 0, 1], [0, 0, 0]], [1, 0, 0], [4, 6, 3], [0.3, 0.3, 0.3], ("world",),
               (0,), (2,), D, [0, 0, 1])
    np.testing.assert_allclose(np.exp(np.asarray(duration_logpmf(s.dur_mean, s.dur_std, D)))[:, [3, 5, 2]].diagonal(),
                               1.0, atol=0.01)
    out = sequence.reproduce(s, {"world": (jnp.eye(2), jnp.zeros(2))}, np.array([0.0, 0.0]), 13)
    np.testing.assert_array_equal(out.states, [0] * 4 + [1] * 6 + [2] * 3)
    ind = sequence.independent([s, s], {"world": (jnp.eye(2), jnp.zeros(2))}, np.zeros(2), [13, 13])
    np.testing.assert_array_equal(ind.states, [0] * 4 + [1] * 6 + [2] * 3 + [3] * 4 + [4] * 6 + [5] * 3)


def test_plan_bad_input():
    A, B = _two_skills()
    casc = sequence.cascade([A, B], 0.5)
    task = _task()
    x = np.zeros(2)
    with pytest.raises(ValueError, match="missing.*goal"):
        sequence.plan(casc, {k: v for k, v in task.items() if k != "goal"}, x, x, 10)
    bad = dict(task, block=(jnp.array([[1.0, 2.0], [2.0, 4.0]]), jnp.zeros(2)))
    with pytest.raises(ValueError, match="singular"):
        sequence.plan(casc, bad, x, x, 10)
    with pytest.raises(ValueError, match="goal_dims"):
        sequence.plan(casc, task, x, x, 10, goal_dims=(0, 5))
    with pytest.raises(ValueError, match="start"):
        sequence.plan(casc, task, np.zeros(3), x, 10)
    with pytest.raises(ValueError, match="horizon"):
        sequence.plan(casc, task, x, x, 1)


# --------------------------------------------------------------------------- the two-skill task


@pytest.fixture(scope="module")
def task_result():
    config = hsmm_skills.Config(n_demos=12, n_states=8, n_iter=40, n_init=4, seed=0)
    fits, data = hsmm_skills.learn_grasp_place_skills(config)
    task, start, goals = hsmm_skills.new_task()
    skills = tuple(f.skill for f in fits)
    return skills, task, start, goals, {slot: hsmm_skills.solve(skills, task, start, g, config.alpha) for slot, g in goals.items()}


@pytest.mark.slow
def test_multimodal_grasp_keeps_both_modes(task_result):
    grasp = task_result[0][0]
    p = grasp.frame_names.index("block")
    ends = np.asarray(grasp.emissions.means[list(grasp.end_states), p, :2])
    for point in (hsmm_skills.TOP_GRASP, hsmm_skills.SIDE_GRASP):  # an end state at each grasp point (block frame)
        assert np.min(np.linalg.norm(ends - np.asarray(point), axis=1)) < 0.03, ends


@pytest.mark.slow
def test_sequenced_plan_reaches_undemonstrated_goals(task_result):
    """Measured (seed 0, float32, CPU): the plan ends 0.002 from the left slot and 0.012 from the right
    slot, both with the side grasp; the independent execution takes the top grasp, goes to the left
    slot whatever the goal, and ends 0.002 from the left and 0.701 from the right slot."""
    skills, task, start, goals, results = task_result
    ind_errors = []
    for slot, res in results.items():
        s = np.asarray(res["plan"].skill)
        assert s[0] == 0 and s[-1] == 1 and np.all(np.diff(s) >= 0), s  # grasp, then place; never the failure state
        assert res["plan_error"] < 0.1, (slot, res["plan_error"])
        assert float(np.abs(res["path"].y[-1, 2] - goals[slot][2])) < 0.1  # gripper open at the end
        # the plan takes the side grasp, the only one the place skill was demonstrated from
        assert hsmm_skills.grasp_mode(res["plan"], task) == ("side", pytest.approx(0.0, abs=0.05))
        # the baseline takes the more frequent top grasp: nothing tells it what comes next
        assert hsmm_skills.grasp_mode(res["independent"], task)[0] == "top"
        ind_errors.append(res["independent_error"])
    # independent execution ignores the goal: it cannot end at both slots, 0.7 apart
    assert max(ind_errors) > 0.5
    assert max(ind_errors) > max(r["plan_error"] for r in results.values()) + 0.4
