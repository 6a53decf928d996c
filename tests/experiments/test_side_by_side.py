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


def _run_folder(tmp_path, demos, **metrics):
    """A `train` run folder's config.json / metrics.json / checkpoints/ (no checkpoint in it)."""
    path = data.save(tmp_path / "pp.npz", demos)
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"scene": "pick_place", "protocol": "random", "variant": "ac_lstm_mdn",
                                                 "demos": str(path), "n_demos": 3, "backend": "auto"}))
    (run / "metrics.json").write_text(json.dumps(metrics))
    return run, path


def test_run_demos_are_the_ones_the_run_was_trained_on(tmp_path):
    """The run's demonstrations are read back and checked against the hash it was trained on; a
    file changed since training, a run of reach and a folder that is no run are refused."""
    demos, _ = _synthetic(n=4)
    run, path = _run_folder(tmp_path, demos)
    loaded = scenes.load_demos("pick_place", str(path), 3)[0]
    (run / "metrics.json").write_text(json.dumps({"dataset_hash": scenes.dataset_hash(loaded)}))
    cfg, got, got_path = side_by_side.run_demos(run)
    assert got_path == str(path) and len(got.lengths) == 3 and cfg["n_demos"] == 3
    assert scenes.dataset_hash(got) == scenes.dataset_hash(loaded)
    changed = demos._replace(phi=demos.phi + 1e-3)
    data.save(path, changed)
    with pytest.raises(ValueError, match="no longer hash to what the run was trained on"):
        side_by_side.run_demos(run)
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "scene": "reach"}))
    with pytest.raises(ValueError, match="expected a run of a"):
        side_by_side.run_demos(run)
    with pytest.raises(ValueError, match="run: expected a `train` run folder"):
        side_by_side.Config(run=str(tmp_path))
    with pytest.raises(ValueError, match=r"hsmm_demos: expected 1\.\.500, got 501"):
        side_by_side.Config(run=str(run), hsmm_demos=501)
    first = scenes.first_demos(got, 2)
    assert all(len(getattr(first, k)) == 2 for k in scenes.PER_DEMO) and np.array_equal(first.phi, got.phi[:2])


def test_method_summary_and_its_plot(tmp_path):
    """Pooled and per-seed success, the median distance and success by grasp mode, counted by hand."""
    success = np.array([[1, 1, 0, 0, 1], [1, 0, 0, 0, 1]], bool)  # 2 seeds x 5 episodes; no side grasp succeeds
    modes = np.array([0, 0, 1, 1, 0])
    dist = np.array([[0.001, 0.002, 0.3, 0.2, 0.004]] * 2)
    st = {k: success for k in ("grasped", "carried", "placed", "released", "success")} | {"xy_err": dist, "closest_xy": dist}
    s = side_by_side.method_summary(success, dist, modes, st)
    assert s["success"]["rate"] == pytest.approx(5 / 10) and s["success"]["per_seed"] == pytest.approx([0.6, 0.4])
    assert s["final_dist_mm_median"] == pytest.approx(4.0)  # of 1, 1, 2, 2, 4, 4, 200, 200, 300, 300
    assert s["success_by"]["grasp_mode"] == {"top": {"rate": pytest.approx(5 / 6), "n": 6},
                                             "side": {"rate": 0.0, "n": 4}}
    assert s["stages"]["grasped"] == pytest.approx(5 / 10) and s["stages_by"]["grasp_mode"]["side"]["grasped"] == 0.0
    one = side_by_side.method_summary(success[0], dist[0], modes, {k: v[0] for k, v in st.items()})  # [E] episodes
    assert one["success"]["n_episodes"] == 5 and one["success"]["per_seed"] == pytest.approx([0.6])
    full = side_by_side.method_summary(np.ones(500, bool), np.zeros(500), np.r_[np.zeros(275, int), np.ones(225, int)], {})
    res = {"scene": "pick_place", "protocol": "random", "n_episodes": 5, "horizon": 9, "armdn": s, "hsmm_plan": one,
           "hsmm_independent": full}  # rates of 0 and 1 (Wilson bounds a rounding error past them)
    png = side_by_side.plot_side_by_side(res, tmp_path / "sbs.png")
    assert png.stat().st_size > 1000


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
