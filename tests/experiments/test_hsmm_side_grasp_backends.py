"""The side-grasp backend study: its episodes all ask for a side grasp, and bad arguments are refused."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from envs import core
from experiments.studies import hsmm_side_grasp_backends as study


def test_every_episode_of_the_study_asks_for_a_side_grasp():
    env = study.side_grasp_env("warp", batch=8)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 8))
    assert np.all(np.asarray(states.info["grasp_mode"]) == core.GRASP_MODES.index("side"))


@pytest.mark.parametrize("kwargs, match", [({"episodes": 0}, "episodes"), ({"n_demos": 1}, "n_demos"),
                                           ({"backends": ["cuda"]}, "backends"), ({"backends": []}, "backends"),
                                           ({"precisions": ["tf32"]}, "precisions"), ({"iterations": [-1]}, "iterations")])
def test_bad_arguments_are_value_errors_before_any_work(kwargs, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        study.run(out_dir=tmp_path, **kwargs)
