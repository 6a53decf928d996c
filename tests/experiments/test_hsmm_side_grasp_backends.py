"""The side-grasp backend study: its episodes all ask for a side grasp, its conditions, and
bad arguments refused before any work."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from envs import core
from experiments.studies import hsmm_side_grasp_backends as study


def test_every_episode_of_the_study_asks_for_a_side_grasp():
    env = study.side_grasp_env("warp", batch=8)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 8))
    assert np.all(np.asarray(states.info["grasp_mode"]) == core.SIDE)


def test_conditions_run_each_once_and_warp_only_at_the_default_precision():
    got = study.conditions(["warp", "jax"], ["default", "highest"], [0, 50, 0])
    assert got == [("warp", "default", 0), ("warp", "default", 50),
                   ("jax", "default", 0), ("jax", "default", 50), ("jax", "highest", 0), ("jax", "highest", 50)]


@pytest.mark.parametrize("kwargs, match", [({"episodes": 0}, "^episodes"), ({"batch": 0}, "^batch"),
                                           ({"n_demos": 1}, "^n_demos"), ({"backends": ["cuda"]}, "^backends"),
                                           ({"backends": []}, "^backends"), ({"precisions": ["tf32"]}, "^precisions"),
                                           ({"iterations": [-1]}, "^iterations")])
def test_bad_arguments_are_value_errors_before_any_work(kwargs, match, tmp_path, monkeypatch):
    def no_work(*args, **kw):
        raise AssertionError("the demonstrations were made before the arguments were checked")

    monkeypatch.setattr(study.data, "generate", no_work)
    with pytest.raises(ValueError, match=match):
        study.run(out_dir=tmp_path, **kwargs)
