"""Fixtures shared by the experiments tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    """A folder holding reach.npz: 4 expert demonstrations of the reach scene, goal moved in each."""
    from envs import data
    from experiments import demos as D

    d = tmp_path_factory.mktemp("demos")
    demos, _ = D.generate(D.Config(task="reach", n=4, batch=4, plot=0, goal_change_prob=1.0, out=str(d / "reach.npz")))
    data.save(d / "reach.npz", demos)
    return d
