"""The benchmark harness: its records and JSON carry the fields it promises."""

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.core import replay_policy
from envs.run import run_episodes
from experiments import bench_harness

EXAMPLE = Path(__file__).resolve().parents[2] / "experiments" / "results" / "envs" / "pick_place_example.npz"


def test_time_fn_reports_compile_apart_and_statistics(tmp_path):
    calls = []

    def slow_numpy(x):
        calls.append(1)
        time.sleep(0.01)
        return x

    base = bench_harness.time_fn("sleep 10 ms", slow_numpy, np.ones(3), n_runs=5, n_warmup=1, jit=False)
    assert len(calls) == 1 + 1 + 5  # first call, warm-up, timed runs
    assert base["compile_s"] is None
    assert 0.009 < base["min_s"] <= base["median_s"] <= base["max_s"]
    assert base["iqr_s"] >= 0

    f = jax.jit(lambda x: jnp.sin(x) @ x.T)
    rec = bench_harness.time_fn("sin-matmul", f, jnp.ones((64, 64)), n_runs=4, sizes={"n": 64})
    assert rec["compile_s"] > 0 and rec["n_runs"] == 4 and rec["sizes"] == {"n": 64}
    assert rec["device"]["backend"] == jax.default_backend()
    bench_harness.add_ratio(rec, base)
    assert rec["speedup_vs_baseline"] == pytest.approx(base["median_s"] / rec["median_s"])

    path = bench_harness.write_json("unit", [rec, base], out_dir=tmp_path)
    doc = json.loads(path.read_text())
    assert doc["bench"] == "unit" and len(doc["records"]) == 2
    for r in doc["records"]:
        assert set(bench_harness.RECORD_FIELDS) <= set(r)
    assert doc["device"]["device_kind"]
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind
    table = bench_harness.markdown_table(doc["records"])
    assert "sin-matmul" in table and "n=64" in table


def test_time_fn_rejects_zero_runs():
    with pytest.raises(ValueError, match="n_runs"):
        bench_harness.time_fn("x", lambda: 0, n_runs=0, jit=False)


def test_armdn_bench_sizes_build_valid_models():
    """Every suite's sizes give a ModelConfig whose state has the suite's S entries, all predicted."""
    from experiments import bench_armdn

    for name, sz in bench_armdn.SUITES.items():
        cfg = bench_armdn.model_config(sz)
        assert cfg.state_dim == sz["S"] and cfg.out_dim == sz["S"], name


def test_table_from_saved_json(tmp_path):
    """BENCHMARKS-<suite>.md from JSON brought back from another machine: every record, failures as skipped."""
    from experiments import bench

    rec = {"name": "k", "compile_s": 1.0, "median_s": 2e-3, "iqr_s": 1e-4, "sizes": {"B": 4}, "fraction_of_raw": 0.61}
    bench_harness.write_json("envs_gpu", [rec, {"name": "w", "sizes": {}, "error": "no warp"}], out_dir=tmp_path)
    path = bench.table_from_json(tmp_path, "gpu", ["envs", "hsmm_kernels"])
    text = path.read_text()
    assert path.name == "BENCHMARKS-gpu.md"
    assert "| k | B=4 |" in text and "2.000" in text and "61% of raw" in text
    assert "skipped: no warp" in text and "skipped: no hsmm_kernels_gpu.json" in text
    (tmp_path / "hsmm_kernels_gpu.json").write_text("{not json")
    with pytest.raises(ValueError, match="hsmm_kernels_gpu.json"):
        bench.table_from_json(tmp_path, "gpu", ["envs", "hsmm_kernels"])
    with pytest.raises(ValueError, match="no cpu benchmark JSON"):
        bench.table_from_json(tmp_path, "cpu", ["envs"])


def test_replaying_armdns_actions_reproduces_its_closed_loop():
    """The closed-loop benchmark's 'same physics' baseline: replaying the actions armdn sent,
    from the same resets, reaches the same states as the closed loop itself."""
    import envs
    from experiments import bench_closed_loop

    n, horizon = 2, 6
    env = envs.make("pick_place", impl="warp", max_batch=n, horizon=horizon)
    pol, params, weights = bench_closed_loop.armdn_policy(env)
    keys = bench_closed_loop.episode_keys(n, seed=3)
    traj = run_episodes(env, pol, params, keys, horizon)
    qpos, sent = traj.final_obs["qpos"], traj.action
    assert weights == "freshly initialised"
    assert sent.shape == (n, horizon, 8) and float(np.abs(np.diff(np.asarray(sent[..., :7]), axis=1)).max()) > 0
    qpos_replayed = run_episodes(env, replay_policy(), {"actions": sent}, keys, horizon,
                                 params_axis="episode").final_obs["qpos"]
    np.testing.assert_allclose(np.asarray(qpos_replayed), np.asarray(qpos), atol=1e-6)


def test_closed_loop_episodes_are_the_same_at_every_batch_size():
    from experiments import bench_closed_loop

    np.testing.assert_array_equal(jax.random.key_data(bench_closed_loop.episode_keys(3)), jax.random.key_data(bench_closed_loop.episode_keys(8192)[:3]))
    assert bench_closed_loop.episode_keys(9000).shape == (9000,)


def test_closed_loop_bench_rejects_bad_input_before_running(tmp_path):
    import json

    from experiments import bench_closed_loop

    assert bench_closed_loop.parse_scene_paths(["reach=/a", "stack=/b"], "checkpoints") == {"reach": "/a", "stack": "/b"}
    for bad in (["/a"], ["kitchen=/a"], ["reach="]):
        with pytest.raises(ValueError, match="SCENE=PATH"):
            bench_closed_loop.parse_scene_paths(bad, "checkpoints")
    with pytest.raises(ValueError, match="suite"):
        bench_closed_loop.run("tpu", tmp_path)
    with pytest.raises(ValueError, match="missing path"):
        bench_closed_loop.run("smoke", tmp_path, checkpoints={"reach": str(tmp_path / "nothing")})
    (tmp_path / "reach.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="object-centric|exist for"):
        bench_closed_loop.run("smoke", tmp_path, hsmm_skills={"reach": str(tmp_path / "reach.npz")})
    with pytest.raises(ValueError, match="not a readable skills file"):
        bench_closed_loop.run("smoke", tmp_path, hsmm_skills={"stack": str(tmp_path / "reach.npz")})
    saved = tmp_path / "closed_loop_smoke.json"
    saved.write_text(json.dumps({"device": {"device_kind": "an accelerator from elsewhere"}, "records": []}))
    with pytest.raises(ValueError, match="an accelerator from elsewhere.*file is left as it is"):
        bench_closed_loop.run("smoke", tmp_path, resume=True)
    assert "elsewhere" in saved.read_text()


@pytest.mark.slow
def test_closed_loop_suite_runs_every_row_and_resumes_without_rerunning(tmp_path):
    """The smoke suite in pick_place with learned skills: every row is measured once, the ratios
    are those of the medians, and --resume keeps the finished cases instead of timing them again."""
    from experiments import bench_closed_loop
    from hsmm import scenes

    demos = scenes.load_demos("pick_place", str(EXAMPLE), n=4)
    skills = scenes.save_model(tmp_path / "skills_pick_place.npz",
                               scenes.learn_skills("pick_place", demos, (4, 2, 3, 2, 3), n_iter=3, n_init=1))
    recs = bench_closed_loop.run("smoke", tmp_path, scenes=("pick_place",), hsmm_skills={"pick_place": str(skills)})
    by = {r["policy"]: r for r in recs}
    assert set(by) == {"C MuJoCo fixed targets", "C MuJoCo + armdn (jitted JAX per step)", "hsmm plan (planning)",
                       "raw MJX", "armdn", "armdn's actions replayed", "hsmm plan replayed"}
    assert not any("skipped" in r for r in recs)
    raw, arm, same = by["raw MJX"], by["armdn"], by["armdn's actions replayed"]
    assert arm["fraction_of_raw"] == pytest.approx(raw["median_s"] / arm["median_s"])
    assert arm["fraction_of_same_physics"] == pytest.approx(same["median_s"] / arm["median_s"])
    assert by["hsmm plan (planning)"]["plans_per_s"] == pytest.approx(2 / by["hsmm plan (planning)"]["median_s"])
    saved = json.loads((tmp_path / "closed_loop_smoke.json").read_text())["records"]
    assert [r["median_s"] for r in saved] == [r["median_s"] for r in recs]
    again = bench_closed_loop.run("smoke", tmp_path, scenes=("pick_place",), resume=True)
    assert [r["median_s"] for r in again] == [r["median_s"] for r in recs]


def test_bench_command_checks_the_closed_loop_paths_before_running():
    from experiments import bench

    assert bench.Config(checkpoints=("pick_place=/ckpt",)).checkpoints == ("pick_place=/ckpt",)
    with pytest.raises(ValueError, match="SCENE=PATH"):
        bench.Config(checkpoints=("/ckpt",))
    with pytest.raises(ValueError, match="SCENE=PATH"):
        bench.Config(hsmm_skills=("kitchen=skills.npz",))


def test_chunked_cpu_plans_are_the_plans_of_the_whole_batch(tmp_path, monkeypatch):
    """On the CPU the benchmark plans in chunks (the last one padded): the same plans as one call."""
    import envs
    from experiments import bench_closed_loop
    from hsmm import scene_planner, scenes

    model = scenes.learn_skills("pick_place", scenes.load_demos("pick_place", str(EXAMPLE), n=4), (4, 2, 3, 2, 3),
                                n_iter=3, n_init=1)
    env = envs.make("pick_place", impl="warp", max_batch=3, horizon=5)
    keys = bench_closed_loop.episode_keys(3)
    monkeypatch.setattr(bench_closed_loop, "CPU_PLAN_CHUNK", 2)
    rec, acts = bench_closed_loop.hsmm_plans(env, model, keys, n_runs=1)
    assert rec["sizes"]["batch"] == 2 and acts.shape == (3, 5, 8)
    init = scene_planner.initial_conditions(env, jax.vmap(lambda k: jax.random.split(k, 3)[0])(keys))
    whole = np.asarray(scene_planner.plan_batch(model, env, init).actions)
    # float32 IK iterations round differently in batches of other sizes (a few 1e-5 rad); a chunk
    # planned for the wrong episodes would differ by the episodes' spread, far more
    np.testing.assert_allclose(np.asarray(acts), whole, atol=1e-4)
    assert np.abs(whole[1:] - whole[:1]).max() > 1e-2


def test_loop_bodies_finds_each_scan_with_its_trip_count_and_work():
    """One loop per scan level, the trip counts of the scans, work in every body, none without a
    scan; a body that computes more separate reductions has at least as many work instructions."""
    from jax import lax

    def one(x):
        return lax.scan(lambda c, xt: (c + jnp.max(xt), None), 0.0, x)[0]

    def three(x):
        return lax.scan(lambda c, xt: (c + jnp.max(xt) * jnp.sum(jnp.exp(xt - c)) + jnp.min(xt), None), 0.0, x)[0]

    def nested(x):
        inner = lambda c, xt: (c * 2 + jnp.sum(xt), None)
        return lax.scan(lambda c, xs: (lax.scan(inner, c, xs)[0], None), 0.0, x)[0]

    hlo = lambda f, x: jax.jit(f).lower(x).compile().as_text()
    x = jnp.ones((7, 5, 3))
    (l1,) = bench_harness.loop_bodies(hlo(one, x))
    (l3,) = bench_harness.loop_bodies(hlo(three, x))
    assert l1["trip_count"] == l3["trip_count"] == 7
    assert 1 <= l1["ops"] <= l3["ops"] and l1["ops"] == sum(l1["by_opcode"].values())
    loops = bench_harness.loop_bodies(hlo(nested, x))
    assert sorted(lp["trip_count"] for lp in loops) == [5, 7] and all(lp["ops"] >= 1 for lp in loops)
    assert bench_harness.loop_bodies(hlo(lambda x: jnp.sum(x * 2), x)) == []


def test_device_tag_names_the_chip_and_records_the_matmul_precision():
    """File-name tags: "cpu", or a GPU's chip from its device kind; the device record names the
    default matmul precision the process runs under."""
    import jax

    from experiments import bench_harness

    assert bench_harness.device_tag({"backend": "gpu", "device_kind": "NVIDIA H100 80GB HBM3"}) == "h100"
    assert bench_harness.device_tag({"backend": "gpu", "device_kind": "NVIDIA H200"}) == "h200"
    assert bench_harness.device_tag({"backend": "cpu", "device_kind": "cpu"}) == "cpu"
    with jax.default_matmul_precision("highest"):
        assert bench_harness.device_info()["default_matmul_precision"] == "highest"
