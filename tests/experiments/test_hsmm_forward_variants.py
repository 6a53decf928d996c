"""The forward formulations of the HSMM variants study agree with the explicit recursion."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import hsmm
from experiments.studies import hsmm_forward_variants as study
from tests.helpers import enable_x64
from tests.hsmm import reference as ref


@pytest.mark.parametrize("name", study.VARIANTS + study.VITERBI_VARIANTS)
def test_variant_matches_explicit_recursion(name):
    """float64, impossible starts, successors and durations included (-inf entries), a sequence
    longer than D so that the ring wraps and the shifted messages drop their oldest slot; the
    Viterbi variants' delta against the explicit max-product."""
    rng = np.random.default_rng(3)
    K, D, T = 4, 7, 30
    params = hsmm.HSMMParams(*ref.random_params(rng, K, D))
    ll = rng.normal(size=(T, K)) * 2
    if name in study.VITERBI_VARIANTS:
        delta = ref.viterbi_ref(params, ll)["delta"]
        want = {"log_alpha": delta, "log_occupancy": delta}
    else:
        want = ref.forward_ref(params, ll)
    with enable_x64():
        alpha, occ = study.variant_forward(name, hsmm.HSMMParams(*(jnp.asarray(p) for p in params)), jnp.asarray(ll))
        alpha, occ = np.asarray(alpha), np.asarray(occ)
    for got, exp in ((alpha, want["log_alpha"]), (occ, want["log_occupancy"])):
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(exp))
        np.testing.assert_allclose(got[np.isfinite(exp)], exp[np.isfinite(exp)], rtol=1e-9, atol=1e-9)


def test_unknown_variant_is_a_value_error():
    with pytest.raises(ValueError, match="variant"):
        study.run(batch=1, variants=["nope"])


def test_unknown_option_set_is_a_value_error():
    with pytest.raises(ValueError, match="options"):
        study.run(batch=1, variants=["ring"], options=["fast"])


def test_option_sets_compile_the_same_recursion(tmp_path):
    """Every option set's program gives the same numbers (the options change how kernels are
    launched, not what they compute), each record names its set and has its ratio to the
    default set, and the JSON keeps them all."""
    records = study.run(batch=2, variants=["ring", "blocked_8"], size=(24, 3, 5), n_runs=1, out_dir=tmp_path,
                        options=["default", "graphs", "graphs_while"])
    assert [(r["variant"], r["options"]) for r in records] == [
        (v, o) for o in ("default", "graphs", "graphs_while") for v in ("ring", "blocked_8")]
    for r in records:
        assert np.isfinite(r["median_s"]) and r["median_s"] > 0
        if r["options"] != "default":
            assert r["speedup_vs_default_options"] > 0
            same = next(d for d in records if d["variant"] == r["variant"] and d["options"] == "default")
            assert r["max_gap_to_float64"] == same["max_gap_to_float64"]
    saved = (tmp_path / "hsmm_forward_variants_cpu.json").read_text()
    assert saved.count('"options"') == len(records)
