"""The demonstration-draw study's view of the planner's mode restriction, by hand."""

import numpy as np

from experiments.studies.hsmm_demo_draws import excluded_but_entered
from hsmm import scenes


def test_excluded_but_entered_names_the_shared_states_a_mode_loses():
    # state 0: the home pose every demonstration enters, its steps mostly side (the side reach is
    # longer); state 1: top only; state 2: side only; state 3: shared and balanced
    frac = np.array([0.8, 0.0, 1.0, 0.5])
    visits = np.array([[1.0, 1.0, 0.0, 0.9],    # top
                       [1.0, 0.0, 1.0, 0.9]])   # side
    assert 1 - scenes.MODE_SHARE < 0.8  # the top restriction takes state 0
    assert excluded_but_entered(frac, visits) == {"top": [0], "side": []}
    assert excluded_but_entered(1 - frac, visits[::-1]) == {"top": [], "side": [0]}
    assert excluded_but_entered(frac, 0.4 * visits) == {"top": [], "side": []}  # entered by too few


def test_the_visit_rule_reaches_the_planner_as_its_own_threshold_reads_it():
    """Encoded as side fractions, the candidate rule gives the planner's mode restriction
    (`_mode_states`) exactly the states that at least MODE_SHARE of each mode's demonstrations
    enter, whatever the step shares were; a state neither enters is left to both, as the
    planner's rule leaves a state without steps (fraction 0.5)."""
    import jax.numpy as jnp

    from experiments.studies.hsmm_demo_draws import with_visit_rule
    from hsmm import scene_planner

    rng = np.random.default_rng(0)
    visits = (rng.uniform(size=(2, 7)), np.array([[1.0, 0.0, 0.3, 0.2, 0.1], [1.0, 1.0, 0.1, 0.25, 0.0]]))
    model = scenes.SceneModel("stack", (None, None), (np.full(7, 0.9), np.full(5, 0.9)), (), (), None)
    for frac, v in zip(with_visit_rule(model, visits).side_fraction, visits):
        for m in (scenes.ABOVE, scenes.SIDE):
            got = np.asarray(scene_planner._mode_states(jnp.asarray(frac), m))
            neither = (v < scenes.MODE_SHARE).all(axis=0)
            np.testing.assert_array_equal(got, (v[m] >= scenes.MODE_SHARE) | neither)


def test_saved_draws_replay_as_the_same_demonstrations(tmp_path):
    """--save-draws writes the chosen draws as one dataset, draw i at demonstration 50 i; draws
    past the end of the file are refused before anything is written."""
    from pathlib import Path

    import pytest

    from armdn.scenes import dataset_hash
    from envs import data
    from experiments.studies import hsmm_demo_draws

    committed = Path(hsmm_demo_draws.OUT) / "hsmm_demo_draws_stack_0_150.npz"  # draws 0 and 150 of the study
    out = tmp_path / "d.npz"
    hsmm_demo_draws.main(["--demos", str(committed), "--starts", "50", "--save-draws", str(out)])
    saved, full = data.load(out), data.load(committed)
    assert len(saved.lengths) == 50
    np.testing.assert_array_equal(saved.action, full.action[50:])
    assert dataset_hash(saved) == "0443c02ec8f73ec3"  # the study's draw 150 (its JSON)
    with pytest.raises(SystemExit):
        hsmm_demo_draws.main(["--demos", str(committed), "--starts", "60", "--save-draws", str(tmp_path / "e.npz")])
    assert not (tmp_path / "e.npz").exists()
