"""The physics-budget study's fidelity measures, checked against C MuJoCo."""

from __future__ import annotations

import pytest

from experiments.studies import physics_budget


def test_gap_to_c_mujoco_is_small_for_the_reference_and_grows_with_the_time_step():
    """Replayed in C MuJoCo from the same reset, the reference physics' demonstration stays
    within float32 noise of it (so the replay is aligned step for step); with 2 physics steps per
    control step in place of 5 the gap is larger, and C MuJoCo counts fewer physics steps."""
    ref = physics_budget.fidelity("pick_place", {}, episodes=2, replay=1, batch=2, seed=0)
    big = physics_budget.fidelity("pick_place", {"sim_dt": 0.0125}, episodes=2, replay=1, batch=2, seed=0)
    g, h = ref["gap_to_c_mujoco"], big["gap_to_c_mujoco"]
    assert g["block_m_max"] < 1e-4 and g["arm_rad_max"] < 1e-4, g
    assert h["arm_rad_max"] > 10 * g["arm_rad_max"], (g, h)
    assert (ref["n_substeps"], big["n_substeps"]) == (5, 2)
    for r in (ref, big):
        it = r["c_solver_iterations"]
        assert 0 < it["mean_per_step"] <= it["batch_max_per_step"] <= it["limit"] == 5
        assert r["expert_success"]["n_episodes"] == 2 and 0 <= r["expert_success"]["rate"] <= 1


def test_a_rerun_keeps_the_candidates_it_does_not_name(tmp_path):
    """An earlier file's candidates come back with the arguments they ran with; a file from
    another kind of device or another default matmul precision, or one that cannot be read,
    gives none."""
    import json

    path = tmp_path / "physics_budget_cpu.json"
    device = {"device_kind": "cpu"}
    path.write_text(json.dumps({"device": device, "args": {"episodes": 200},
                                "candidates": {"reference": {"overrides": {}, "scenes": {}}}}))
    kept = physics_budget.previous_candidates(path, device)
    assert kept == {"reference": {"overrides": {}, "scenes": {}, "args": {"episodes": 200}}}
    assert physics_budget.previous_candidates(path, {"device_kind": "NVIDIA H100 80GB HBM3"}) == {}
    assert physics_budget.previous_candidates(path, {**device, "default_matmul_precision": "highest"}) == {}
    path.write_text("{not json")
    assert physics_budget.previous_candidates(path, device) == {}


def test_a_speed_only_run_times_the_named_batches_and_leaves_the_fidelity_file_alone(tmp_path, monkeypatch):
    """`--speed-only true` runs no fidelity, times the sweep at each of `--speed-batches` with
    each candidate's overrides (no expert with `--speed-expert false`), and writes the `_speed`
    file: an existing fidelity file of the same device comes through byte for byte."""
    import json

    calls = []

    def fake_bench(scene, impl, batch, n_steps, n_runs, **ov):
        calls.append((scene, impl, batch, ov))
        return {"env_steps_per_s": float(batch)}

    def no_fidelity(*args, **kwargs):
        raise AssertionError("a speed-only run measured fidelity")

    monkeypatch.setattr(physics_budget, "bench_mjx", fake_bench)
    monkeypatch.setattr(physics_budget, "fidelity", no_fidelity)
    monkeypatch.setattr(physics_budget, "expert_speed", no_fidelity)
    fidelity_file = tmp_path / "physics_budget_cpu.json"
    fidelity_file.write_text('{"kept": true}')
    res = physics_budget.study(["--scenes", "pick_place", "--candidates", "reference", "solver limits",
                                "--speed-only", "true", "--speed-batches", "8", "16", "--speed-expert", "false",
                                "--out", str(tmp_path)])
    assert fidelity_file.read_text() == '{"kept": true}'
    saved = json.loads((tmp_path / "physics_budget_cpu_speed.json").read_text())
    assert saved["candidates"] == json.loads(json.dumps(res["candidates"]))
    assert calls == [("pick_place", "jax", b, physics_budget.CANDIDATES[c]) for c in ("reference", "solver limits")
                     for b in (8, 16)]
    assert saved["candidates"]["solver limits"]["scenes"]["pick_place"]["speed"] == {"8": {"sweep": 8.0},
                                                                                     "16": {"sweep": 16.0}}


def test_a_rerun_of_a_candidate_on_one_scene_keeps_its_other_scenes():
    """A candidate measured earlier on pick_place and now on stack keeps its pick_place entry,
    with the arguments it ran with; an earlier row with other overrides is not mixed in."""
    prev = {"overrides": {}, "args": {"episodes": 8}, "scenes": {"pick_place": {"speed": 1}, "stack": {"speed": 2}}}
    assert physics_budget.kept_scenes(prev, {}, ["stack"]) == {"pick_place": {"speed": 1, "args": {"episodes": 8}}}
    assert physics_budget.kept_scenes(prev, {}, ["pick_place", "stack"]) == {}
    assert physics_budget.kept_scenes(prev, {"sim_dt": 0.0125}, ["stack"]) == {}
    assert physics_budget.kept_scenes(None, {}, ["stack"]) == {}


def test_impossible_counts_are_an_error_before_any_simulation(capsys):
    for flag in ("--episodes", "--batch", "--hsmm-batch"):
        with pytest.raises(SystemExit):
            physics_budget.study([flag, "0"])
        assert flag in capsys.readouterr().err


def test_a_backend_other_than_auto_reaches_the_scenes_and_names_its_file(tmp_path, monkeypatch):
    """`--backend jax` builds the fidelity rows' scenes with impl="jax" on top of each candidate's
    overrides, writes `physics_budget_<device>_jax.json` and leaves the auto file alone."""
    import json

    seen = []

    def fake_fidelity(scene, overrides, episodes, replay, batch, seed):
        seen.append((scene, overrides))
        return {"expert_success": {"rate": 1.0, "ci95": [1.0, 1.0]},
                "gap_to_c_mujoco": {"block_m_median": 0.0, "block_m_max": 0.0, "arm_rad_median": 0.0},
                "c_solver_iterations": {"mean_per_step": 1.0, "batch_max_per_step": 1.0}}

    monkeypatch.setattr(physics_budget, "fidelity", fake_fidelity)
    auto_file = tmp_path / "physics_budget_cpu.json"
    auto_file.write_text('{"kept": true}')
    physics_budget.study(["--scenes", "stack", "--candidates", "reference", "solver limits", "--backend", "jax",
                          "--out", str(tmp_path)])
    assert seen == [("stack", {**physics_budget.CANDIDATES[c], "impl": "jax"}) for c in ("reference", "solver limits")]
    assert auto_file.read_text() == '{"kept": true}'
    saved = json.loads((tmp_path / "physics_budget_cpu_jax.json").read_text())
    assert saved["args"]["backend"] == "jax" and set(saved["candidates"]) == {"reference", "solver limits"}
    assert physics_budget.study_env("stack", 2, {"impl": "jax"}).impl == "jax"
