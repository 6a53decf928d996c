"""The physics-budget study's fidelity measures, checked against C MuJoCo."""

from __future__ import annotations

import numpy as np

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
    another kind of device, or one that cannot be read, gives none."""
    import json

    path = tmp_path / "physics_budget_cpu.json"
    device = {"device_kind": "cpu"}
    path.write_text(json.dumps({"device": device, "args": {"episodes": 200},
                                "candidates": {"reference": {"overrides": {}, "scenes": {}}}}))
    kept = physics_budget.previous_candidates(path, device)
    assert kept == {"reference": {"overrides": {}, "scenes": {}, "args": {"episodes": 200}}}
    assert physics_budget.previous_candidates(path, {"device_kind": "NVIDIA H100 80GB HBM3"}) == {}
    path.write_text("{not json")
    assert physics_budget.previous_candidates(path, device) == {}
