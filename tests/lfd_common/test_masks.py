"""lfd_common.masks: valid steps of padded sequences."""

import jax
import jax.numpy as jnp
import numpy as np

from lfd_common.masks import valid_mask


def test_valid_mask_marks_the_first_length_steps():
    m = valid_mask(jnp.array([0, 2, 4]), 4)
    np.testing.assert_array_equal(m, [[0, 0, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1]])
    assert m.dtype == jnp.bool_
    assert jax.jit(valid_mask, static_argnums=1)(np.array([1]), 3).tolist() == [[True, False, False]]
