"""The boundary-validation helper raises ValueError naming argument, expected and actual."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lfd_common.validate import check_array, check_int, check_keys, check_positive


def test_symbolic_dims_bind_across_arguments():
    dims = check_array("log_lik", np.zeros((5, 3)), ("T", "K"))
    assert dims == {"T": 5, "K": 3}
    check_array("mask", np.ones(5, bool), ("T",), dtype="bool", dims=dims)
    with pytest.raises(ValueError, match=r"mask: axis 0 \(T\) has size 4, but T = 5"):
        check_array("mask", np.ones(4, bool), ("T",), dtype="bool", dims=dims)


@pytest.mark.parametrize(
    "x, shape, kwargs, message",
    [
        (np.zeros((2, 3)), (2,), {}, r"x: expected shape \[2\] \(1 dims\), got \[2, 3\]"),
        (np.zeros((2, 3)), (2, 4), {}, r"x: expected shape \[2, 4\], got \[2, 3\]"),
        (np.zeros(3, np.int32), (3,), {}, "x: expected a float array, got dtype int32"),
        (np.array([0.0, np.nan]), (2,), {}, r"x: expected finite values, got nan at index \(1,\)"),
        (np.array([1.0, -np.inf]), None, {}, "expected finite values, got -inf"),
        (np.array([0.5, 2.0]), None, {"max_value": 1.0}, "x: expected values <= 1.0, got maximum 2.0"),
        (np.array([0.5, -2.0]), None, {"min_value": 0.0}, "x: expected values >= 0.0, got minimum -2.0"),
        ([[1.0, 2.0], [3.0]], None, {}, "x: expected an array"),
    ],
)
def test_bad_arrays_name_the_problem(x, shape, kwargs, message):
    with pytest.raises(ValueError, match=message):
        check_array("x", x, shape, **kwargs)


def test_value_checks_are_skipped_for_tracers_but_shapes_are_not():
    @jax.jit
    def f(x):
        check_array("x", x, (3,))
        return x * 2

    assert np.all(np.isnan(f(jnp.array([jnp.nan, 1.0, 2.0]))[:1]))
    with pytest.raises(ValueError, match="expected shape"):
        f(jnp.zeros(4))


def test_infinite_values_pass_when_allowed():
    check_array("log_p", np.array([0.0, -np.inf]), (2,), finite=False)


def test_scalar_checks():
    assert check_int("D", 5, low=1) == 5
    for bad in (0, 2.5, True, "3"):
        with pytest.raises(ValueError, match="D: expected an integer"):
            check_int("D", bad, low=1)
    assert check_positive("alpha", 0.5) == 0.5
    assert check_positive("gamma", 0, allow_zero=True) == 0.0
    for bad in (0, -1, float("nan"), float("inf"), "a"):
        with pytest.raises(ValueError, match="alpha: expected a"):
            check_positive("alpha", bad)
    check_keys("demos.npz", {"a": 1, "b": 2}, ["a", "b"])
    with pytest.raises(ValueError, match=r"demos.npz: missing 'c'"):
        check_keys("demos.npz", {"a": 1}, ["a", "c"])
