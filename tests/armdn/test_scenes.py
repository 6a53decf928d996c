"""armdn in the scenes (armdn.scenes): variants, head groups, and the train / eval / sweep / plot commands."""

import dataclasses
import json
import time

import jax
import numpy as np
import pytest

from armdn import checkpoint, scenes, train
from experiments import evaluate, plot, sweep
import experiments.train
from tests.helpers import assert_trees_close


def test_variants_differ_in_head_and_schedule_only():
    hyper = scenes.Hyper(v=7)
    cfgs = {v: scenes.train_config(v, "pick_place", hyper) for v in scenes.VARIANTS}
    assert {v: (c.model.head, c.unroll.v) for v, c in cfgs.items()} == {
        "lstm": ("mse", 0), "ac_lstm": ("mse", 7), "lstm_mdn": ("mdn", 0), "ac_lstm_mdn": ("mdn", 7)}
    assert len({(c.model.hidden, c.n_steps, c.learning_rate, c.model.n_phi) for c in cfgs.values()}) == 1
    with pytest.raises(ValueError, match="variant"):
        scenes.train_config("gru", "reach")


def test_change_step():
    g = np.zeros((10, 3))
    assert plot.change_step(g) == 10
    g[4:] = 1.0
    assert plot.change_step(g) == 4


def test_configs_reject_bad_input(tmp_path):
    with pytest.raises(ValueError, match="scenes"):
        sweep.Config(scenes=("fly",))
    with pytest.raises(ValueError, match="n_demos"):
        sweep.Config(n_demos=(501,))
    with pytest.raises(ValueError, match="lr_scales"):
        sweep.Config(lr_scales=(0.0,))
    with pytest.raises(ValueError, match="weight_decay"):
        sweep.Config(weight_decay=-0.1)
    with pytest.raises(ValueError, match="chunk_steps"):
        sweep.Config(chunk_steps=-5)
    with pytest.raises(ValueError, match="demos"):
        experiments.train.Config(demos=str(tmp_path / "missing.npz"))
    with pytest.raises(ValueError, match="run"):
        evaluate.Config(run=str(tmp_path))
    with pytest.raises(ValueError, match="run"):
        plot.Config(run=str(tmp_path / "nope"))


def test_head_groups_pair_the_variants_of_one_head():
    assert scenes.head_groups(("ac_lstm_mdn", "lstm", "lstm_mdn", "ac_lstm")) == [("ac_lstm_mdn", "lstm_mdn"), ("lstm", "ac_lstm")]
    assert scenes.group_config(("lstm", "ac_lstm"), "reach").unroll.v == scenes.Hyper.v
    assert scenes.group_config(("lstm",), "reach").unroll.v == 0
    with pytest.raises(ValueError, match="variant"):
        scenes.head_groups(("gru",))
    with pytest.raises(ValueError, match="one head"):
        scenes.train_group(("lstm", "ac_lstm_mdn"), "reach", None, [0])


def test_a_group_trains_each_point_as_its_variant_alone(reach_demos):
    demos, _ = scenes.load_demos("reach", str(reach_demos / "reach.npz"), 4)
    hyper = scenes.Hyper(hidden=8, n_components=2, n_steps=3)
    data = train.data_from_demos(demos, scenes.train_config("lstm_mdn", "reach", hyper).model)
    points, res = scenes.train_group(("lstm_mdn", "ac_lstm_mdn"), "reach", data, [0, 1], hyper=hyper)
    assert points == [scenes.Point("lstm_mdn", 1.0, 0), scenes.Point("lstm_mdn", 1.0, 1), scenes.Point("ac_lstm_mdn", 1.0, 0),
                      scenes.Point("ac_lstm_mdn", 1.0, 1)]
    for i in (1, 2):
        v, _, seed = points[i]
        alone = jax.jit(train.make_train(scenes.train_config(v, "reach", hyper)))(jax.random.key(seed), data)
        assert_trees_close(scenes.seed_state(res.state, i).params, alone.state.params, rtol=1e-4, atol=1e-6)


def _sequences(n, t, lengths, seed):
    """n random pick_place-sized sequences padded to t steps, with the given lengths."""
    dims = scenes.envs.state_dims("pick_place")
    s = 7 + 1 + dims["n_phi"] + dims["n_psi"]
    states = np.random.default_rng(seed).normal(size=(n, t, s)).astype(np.float32)
    return train.TrainData(states, np.asarray(lengths, np.int32))


def test_programs_of_two_scenes_train_as_one_and_each_as_alone():
    """pick_place held 5 steps and stacking held 3 steps past longer demonstrations reach one
    horizon (14): their programs merge into one, and each point equals its variant trained alone
    on its own data with its own hold steps (hold_at_end inside the program, the padding kept)."""
    a = _sequences(4, 12, [9, 7, 9, 8], 0)     # longest 9 + 5 = 14
    b = _sequences(4, 11, [11, 10, 6, 11], 1)  # longest 11 + 3 = 14
    hyp_a = scenes.Hyper(hidden=8, n_components=2, n_steps=3, batch_size=2, hold_steps=5, feedback="sample")
    hyp_b = scenes.Hyper(hidden=8, n_components=2, n_steps=3, batch_size=2, hold_steps=3, feedback="sample")
    group = ("lstm_mdn", "ac_lstm_mdn")
    progs = [scenes.group_program(group, "pick_place", a, [0, 1], (1.0,), hyp_a),
             scenes.group_program(group, "stack", b, [2], (1.0, 0.5), hyp_b),
             scenes.group_program(group, "stack", b, [0], (1.0,), scenes.Hyper(hidden=8, n_components=2, n_steps=3))]
    assert scenes.merge_programs(progs) == [[0, 1], [2]]
    assert progs[0].args[1].states.shape == (4, 14, 21)
    merged = scenes.train_programs(progs[:2])
    for prog, res, data, hyper, scene in zip(progs, merged, (a, b), (hyp_a, hyp_b), ("pick_place", "stack")):
        assert np.asarray(res.metrics["loss"]).shape == (len(prog.points), 3)
        for i, (v, lr, seed) in enumerate(prog.points):
            alone = jax.jit(train.make_train(scenes.train_config(v, scene, hyper)))(jax.random.key(seed), data, lr)
            np.testing.assert_allclose(np.asarray(res.metrics["loss"])[i], np.asarray(alone.metrics["loss"]),
                                       rtol=1e-4, atol=1e-5)
            assert_trees_close(scenes.seed_state(res.state, i).params, alone.state.params, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="one config"):
        scenes.train_programs([progs[0], progs[2]])
    with pytest.raises(ValueError, match="at least one"):
        scenes.train_programs([])


@pytest.mark.slow
def test_sweep_trains_every_point_as_the_direct_run_and_writes_results(reach_demos, tmp_path):
    cfg = sweep.Config(scenes=("reach",), variants=("ac_lstm_mdn", "lstm_mdn"), seeds=2, lr_scales=(1.0, 0.5),
                       demos_dir=str(reach_demos), n_demos=(4,), hidden=8, n_components=2, n_steps=4, episodes=3,
                       eval_batch=3, how=("mean", "sample"), out=str(tmp_path))
    res = sweep.run(cfg)
    (run_dir,) = tmp_path.glob("sweep-*")
    assert [(c["variant"], c["lr_scale"], c["eval_how"]) for c in res["cells"]] == [
        (v, lr, how) for how in ("mean", "sample") for v in ("ac_lstm_mdn", "lstm_mdn") for lr in (1.0, 0.5)]
    assert all(c["trained_with"] == ["ac_lstm_mdn", "lstm_mdn"] for c in res["cells"])  # one program
    res["cells"] = [c for c in res["cells"] if c["variant"] == "ac_lstm_mdn"]
    assert len({sweep.row_label(c) for c in res["cells"]}) == 4
    assert res["cells"][0]["final_dist_cm_median"] != res["cells"][2]["final_dist_cm_median"]  # sampled, not the mean
    with np.load(run_dir / "examples_reach_ac_lstm_mdn_random_n4_sample.npz") as f:
        assert f["ee_pos"].shape[:2] == (4, 3) and f["lr_scale"].tolist() == [1.0, 1.0, 0.5, 0.5]
    assert all(c["success"]["n_episodes"] == 6 and c["horizon"] > c["longest_demo"] for c in res["cells"])
    saved_cells = json.loads((run_dir / "results.json").read_text())["cells"]
    assert [c for c in saved_cells if c["variant"] == "ac_lstm_mdn"] == json.loads(json.dumps(res["cells"]))
    # sweep point 3 of each variant = (seed 1, lr x0.5): equal to training that point on its own
    demos, _ = scenes.load_demos("reach", str(reach_demos / "reach.npz"), 4)
    for v in ("ac_lstm_mdn", "lstm_mdn"):
        tcfg = scenes.train_config(v, "reach", cfg.hyper())
        direct = jax.jit(train.make_train(tcfg))(jax.random.key(1), train.data_from_demos(demos, tcfg.model), 0.5)
        cell_run = run_dir / "runs" / f"reach_{v}_random_n4_lrx0.5"
        saved, saved_cfg = checkpoint.restore_checkpoint(cell_run / "checkpoints" / "seed_1")
        assert saved_cfg == tcfg
        assert_trees_close(saved.params, direct.state.params, rtol=1e-4, atol=1e-6)
        # the cell's folder reads as a `train` run: both seeds, its settings, the data it was trained on
        restored_cfg, states = evaluate.restore_seeds(cell_run)
        assert restored_cfg == tcfg and np.asarray(states.step).tolist() == [4, 4]
        assert_trees_close(scenes.seed_state(states, 1).params, direct.state.params, rtol=1e-4, atol=1e-6)
        settings = json.loads((cell_run / "config.json").read_text())
        assert (settings["scene"], settings["variant"], settings["n_demos"], settings["seeds"]) == ("reach", v, 4, 2)
        assert settings["learning_rate"] == pytest.approx(0.5 * cfg.learning_rate)
        assert settings["demos"] == str(reach_demos / "reach.npz")
        metrics = json.loads((cell_run / "metrics.json").read_text())
        assert metrics["dataset_hash"] == scenes.dataset_hash(demos)
        (cell,) = [c for c in saved_cells if (c["variant"], c["lr_scale"], c["eval_how"]) == (v, 0.5, "mean")]
        assert metrics["loss_last"] == pytest.approx(cell["loss_last"])
    plots = plot.run(plot.Config(run=str(run_dir)))["plots"]
    assert any(p.endswith("success.png") for p in plots) and any("adaptation_reach" in p for p in plots)


@pytest.mark.slow
def test_a_sweep_trains_both_protocols_held_to_one_horizon_as_one_program(reach_demos, tmp_path):
    """Two datasets of one shape (the paper protocol's here: the random one's demonstrations in
    reverse order) held to one horizon: one program, and each cell's models as trained alone."""
    import shutil

    from envs import data as envs_data
    demos_dir = tmp_path / "demos"
    shutil.copytree(reach_demos, demos_dir)
    rand = envs_data.load(demos_dir / "reach.npz")
    n = len(rand.lengths)  # the fields of one entry per demonstration, reversed
    envs_data.save(demos_dir / "reach_paper.npz",
                   type(rand)(*(x[::-1] if np.ndim(x) and len(x) == n and k != "frame_names" else x
                                for k, x in rand._asdict().items()))._replace(protocol=np.asarray("paper")))
    horizon = int(np.asarray(rand.lengths).max()) + 5
    cfg = sweep.Config(scenes=("reach",), protocols=("random", "paper"), variants=("ac_lstm_mdn",), seeds=1,
                       demos_dir=str(demos_dir), n_demos=(4,), hidden=8, n_components=2, n_steps=3, hold_to=horizon,
                       episodes=2, eval_batch=2, out=str(tmp_path / "out"))
    res = sweep.run(cfg)
    names = ["reach_ac_lstm_mdn_random_n4", "reach_ac_lstm_mdn_paper_n4"]
    assert [c["protocol"] for c in res["cells"]] == ["random", "paper"]
    assert all(c["program"] == names and c["held_to"] == horizon for c in res["cells"])
    assert res["cells"][0]["train_s"] == res["cells"][1]["train_s"]
    (run_dir,) = (tmp_path / "out").glob("sweep-*")
    for protocol in ("random", "paper"):
        demos, _ = scenes.load_demos("reach", sweep.demos_path(str(demos_dir), "reach", protocol), 4, protocol=protocol)
        tcfg = scenes.train_config("ac_lstm_mdn", "reach", cfg.hyper())
        alone = jax.jit(train.make_train(tcfg))(jax.random.key(0), train.data_from_demos(demos, tcfg.model))
        saved, _ = checkpoint.restore_checkpoint(run_dir / "runs" / f"reach_ac_lstm_mdn_{protocol}_n4" / "checkpoints" / "seed_0")
        assert_trees_close(saved.params, alone.state.params, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="hold_steps, hold_to"):
        sweep.Config(hold_steps=3, hold_to=horizon)


@pytest.mark.slow
def test_a_sweep_stopped_between_readings_keeps_the_first(reach_demos, tmp_path, monkeypatch):
    calls = []
    real_evaluate = sweep.evaluation.evaluate

    def evaluate_then_stop(*args, **kwargs):
        calls.append(kwargs["how"])
        if len(calls) > 1:
            raise KeyboardInterrupt  # as a time limit would stop it
        return real_evaluate(*args, **kwargs)

    monkeypatch.setattr(sweep.evaluation, "evaluate", evaluate_then_stop)
    cfg = sweep.Config(scenes=("reach",), variants=("ac_lstm_mdn",), seeds=1, demos_dir=str(reach_demos), n_demos=(4,),
                       hidden=8, n_components=2, n_steps=2, episodes=2, eval_batch=2, how=("mean", "mode"),
                       out=str(tmp_path))
    with pytest.raises(KeyboardInterrupt):
        sweep.run(cfg)
    (run_dir,) = tmp_path.glob("sweep-*")
    saved = json.loads((run_dir / "results.json").read_text())["cells"]
    assert calls == ["mean", "mode"] and [c["eval_how"] for c in saved] == ["mean"]
    assert saved[0]["success"]["n_episodes"] == 2 and (run_dir / "results.md").exists()


@pytest.mark.slow
def test_a_resumed_sweep_reports_the_training_seconds_of_every_call(reach_demos, tmp_path, monkeypatch, capsys):
    """A sweep with --resume-dir stopped in its evaluation and run again trains nothing more, and
    its cell's train_s is the checkpoint's count of the first call's training, not the second's.
    Written to a log (no terminal), the first call reports each chunk it trained."""
    real_evaluate = sweep.evaluation.evaluate

    def stop(*args, **kwargs):
        raise KeyboardInterrupt  # as a time limit would stop it

    monkeypatch.setattr(sweep.evaluation, "evaluate", stop)
    resume = tmp_path / "resume"
    cfg = sweep.Config(scenes=("reach",), variants=("ac_lstm_mdn",), seeds=1, demos_dir=str(reach_demos), n_demos=(4,),
                       hidden=8, n_components=2, n_steps=2, chunk_steps=1, resume_dir=str(resume), episodes=2,
                       eval_batch=2, out=str(tmp_path / "out"))
    with pytest.raises(KeyboardInterrupt):
        sweep.run(cfg)
    log = capsys.readouterr().out
    assert "trained 1 of 2 steps" in log and "trained 2 of 2 steps" in log
    (ckpt,) = resume.glob("program_*.npz")
    with np.load(ckpt) as z:
        first_s = float(z["train_s"])
    monkeypatch.setattr(sweep.evaluation, "evaluate", real_evaluate)
    (cell,) = sweep.run(cfg)["cells"]
    with np.load(ckpt) as z:
        assert float(z["train_s"]) == first_s  # nothing trained again
    assert cell["train_s"] == pytest.approx(first_s) and first_s > 0


@pytest.mark.slow
def test_train_then_eval_commands(reach_demos, tmp_path):
    m = experiments.train.run(experiments.train.Config(scene="reach", variant="lstm", demos=str(reach_demos / "reach.npz"), n_demos=3, seeds=2,
                                                       hidden=8, n_steps=3, out=str(tmp_path)))
    (run_dir,) = tmp_path.glob("train-reach-lstm-*")
    assert m["n_demos"] == 3 and len(m["loss_last"]) == 2
    tcfg, states = evaluate.restore_seeds(run_dir)
    assert tcfg.model.head == "mse" and np.asarray(states.step).tolist() == [3, 3]
    summary = evaluate.run(evaluate.Config(run=str(run_dir), episodes=2, batch=2, horizon=12))
    assert summary["success"]["n_episodes"] == 4 and summary["horizon"] == 12
    with np.load(run_dir / "examples.npz") as f:
        assert f["ee_pos"].shape == (2, 2, 12, 3) and f["gripper"].shape == (2, 2, 12)  # seeds, episodes
    assert (run_dir / "adaptation.png").stat().st_size > 0


def test_phi_jacobian_is_minus_the_end_effector_jacobian_of_c_mujoco(reach_demos):
    """Every phi point relative to the end effector moves by -d x_ee / d q: central differences
    of C MuJoCo's site position; a point in the closed hand does not move, nor do the entries
    after the points."""
    import mujoco

    from envs import data, sawyer

    demos = data.load(reach_demos / "reach.npz")
    tcfg = scenes.train_config("ac_lstm_mdn", "reach")
    jac = scenes.phi_jacobian(demos, tcfg.model)
    N, T = np.asarray(demos.qpos).shape[:2]
    assert jac.shape == (N, T, 3, 7)
    m = sawyer.load_model("sawyer")
    d = mujoco.MjData(m)
    adr = [m.jnt_qposadr[m.joint(n).id] for n in sawyer.ARM_JOINTS]
    site = m.site(sawyer.EE_SITE).id

    def ee(q):
        d.qpos[:] = 0
        d.qpos[adr] = q
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[site].copy()

    eps = 1e-5
    for n, t in [(0, 0), (1, 20), (3, T - 1)]:
        q = np.asarray(demos.qpos[n, t], np.float64)
        fd = np.stack([(ee(q + eps * e) - ee(q - eps * e)) / (2 * eps) for e in np.eye(7)], axis=1)
        np.testing.assert_allclose(jac[n, t], -fd, atol=2e-4)
    # pick_place layout: the block in the closed hand is carried (0), the target is not, yaw entries are 0
    mc = scenes.train_config("ac_lstm_mdn", "pick_place").model
    qpos = np.asarray(demos.qpos[:1, :2])
    ee_pos = np.asarray(demos.ee_pos[:1, :2])
    far = ee_pos + np.array([0.0, 0.0, 0.2])
    phi = np.concatenate([ee_pos + 0.01, far, np.ones((1, 2, 2))], axis=-1)  # block 1.7 cm from the hand
    fake = demos._replace(qpos=qpos, ee_pos=ee_pos, phi=phi, gripper=np.array([[0.0, 1.0]]))
    pj = scenes.phi_jacobian(fake, mc)
    np.testing.assert_allclose(pj[0, 0, 0:3], jac[0, 0], atol=1e-5)   # gripper open: the block stays put
    np.testing.assert_array_equal(pj[0, 1, 0:3], 0.0)                 # closed around it: carried
    np.testing.assert_allclose(pj[0, :, 3:6], jac[0, :2], atol=1e-5)  # the target stays put
    np.testing.assert_array_equal(pj[..., 6:, :], 0.0)


def test_programs_trained_in_chunks_resume_and_equal_the_uninterrupted_run(tmp_path):
    """Chunks of 3 steps of a 7-step merged program, stopped after the first chunk and called
    again, continue from the written state and end where the one-program run ends."""
    a = _sequences(4, 12, [9, 7, 9, 8], 0)
    b = _sequences(4, 11, [11, 10, 6, 11], 1)
    hyp_a = scenes.Hyper(hidden=8, n_components=2, n_steps=7, batch_size=2, hold_steps=5, feedback="sample",
                         lr_schedule="cosine")
    hyp_b = dataclasses.replace(hyp_a, hold_steps=3)
    group = ("lstm_mdn", "ac_lstm_mdn")
    progs = [scenes.group_program(group, "pick_place", a, [0, 1], (1.0,), hyp_a),
             scenes.group_program(group, "stack", b, [2], (1.0, 0.5), hyp_b)]
    whole = scenes.train_programs(progs)

    class Stop(Exception):
        pass

    seen = []

    def stop_after_first(done, total):
        seen.append((done, total))
        raise Stop

    with pytest.raises(Stop):
        scenes.train_programs(progs, chunk_steps=3, resume_dir=tmp_path, progress=stop_after_first)
    assert seen == [(3, 7)] and len(list(tmp_path.glob("program_*.npz"))) == 1
    first_s = scenes.checkpoint_train_s(progs, tmp_path)
    assert first_s > 0 and scenes.checkpoint_train_s(progs, tmp_path / "elsewhere") is None
    steps = []
    t0 = time.perf_counter()
    resumed = scenes.train_programs(progs, chunk_steps=3, resume_dir=tmp_path, progress=lambda d, t: steps.append(d))
    second_s = time.perf_counter() - t0
    assert steps == [6, 7]  # the first chunk was not run again
    # the recorded seconds are both calls' training: the first call's plus at most the second's
    assert first_s < scenes.checkpoint_train_s(progs, tmp_path) <= first_s + second_s
    for w, r in zip(whole, resumed):
        np.testing.assert_allclose(np.asarray(r.metrics["loss"]), np.asarray(w.metrics["loss"]), rtol=1e-5)
        assert_trees_close(r.state, w.state, rtol=1e-4, atol=1e-6)
    again = scenes.train_programs(progs, chunk_steps=3, resume_dir=tmp_path, progress=lambda d, t: steps.append(-1))
    assert steps == [6, 7]  # complete: nothing trains
    np.testing.assert_array_equal(np.asarray(again[0].metrics["loss"]), np.asarray(resumed[0].metrics["loss"]))
    # another program (other seeds) does not read this one's file; a corrupt file is named
    other = [scenes.group_program(group, "pick_place", a, [5], (1.0,), hyp_a)]
    assert scenes.train_programs(other, chunk_steps=7, resume_dir=tmp_path)[0].metrics["loss"].shape == (2, 7)
    for f in tmp_path.glob("program_*.npz"):
        f.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="delete it"):
        scenes.train_programs(progs, chunk_steps=3, resume_dir=tmp_path)
    with pytest.raises(ValueError, match="chunk_steps"):
        scenes.train_programs(progs, chunk_steps=-1)
