"""The placement study's least-squares fit recovers a known linear placement rule."""

import numpy as np
import pytest

from experiments.studies.placement import placement_fit


def test_placement_fit_recovers_the_rule_and_its_noise():
    rng = np.random.default_rng(0)
    goal, start = rng.uniform(0.4, 0.7, (400, 2)), rng.uniform(-0.2, 0.2, (400, 2))
    G, S, c = np.array([[0.9, -0.1], [0.05, 1.0]]), np.array([[0.2, 0.0], [0.0, -0.1]]), np.array([0.01, -0.02])
    final = goal @ G.T + start @ S.T + c
    fit = placement_fit(final, goal, start)
    np.testing.assert_allclose(fit["G"], G, atol=1e-10)
    np.testing.assert_allclose(fit["S"], S, atol=1e-10)
    np.testing.assert_allclose(fit["c"], c, atol=1e-10)
    assert fit["rms_residual"] < 1e-10
    noisy = placement_fit(final + rng.normal(0, 0.02, final.shape), goal, start)
    assert noisy["rms_residual"] == pytest.approx(0.02 * np.sqrt(2), rel=0.1)  # 2 cm per axis, xy norm
    with pytest.raises(ValueError, match="6 episodes"):
        placement_fit(final[:5], goal[:5], start[:5])
