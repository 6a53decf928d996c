"""side-by-side: what each method was given is recorded, and evaluation episodes that start where
a demonstration started are refused (the functions; no full run). Also the HSMM benchmark's
external Cython/Eigen reference, kept apart from what that benchmark measures."""

from __future__ import annotations

import hashlib
import json

import jax
import numpy as np
import pytest

from envs import data
from armdn import scenes
from experiments import side_by_side
from tests.envs.test_data import _synthetic


def test_demos_record_names_the_file_and_the_arrays(tmp_path):
    demos, _ = _synthetic(n=4)
    path = data.save(tmp_path / "pp.npz", demos)
    loaded = data.load(path)
    rec = side_by_side.demos_record(loaded, str(path))
    assert rec["path"] == str(path.absolute())
    assert rec["file_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert rec["dataset_hash"] == scenes.dataset_hash(loaded)
    assert (rec["n"], rec["task"], rec["protocol"], rec["source"]) == (4, "pick_place", "random", "file")
    gen = side_by_side.demos_record(loaded)
    assert gen["path"] is None and gen["file_sha256"] is None and "generated" in gen["source"]
    json.dumps(rec)  # JSON-able as written


def test_check_episodes_apart():
    rng = np.random.default_rng(0)
    demo_phi0 = rng.uniform(size=(5, 8))
    eval_phi0 = rng.uniform(size=(20, 8))
    out = side_by_side.check_episodes_apart(demo_phi0, eval_phi0)
    assert (out["n_demos"], out["n_episodes"]) == (5, 20) and out["closest"] > side_by_side.EPISODE_TOL
    eval_phi0[7] = demo_phi0[3] + 0.5 * side_by_side.EPISODE_TOL  # the same start, up to float noise
    with pytest.raises(ValueError, match=r"mine: 1 evaluation episode\(s\) start where a demonstration started.*"
                                         r"episode 7 = demonstration 3"):
        side_by_side.check_episodes_apart(demo_phi0, eval_phi0, "mine")
    eval_phi0[7, 0] += 0.01  # one entry apart is another episode
    side_by_side.check_episodes_apart(demo_phi0, eval_phi0)
    with pytest.raises(ValueError, match="same F"):
        side_by_side.check_episodes_apart(demo_phi0[:, :6], eval_phi0)


def test_reset_phi_finds_a_demonstration_among_the_evaluation_episodes(tmp_path):
    """The reset phi of the real scene: equal keys give equal starts (caught), the evaluation keys
    of another seed do not meet demonstrations made from other keys; the hsmm side reads its
    dataset file named in the hsmm results."""
    from hsmm import scene_planner

    env = scene_planner.make_env("pick_place", 4)
    keys = jax.random.split(jax.random.key(1), 6)
    phi0 = side_by_side.reset_phi(env, keys, 4)  # two batches, the second padded
    assert phi0.shape == (6, 8)
    np.testing.assert_allclose(side_by_side.reset_phi(env, keys[4:], 4), phi0[4:], atol=1e-6)
    demos, _ = _synthetic(n=3)
    other = side_by_side.reset_phi(env, jax.random.split(jax.random.key(7), 3), 4)
    demos = demos._replace(phi=demos.phi.copy())
    demos.phi[:, 0] = other
    side_by_side.check_episodes_apart(demos.phi[:, 0], phi0)
    demos.phi[1, 0] = phi0[5]  # a demonstration recorded from evaluation episode 5's reset
    with pytest.raises(ValueError, match="episode 5 = demonstration 1"):
        side_by_side.check_episodes_apart(demos.phi[:, 0], phi0)
    # the hsmm results name a dataset file: it is checked too
    demos = demos._replace(phi=data.pad_repeat_last(demos.phi, demos.lengths))  # the format's padding
    path = data.save(tmp_path / "pp.npz", demos)
    h = {"config": {"seed": 1, "n_episodes": 6, "n_states": [3] * 5},
         "pick_place": {"demos": {"source": str(path), "n": 3}, "env_horizon": env.config.horizon,
                        "plan_horizon": 100, "skills_file": "skills_pick_place.npz"}}
    with pytest.raises(ValueError, match="hsmm demonstrations .*episode 5 = demonstration 1"):
        side_by_side.hsmm_demos_apart(h, "pick_place", phi0)
    h["pick_place"]["demos"]["n"] = 1  # hsmm-scenes used only the first demonstration
    assert side_by_side.hsmm_demos_apart(h, "pick_place", phi0)["checked"]
    h["pick_place"]["demos"]["source"] = "generated (seed 0)"
    assert not side_by_side.hsmm_demos_apart(h, "pick_place", phi0)["checked"]
    rec = side_by_side.hsmm_record(h, "pick_place", str(tmp_path / "results.json"))
    assert rec["config"] == {"n_states": [3] * 5} and rec["env_horizon"] == env.config.horizon
    assert rec["demos"]["source"] == "generated (seed 0)"


# --------------------------------------------------------------------------- bench_hsmm's external reference
# (a test of experiments/bench_hsmm.py; it belongs with tests/experiments/test_bench.py)

def test_hsmm_bench_keeps_the_external_reference_apart(tmp_path):
    from experiments import bench_harness, bench_hsmm

    def rec(name, T, K, D, median_s):
        return {"name": name, "median_s": median_s, "iqr_s": 0.0, "compile_s": 0.1, "n_runs": 3,
                "sizes": {"T": T, "K": K, "D": D}, "device": bench_harness.device_info()}

    records = [rec("posterior jit", 200, 10, 40, 1e-3), rec("viterbi jit", 200, 10, 40, 4e-4),
               rec("posterior numpy explicit (float64)", 200, 10, 40, 0.2), rec("posterior jit", 1000, 20, 100, 2e-2)]
    ext = bench_hsmm.external_reference(records)
    assert ext["measured_by_this_script"] is False
    assert "Cython/Eigen" in ext["library"] and "version" in ext and "machine" in ext
    assert {(tuple(t["sizes"].values()), t.get("posterior_ms")) for t in ext["timings_ms"]} == \
        {((200, 10, 40), 1.75), ((1000, 20, 100), 41.0)}
    by = {(r["kernel"], r["sizes"]["T"]): r for r in ext["ratio_to_this_run"]}
    assert by[("posterior", 200)]["reference_over_this_run"] == pytest.approx(1.75)
    assert by[("viterbi", 200)]["reference_over_this_run"] == pytest.approx(3.2 / 0.4)
    assert by[("viterbi", 1000)]["this_run_median_ms"] is None  # not measured in this run
    path = bench_hsmm.write_results("cpu", records, str(tmp_path))
    doc = json.loads(path.read_text())
    assert doc["external_reference"] == json.loads(json.dumps(ext))
    assert {"bench", "created", "device", "records"} <= set(doc)
    assert not any("cython" in k.lower() for r in doc["records"] for k in r)  # records: measured here only
    assert "external_reference" not in json.loads(bench_hsmm.write_results("gpu", records, str(tmp_path)).read_text())
