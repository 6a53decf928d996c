"""The demonstration-draw study's view of the planner's mode restriction, by hand."""

import numpy as np

from experiments.studies.hsmm_demo_draws import excluded_but_entered, step_rule_states, with_step_rule
from hsmm import scenes


def test_excluded_but_entered_names_the_shared_states_a_mode_loses():
    # state 0: the home pose every demonstration enters, its steps mostly side (the side reach is
    # longer); state 1: top only; state 2: side only; state 3: shared and balanced
    share = np.array([0.8, 0.0, 1.0, 0.5])
    visits = np.array([[1.0, 1.0, 0.0, 0.9],    # top
                       [1.0, 0.0, 1.0, 0.9]])   # side
    assert 1 - scenes.MODE_SHARE < 0.8  # the step rule takes state 0 from top
    steps = step_rule_states(share)
    np.testing.assert_array_equal(steps, [[False, True, False, True], [True, False, True, True]])
    assert excluded_but_entered(steps, visits) == {"top": [0], "side": []}
    assert excluded_but_entered(step_rule_states(1 - share), visits[::-1]) == {"top": [], "side": [0]}
    assert excluded_but_entered(steps, 0.4 * visits) == {"top": [], "side": []}  # entered by too few
    assert excluded_but_entered(scenes.mode_states(visits), visits) == {"top": [], "side": []}


def test_the_step_rule_reaches_the_planner_as_its_own_states():
    """Encoded as mode visits, the earlier rule's states come back unchanged through the planner's
    reading of them (`mode_states`), for random step shares and the edge values 0, 0.5, 1 and
    the thresholds themselves."""
    rng = np.random.default_rng(0)
    shares = (rng.uniform(size=9), np.array([0.0, 0.5, 1.0, scenes.MODE_SHARE, 1 - scenes.MODE_SHARE]))
    model = scenes.SceneModel("stack", (None, None), (np.full((2, 9), np.nan), np.full((2, 5), np.nan)), (), (), None)
    for f, v in zip(shares, with_step_rule(model, shares).mode_visits):
        np.testing.assert_array_equal(scenes.mode_states(v), step_rule_states(f))
        assert step_rule_states(f).any(axis=0).all()  # every state is open to at least one mode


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
