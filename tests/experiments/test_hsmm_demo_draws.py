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
