"""The armdn paper experiment: variants, intervals, and the train / eval / sweep / plot commands."""

import json

import jax
import numpy as np
import pytest
import scipy.stats

from armdn import train as T
from experiments import armdn_paper as A
from experiments import evaluate as E
from experiments import plot as PL
from experiments import sweep as S
from experiments import train as TR
from tests.helpers import assert_trees_close


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (512, 1000), (999, 1002)])
def test_wilson_interval_matches_scipy(k, n):
    ci = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(A.wilson_interval(k, n), (ci.low, ci.high), rtol=1e-6, atol=1e-9)
    s = A.success_summary(np.arange(n) < k)
    assert s["rate"] == k / n and s["n_episodes"] == n


def test_variants_differ_in_head_and_schedule_only():
    hyper = A.Hyper(v=7)
    cfgs = {v: A.train_config(v, "pick_place", hyper) for v in A.VARIANTS}
    assert {v: (c.model.head, c.unroll.v) for v, c in cfgs.items()} == {
        "lstm": ("mse", 0), "ac_lstm": ("mse", 7), "lstm_mdn": ("mdn", 0), "ac_lstm_mdn": ("mdn", 7)}
    assert len({(c.model.hidden, c.n_steps, c.learning_rate, c.model.n_phi) for c in cfgs.values()}) == 1
    with pytest.raises(ValueError, match="variant"):
        A.train_config("gru", "reach")


def test_final_distance_per_scene():
    obs = {"ee_pos": np.array([[0.0, 0.0, 0.0]]), "phi": np.array([[0.1, 0.0, 0.3, 0.1, 0.0, 0.25]])}
    np.testing.assert_allclose(A.final_distance("reach", obs, np.array([[0.3, 0.4, 0.0]])), [0.5])
    np.testing.assert_allclose(A.final_distance("pick_place", obs, None), [0.05])
    np.testing.assert_allclose(A.final_distance("stack", obs, None), [0.0], atol=1e-12)  # on top of the bottom block


def _block_path(points, steps=10, length=31):
    """[length, 3] piecewise-linear block path through `points`, resting at the last one."""
    pts = np.asarray(points, float)
    path = np.concatenate([np.linspace(a, b, steps, endpoint=False) for a, b in zip(pts[:-1], pts[1:])] + [pts[-1:]])
    return np.concatenate([path, np.repeat(pts[-1:], length - len(path), 0)])


def test_task_stages_follow_hand_made_episodes():
    z, g = 0.025, np.array([0.6, 0.1, 0.025])  # resting height, the pick_place target
    start, up, over = np.array([0.5, -0.1, z]), np.array([0.5, -0.1, z + 0.1]), g + [0, 0, 0.1]
    paths = [
        _block_path([start, start + [0.05, 0, 0]]),            # pushed along the table: nothing
        _block_path([start, up, up + [0.1, 0, 0], start]),     # lifted, never near the target
        _block_path([start, up, over, g + [0.05, 0, 0]]),      # carried over it, set down 5 cm off
        _block_path([start, up, over, g + [0.01, 0, 0]]),      # placed 1 cm off, fingers still closed
        _block_path([start, up, over, g + [0.01, 0, 0]]),      # placed and released, but the env says no
        _block_path([start, up, over, g]),                     # all the way
    ]
    phi = np.stack([np.concatenate([p, np.broadcast_to(g, p.shape)], -1) for p in paths])
    opening = np.array([1.0, 1.0, 1.0, 0.2, 1.0, 1.0])
    success = np.array([False, False, False, False, False, True])
    st = A.task_stages("pick_place", phi, opening, success)
    got = np.stack([st[k] for k in A.STAGES], 1).sum(1)  # how many stages each episode passed
    np.testing.assert_array_equal(got, [0, 1, 2, 3, 4, 5])
    np.testing.assert_allclose(st["xy_err"], [np.hypot(0.05, 0.2), np.hypot(0.1, 0.2), 0.05, 0.01, 0.01, 0.0], atol=1e-12)
    assert st["closest_xy"][0] == np.inf and st["closest_xy"][-1] == pytest.approx(0.0, abs=1e-12)
    summary = A.stage_summary(st)
    assert summary["grasped"] == 5 / 6 and summary["success"] == 1 / 6
    assert summary["xy_err_cm_median_grasped"] == pytest.approx(1.0)
    assert "grasped 83.3% > carried 66.7%" in A.stage_line(summary)


def test_stack_stages_need_the_block_on_top():
    base = np.array([0.6, 0.1, 0.025])
    start, up = np.array([0.5, -0.1, 0.025]), np.array([0.5, -0.1, 0.15])
    on_top, beside = base + [0.005, 0, 0.05], base + [0.01, 0, 0]  # beside: pushed into the base's place
    paths = [_block_path([start, up, base + [0.005, 0, 0.1], end]) for end in (on_top, beside)]
    phi = np.stack([np.concatenate([p, np.broadcast_to(base, p.shape)], -1) for p in paths])
    st = A.task_stages("stack", phi, np.ones(2), np.array([True, False]))
    assert st["carried"].all() and st["placed"].tolist() == [True, False] and st["success"].tolist() == [True, False]
    with pytest.raises(ValueError, match="phi"):
        A.task_stages("stack", phi[..., :3], np.ones(2), np.ones(2, bool))
    with pytest.raises(ValueError, match="scene"):
        A.task_stages("reach", phi, np.ones(2), np.ones(2, bool))
    assert A.stage_summary({}) == {} and A.stage_line({}) == ""


def test_stage_tolerances_are_the_scenes():
    import envs
    from envs import sawyer

    assert A.place_tolerance("pick_place") == envs.default_config("pick_place").success_radius
    assert A.place_tolerance("stack") == envs.default_config("stack").xy_tolerance
    assert A.BLOCK_HEIGHT == 2 * sawyer.BLOCK_HALF


def test_change_step():
    g = np.zeros((10, 3))
    assert PL.change_step(g) == 10
    g[4:] = 1.0
    assert PL.change_step(g) == 4


def test_configs_reject_bad_input(tmp_path):
    with pytest.raises(ValueError, match="scenes"):
        S.Config(scenes=("fly",))
    with pytest.raises(ValueError, match="n_demos"):
        S.Config(n_demos=(501,))
    with pytest.raises(ValueError, match="lr_scales"):
        S.Config(lr_scales=(0.0,))
    with pytest.raises(ValueError, match="demos"):
        TR.Config(demos=str(tmp_path / "missing.npz"))
    with pytest.raises(ValueError, match="run"):
        E.Config(run=str(tmp_path))
    with pytest.raises(ValueError, match="run"):
        PL.Config(run=str(tmp_path / "nope"))


def test_all_seeds_in_one_rollout_equal_one_rollout_per_seed():
    """rollout_seeds (S seeds x n episodes in one program) gives each seed's envs.rollout episodes."""
    import envs
    from armdn import model as M
    from armdn.policy import make_policy, policy_params

    cfg = A.train_config("ac_lstm_mdn", "pick_place", A.Hyper(hidden=8, n_components=2)).model
    params = [policy_params(M.init(jax.random.key(s), cfg), M.identity_normalizer(cfg)) for s in range(2)]
    stacked = jax.tree.map(lambda *x: np.stack(x), *params)
    env = A.make_env("pick_place", batch=6, horizon=4)
    pol = make_policy(cfg, how="sample")
    key = jax.random.key(3)
    together = A.rollout_seeds(env, pol, stacked, key, 3)
    assert together.action.shape == (2, 3, 4, 8)
    for s in range(2):
        alone = envs.rollout(env, pol, params[s], key, 3)[0]
        assert_trees_close(jax.tree.map(lambda x: x[s], together), alone, rtol=1e-5, atol=1e-6)
    assert not np.allclose(together.action[0], together.action[1])  # the seeds' policies differ
    with pytest.raises(ValueError, match="naconmax"):
        A.rollout_seeds(A.make_env("pick_place", batch=2, horizon=4, backend="warp"), pol, stacked, key, 3)


def test_head_groups_pair_the_variants_of_one_head():
    assert A.head_groups(("ac_lstm_mdn", "lstm", "lstm_mdn", "ac_lstm")) == [("ac_lstm_mdn", "lstm_mdn"), ("lstm", "ac_lstm")]
    assert A.group_config(("lstm", "ac_lstm"), "reach").unroll.v == A.Hyper.v
    assert A.group_config(("lstm",), "reach").unroll.v == 0
    with pytest.raises(ValueError, match="variant"):
        A.head_groups(("gru",))
    with pytest.raises(ValueError, match="one head"):
        A.train_group(("lstm", "ac_lstm_mdn"), "reach", None, [0])


def test_a_group_trains_each_point_as_its_variant_alone(reach_demos):
    demos, _ = A.load_demos("reach", str(reach_demos / "reach.npz"), 4)
    hyper = A.Hyper(hidden=8, n_components=2, n_steps=3)
    data = T.data_from_demos(demos, A.train_config("lstm_mdn", "reach", hyper).model)
    points, res = A.train_group(("lstm_mdn", "ac_lstm_mdn"), "reach", data, [0, 1], hyper=hyper)
    assert points == [A.Point("lstm_mdn", 1.0, 0), A.Point("lstm_mdn", 1.0, 1), A.Point("ac_lstm_mdn", 1.0, 0),
                      A.Point("ac_lstm_mdn", 1.0, 1)]
    for i in (1, 2):
        v, _, seed = points[i]
        alone = jax.jit(T.make_train(A.train_config(v, "reach", hyper)))(jax.random.key(seed), data)
        assert_trees_close(A.seed_state(res.state, i).params, alone.state.params, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_sweep_trains_every_point_as_the_direct_run_and_writes_results(reach_demos, tmp_path):
    cfg = S.Config(scenes=("reach",), variants=("ac_lstm_mdn", "lstm_mdn"), seeds=2, lr_scales=(1.0, 0.5),
                   demos_dir=str(reach_demos), n_demos=(4,), hidden=8, n_components=2, n_steps=4, episodes=3,
                   eval_batch=3, how=("mean", "sample"), out=str(tmp_path))
    res = S.run(cfg)
    (run_dir,) = tmp_path.glob("sweep-*")
    assert [(c["variant"], c["lr_scale"], c["eval_how"]) for c in res["cells"]] == [
        (v, lr, how) for how in ("mean", "sample") for v in ("ac_lstm_mdn", "lstm_mdn") for lr in (1.0, 0.5)]
    assert all(c["trained_with"] == ["ac_lstm_mdn", "lstm_mdn"] for c in res["cells"])  # one program
    res["cells"] = [c for c in res["cells"] if c["variant"] == "ac_lstm_mdn"]
    assert len({S.row_label(c) for c in res["cells"]}) == 4
    assert res["cells"][0]["final_dist_cm_median"] != res["cells"][2]["final_dist_cm_median"]  # sampled, not the mean
    with np.load(run_dir / "examples_reach_ac_lstm_mdn_random_n4_sample.npz") as f:
        assert f["ee_pos"].shape[:2] == (4, 3) and f["lr_scale"].tolist() == [1.0, 1.0, 0.5, 0.5]
    assert all(c["success"]["n_episodes"] == 6 and c["horizon"] > c["longest_demo"] for c in res["cells"])
    saved_cells = json.loads((run_dir / "results.json").read_text())["cells"]
    assert [c for c in saved_cells if c["variant"] == "ac_lstm_mdn"] == json.loads(json.dumps(res["cells"]))
    # sweep point 3 of each variant = (seed 1, lr x0.5): equal to training that point on its own
    demos, _ = A.load_demos("reach", str(reach_demos / "reach.npz"), 4)
    for v in ("ac_lstm_mdn", "lstm_mdn"):
        tcfg = A.train_config(v, "reach", cfg.hyper())
        direct = jax.jit(T.make_train(tcfg))(jax.random.key(1), T.data_from_demos(demos, tcfg.model), 0.5)
        saved, saved_cfg = T.restore_checkpoint(run_dir / "checkpoints" / f"reach_{v}_random_n4_3")
        assert saved_cfg == tcfg
        assert_trees_close(saved.params, direct.state.params, rtol=1e-4, atol=1e-6)
    plots = PL.run(PL.Config(run=str(run_dir)))["plots"]
    assert any(p.endswith("success.png") for p in plots) and any("adaptation_reach" in p for p in plots)


@pytest.mark.slow
def test_train_then_eval_commands(reach_demos, tmp_path):
    m = TR.run(TR.Config(scene="reach", variant="lstm", demos=str(reach_demos / "reach.npz"), n_demos=3, seeds=2,
                         hidden=8, n_steps=3, out=str(tmp_path)))
    (run_dir,) = tmp_path.glob("train-reach-lstm-*")
    assert m["n_demos"] == 3 and len(m["loss_last"]) == 2
    tcfg, states = E.restore_seeds(run_dir)
    assert tcfg.model.head == "mse" and np.asarray(states.step).tolist() == [3, 3]
    summary = E.run(E.Config(run=str(run_dir), episodes=2, batch=2, horizon=12))
    assert summary["success"]["n_episodes"] == 4 and summary["horizon"] == 12
    with np.load(run_dir / "examples.npz") as f:
        assert f["ee_pos"].shape == (2, 2, 12, 3) and f["gripper"].shape == (2, 2, 12)  # seeds, episodes
    assert (run_dir / "adaptation.png").stat().st_size > 0
