"""experiments.studies.planner_batch: its LAPACK count and its input checks."""

import jax
import jax.numpy as jnp
import pytest

from experiments.studies import planner_batch


def test_lapack_calls_counts_the_targets_of_a_lowering():
    a = jnp.eye(3)[None].repeat(4, 0)
    hlo = jax.jit(lambda a: jnp.linalg.solve(jnp.linalg.cholesky(a), a)).lower(a).as_text()
    calls = planner_batch.lapack_calls(hlo)
    assert set(calls) >= {"lapack_spotrf_ffi", "lapack_sgetrf_ffi"}
    assert planner_batch.lapack_calls(jax.jit(lambda a: a + 1).lower(a).as_text()) == {}


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="--skills"):
        planner_batch.run(tmp_path / "none.npz", [8])
    (tmp_path / "s.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="--batches"):
        planner_batch.run(tmp_path / "s.npz", [0])
