"""lfd_common.stats: the Wilson interval against scipy, the two-level bootstrap, the summary."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from lfd_common import stats


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (512, 1000), (995, 1000), (999, 1002)])
def test_wilson_interval_matches_scipy(k, n):
    ci = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(stats.wilson_interval(k, n), (ci.low, ci.high), rtol=1e-6, atol=1e-9)
    s = stats.success_summary(np.arange(n) < k)
    assert s["rate"] == k / n and s["n_episodes"] == n


def test_wilson_interval_without_trials_and_bad_counts():
    assert stats.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="k, n"):
        stats.wilson_interval(5, 3)


def test_bootstrap_over_seeds_is_wider_when_seeds_disagree():
    rng = np.random.default_rng(1)
    agree = rng.uniform(size=(3, 1000)) < 0.5
    disagree = np.stack([rng.uniform(size=1000) < p for p in (0.2, 0.5, 0.8)])
    w_agree = np.diff(stats.bootstrap_interval(agree))[0]
    w_dis = np.diff(stats.bootstrap_interval(disagree))[0]
    wilson = np.diff(stats.wilson_interval(int(disagree.sum()), disagree.size))[0]
    assert w_dis > 3 * wilson and w_dis > 3 * w_agree
    # with seeds that agree, the two-level bootstrap is close to the episodes' binomial spread
    assert 0.6 < w_agree / np.diff(stats.wilson_interval(int(agree.sum()), agree.size))[0] < 1.8
    # every interval holds the pooled rate
    lo, hi = stats.bootstrap_interval(disagree)
    assert lo <= disagree.mean() <= hi
    with pytest.raises(ValueError, match="success"):
        stats.bootstrap_interval(np.zeros((0, 5)))
