"""The `hsmm-scenes` command: flags onto its Config, bad configs, demonstrations, intervals, a tiny run."""

import json
from pathlib import Path

import pytest

from experiments import hsmm_scenes
from experiments.__main__ import build_parser
from experiments.cli import config_from_args
from hsmm import scenes

EXAMPLE = Path(__file__).resolve().parents[2] / "experiments" / "results" / "envs" / "pick_place_example.npz"


def test_flags_map_onto_the_config():
    args = build_parser().parse_args(["hsmm-scenes", "--scenes", "stack", "--n-states", "4", "2", "3", "2", "3",
                                      "--n-episodes", "8", "--seed", "5"])
    config = config_from_args(args._module.Config, args)
    assert args._module is hsmm_scenes and config == hsmm_scenes.Config(scenes=("stack",), n_states=(4, 2, 3, 2, 3), n_episodes=8, seed=5)
    args = build_parser().parse_args(["hsmm-scenes", "--protocol", "paper", "--replan", "false",
                                      "--goal-change-prob", "0.25"])
    config = config_from_args(args._module.Config, args)
    assert config == hsmm_scenes.Config(protocol="paper", replan=False, goal_change_prob=0.25)


def test_goal_changes_follow_the_protocol_unless_asked_for():
    """A negative --goal-change-prob: none under "random", the protocol's own (every episode, once
    the block is lifted) under "paper"; a given one applies under either."""
    assert hsmm_scenes.Config().env_goal_change_prob() == 0.0
    assert hsmm_scenes.Config(protocol="paper").env_goal_change_prob() is None
    assert hsmm_scenes.Config(protocol="paper", goal_change_prob=0.5).env_goal_change_prob() == 0.5
    assert hsmm_scenes.Config(goal_change_prob=0.3).env_goal_change_prob() == 0.3
    from hsmm import scene_planner

    env = scene_planner.make_env("pick_place", 2, "warp", hsmm_scenes.Config(protocol="paper").env_goal_change_prob(), "paper")
    assert (env.config.goal_change_prob, env.config.goal_change_trigger, env.config.protocol) == (1.0, "lift", "paper")
    env = scene_planner.make_env("pick_place", 2, "warp", hsmm_scenes.Config().env_goal_change_prob(), "random")
    assert (env.config.goal_change_prob, env.config.protocol) == (0.0, "random")


def test_bad_config_is_a_value_error():
    with pytest.raises(ValueError, match="scenes"):
        hsmm_scenes.Config(scenes=("reach",))
    with pytest.raises(ValueError, match="n_episodes"):
        hsmm_scenes.Config(n_episodes=0)
    with pytest.raises(ValueError, match="n_demos"):
        hsmm_scenes.Config(n_demos=501)
    with pytest.raises(ValueError, match="seed"):
        hsmm_scenes.Config(seed=0, demo_seed=0)
    with pytest.raises(ValueError, match="protocol"):
        hsmm_scenes.Config(protocol="fig3")
    with pytest.raises(ValueError, match="goal_change_prob"):
        hsmm_scenes.Config(goal_change_prob=1.5)
    with pytest.raises(ValueError, match="n_plot"):
        hsmm_scenes.Config(n_plot=-1)
    with pytest.raises(ValueError, match="n_expert"):
        hsmm_scenes.Config(n_expert=-2)


def test_demonstrations_are_checked_before_any_generation(tmp_path):
    with pytest.raises(ValueError, match="scene"):
        hsmm_scenes.load_or_generate_demos("pick_and_place", "", n=4)
    with pytest.raises(ValueError, match=r"n: expected 1\.\.500 demonstrations, got 501"):
        hsmm_scenes.load_or_generate_demos("pick_place", "", n=501)
    with pytest.raises(ValueError, match="no such dataset"):
        hsmm_scenes.load_or_generate_demos("pick_place", str(tmp_path / "missing.npz"), n=4)


@pytest.mark.slow
def test_a_tiny_run_writes_results_skills_and_plot(tmp_path):
    """`python -m experiments.hsmm_scenes` on the committed demos under the paper protocol: 2
    episodes, plan and independent, both replanned when the target moves."""
    res = hsmm_scenes.main(["--scenes", "pick_place", "--pick-place-demos", str(EXAMPLE), "--n-demos", "4",
                            "--n-states", "4", "2", "3", "2", "3", "--n-iter", "5", "--n-init", "1", "--n-episodes", "2",
                            "--batch", "2", "--n-expert", "0", "--n-plot", "1", "--protocol", "paper", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["pick_place"]["plan"]["episodes"] == 2 == res["pick_place"]["independent"]["episodes"]
    assert saved["protocol"] == "paper" == saved["pick_place"]["protocol"] and saved["pick_place"]["replan"] is True
    assert saved["pick_place"]["goal_change"] == {"prob": 1.0, "trigger": "lift", "time_s": [2.7, 3.7],
                                                  "lift_height_m": 0.02}
    for method in ("plan", "independent"):  # the target moves after the grasp in every paper episode
        assert saved["pick_place"][method]["replanned"] == 2
    assert Path(saved["pick_place"]["plot"]).is_file()
    assert scenes.load_model(saved["pick_place"]["skills_file"]).scene == "pick_place"
