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
    """Each option set is compiled with "default" first, each record names its set, its ratio to
    the ring is taken under its own set and its ratio to its variant under "default", and the
    JSON keeps every record. (On a CPU XLA ignores these GPU options, so the equal gaps here
    check the bookkeeping; on a GPU they would check that the options change no result.)"""
    import json

    records = study.run(batch=2, variants=["ring", "blocked_8"], size=(24, 3, 5), n_runs=1, out_dir=tmp_path,
                        options=["graphs_while", "graphs"])
    order = [(v, o) for o in ("default", "graphs_while", "graphs") for v in ("ring", "blocked_8")]
    assert [(r["variant"], r["options"]) for r in records] == order
    for r in records:
        assert np.isfinite(r["median_s"]) and r["median_s"] > 0
        ring = next(d for d in records if d["variant"] == "ring" and d["options"] == r["options"])
        if r is not ring:
            assert r["speedup_vs_ring"] == pytest.approx(ring["median_s"] / r["median_s"])
        if r["options"] != "default":
            same = next(d for d in records if d["variant"] == r["variant"] and d["options"] == "default")
            assert r["speedup_vs_default_options"] == pytest.approx(same["median_s"] / r["median_s"])
            assert r["max_gap_to_float64"] == same["max_gap_to_float64"]
    saved = json.loads((tmp_path / "hsmm_forward_variants_cpu.json").read_text())
    assert [(r["variant"], r["options"]) for r in saved["records"]] == order
