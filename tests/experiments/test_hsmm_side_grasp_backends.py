"""The side-grasp backend study: its episodes all ask for a side grasp, its conditions, and
bad arguments refused before any work."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from envs import core
from experiments.studies import hsmm_side_grasp_backends as study

ROOT = Path(__file__).resolve().parents[2]
SKILLS = ROOT / "experiments" / "results" / "studies" / "hsmm_learn_seeds_grasp_frame_skills" / "stack_50_key0.npz"


def test_every_episode_of_the_study_asks_for_a_side_grasp():
    env = study.side_grasp_env("warp", batch=8)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.key(1), 8))
    assert np.all(np.asarray(states.info["grasp_mode"]) == core.SIDE)


def test_conditions_run_each_once_and_warp_only_at_the_default_precision():
    got = study.conditions(["warp", "jax"], ["default", "highest"], [0, 50, 0])
    assert got == [("warp", "default", 0), ("warp", "default", 50),
                   ("jax", "default", 0), ("jax", "default", 50), ("jax", "highest", 0), ("jax", "highest", 50)]


@pytest.mark.parametrize("kwargs, match", [({"episodes": 0}, "^episodes"), ({"batch": 0}, "^batch"),
                                           ({"n_demos": 1}, "^n_demos"), ({"backends": ["cuda"]}, "^backends"),
                                           ({"backends": []}, "^backends"), ({"precisions": ["tf32"]}, "^precisions"),
                                           ({"iterations": [-1]}, "^iterations")])
def test_bad_arguments_are_value_errors_before_any_work(kwargs, match, tmp_path, monkeypatch):
    def no_work(*args, **kw):
        raise AssertionError("the demonstrations were made before the arguments were checked")

    monkeypatch.setattr(study.data, "generate", no_work)
    with pytest.raises(ValueError, match=match):
        study.run(out_dir=tmp_path, **kwargs)


def test_a_corrupt_or_foreign_skills_file_is_a_value_error_before_any_work(tmp_path, monkeypatch):
    from hsmm import scenes

    def no_work(*args, **kw):
        raise AssertionError("the demonstrations were made before the skills file was checked")

    monkeypatch.setattr(study.data, "generate", no_work)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        study.run(out_dir=tmp_path, skills_path=junk)
    other = ROOT / "experiments" / "results" / "hsmm_scenes" / "random" / "skills_pick_place.npz"
    assert scenes.load_model(other).scene == "pick_place"
    with pytest.raises(ValueError, match="stacking skills"):
        study.run(out_dir=tmp_path, skills_path=other)
    with pytest.raises(ValueError, match="^save_skills"):
        study.run(out_dir=tmp_path, save_skills=tmp_path / "skills.json")
    with pytest.raises(ValueError, match="at most one"):
        study.run(out_dir=tmp_path, skills_path=other, save_skills=tmp_path / "skills.npz")
    assert not list(tmp_path.glob("hsmm_side_grasp_backends_*.json"))


@pytest.mark.slow
def test_given_skills_run_without_learning_and_the_document_names_their_file(tmp_path, monkeypatch):
    """Skills from a file (committed, learned from 50 stacking demonstrations) are planned and
    executed as they are: no demonstrations are made, and the document holds the file's SHA-256."""
    import hashlib
    import json

    def no_work(*args, **kw):
        raise AssertionError("demonstrations were made although the skills were given")

    monkeypatch.setattr(study.data, "generate", no_work)
    doc = study.run(episodes=2, batch=2, backends=["warp"], out_dir=tmp_path, skills_path=SKILLS)
    assert doc["skills"] == {"file": SKILLS.name, "sha256": hashlib.sha256(SKILLS.read_bytes()).hexdigest(),
                             "learned": "elsewhere"}
    (cond,) = doc["backends"].values()
    assert cond["success"]["n_episodes"] == 2 and cond["planned_modes"] == [0, 2]  # two side grasps planned
    saved = json.loads(next(tmp_path.glob("hsmm_side_grasp_backends_*.json")).read_text())
    assert saved["args"]["skills"] == str(SKILLS) and saved["skills"] == doc["skills"]


def test_save_skills_writes_the_learned_skills_before_any_episode(tmp_path, monkeypatch):
    """--save-skills: the skills the study learns are written (and read back the same) before
    the first condition runs, so a run stopped later still leaves them for another machine."""
    from types import SimpleNamespace

    from hsmm import scenes

    learned = scenes.load_model(SKILLS)

    class Stop(Exception):
        pass

    def stop(*args, **kw):
        raise Stop

    monkeypatch.setattr(study.data, "generate",
                        lambda *a, **kw: (SimpleNamespace(grasp_mode=np.array([core.SIDE, 0, core.SIDE])), None))
    monkeypatch.setattr(study.hsmm_scenes, "learn_skills", lambda scene, demos: learned)
    monkeypatch.setattr(study.scene_planner, "evaluate", stop)
    out = tmp_path / "skills_here.npz"
    with pytest.raises(Stop):
        study.run(episodes=2, batch=2, backends=["warp"], out_dir=tmp_path, save_skills=out)
    back = scenes.load_model(out)
    assert back.scene == "stack" and len(back.skills) == len(learned.skills)
    for a, b in zip(back.skills, learned.skills):
        np.testing.assert_array_equal(np.asarray(a.emissions.means), np.asarray(b.emissions.means))
        np.testing.assert_array_equal(np.asarray(a.log_trans), np.asarray(b.log_trans))
    np.testing.assert_array_equal(back.grasp_rotation, learned.grasp_rotation)
