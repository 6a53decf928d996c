"""Checkpoints: a corrupt, truncated, empty or foreign checkpoint is one clear ValueError naming
its path; a save replaces an earlier checkpoint whole or not at all."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from armdn import checkpoint, model, synthetic, train, unroll
from tests.helpers import assert_trees_close


def _config(hidden=4, n_layers=1):
    return train.TrainConfig(model=model.ModelConfig(hidden=hidden, n_components=2, n_layers=n_layers),
                             unroll=unroll.UnrollConfig(u=2, v=0), batch_size=2, n_steps=1)


def _state(cfg, seed=0):
    return train.init_state(jax.random.key(seed), train.data_from_demos(synthetic.make_demos(3, 8)), cfg)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A good checkpoint (copied by each test that damages it) and what it holds."""
    cfg = _config()
    state = _state(cfg)
    path = checkpoint.save_checkpoint(tmp_path_factory.mktemp("good") / "ckpt", state, cfg)
    return path, state, cfg


def _copy(saved, tmp_path) -> Path:
    dst = tmp_path / "ckpt"
    shutil.copytree(saved[0], dst)
    return dst


def _edit_meta(path: Path, edit) -> None:
    f = path / "meta" / "metadata"
    meta = json.loads(f.read_text())
    edit(meta)
    f.write_text(json.dumps(meta))


def test_round_trip(saved):
    path, state, cfg = saved
    got, got_cfg = checkpoint.restore_checkpoint(path)
    assert got_cfg == cfg
    assert_trees_close(got, state, rtol=0, atol=0)


@pytest.mark.parametrize("text", ["{not json", "", "[1, 2]", '{"version": 1}', '{"version": 1, "config": 3}'])
def test_garbage_meta_is_a_clear_error(saved, tmp_path, text):
    path = _copy(saved, tmp_path)
    (path / "meta" / "metadata").write_text(text)
    with pytest.raises(ValueError, match=rf"checkpoint {path}: .*meta"):
        checkpoint.restore_checkpoint(path)


@pytest.mark.parametrize("edit,what", [
    (lambda m: m.update(dtype="bogus"), "dtype"),
    (lambda m: m["config"].update(batch_size=-1), "config"),
    (lambda m: m["config"]["model"].update(colour="red"), "config"),
    (lambda m: m.update(version=99), "version"),
])
def test_bad_meta_fields_are_a_clear_error(saved, tmp_path, edit, what):
    path = _copy(saved, tmp_path)
    _edit_meta(path, edit)
    with pytest.raises(ValueError, match=rf"checkpoint {path}: .*{what}"):
        checkpoint.restore_checkpoint(path)


def _state_files(path: Path) -> list[Path]:
    """The files of state/ that a restore reads (the per-process ocdbt.process_* copies are
    merged into state/ when a save completes and are not read back)."""
    return sorted(f for f in (path / "state").rglob("*")
                  if f.is_file() and not any(p.startswith("ocdbt.process_") for p in f.relative_to(path).parts)
                  and f.name not in ("_sharding", "commit_success.txt"))


def test_truncated_state_is_a_clear_error(saved, tmp_path):
    files = _state_files(saved[0])
    assert len(files) >= 3  # the array data, the tree metadata, the manifest
    for i, f in enumerate(files):
        path = _copy(saved, tmp_path / str(i))
        g = path / f.relative_to(saved[0])
        g.write_bytes(g.read_bytes()[: g.stat().st_size // 2])
        with pytest.raises(ValueError, match=rf"checkpoint {path}: the saved arrays cannot be read"):
            checkpoint.restore_checkpoint(path)


def test_empty_state_folder_is_a_clear_error(saved, tmp_path):
    path = _copy(saved, tmp_path)
    shutil.rmtree(path / "state")
    (path / "state").mkdir()
    with pytest.raises(ValueError, match=rf"checkpoint {path}: .*no saved arrays"):
        checkpoint.restore_checkpoint(path)


@pytest.mark.parametrize("field,value,leaf", [("hidden", 8, "params.w_in: saved [1, 14, 16], config [1, 14, 32]"),
                                              ("n_components", 3, "params.b_head"),
                                              ("n_layers", 2, "params.w_below: saved none, config [1, 4, 16]")])
def test_meta_of_another_model_size_is_a_clear_error(saved, tmp_path, field, value, leaf):
    path = _copy(saved, tmp_path)
    _edit_meta(path, lambda m: m["config"]["model"].update({field: value}))
    with pytest.raises(ValueError, match=rf"checkpoint {path}: the saved arrays do not match the config in meta "
                                         rf"\(.*{leaf.replace('[', '.').replace(']', '.')}"):
        checkpoint.restore_checkpoint(path)


def test_meta_of_another_dtype_is_a_clear_error(saved, tmp_path):
    path = _copy(saved, tmp_path)
    _edit_meta(path, lambda m: m.update(dtype="float16"))
    with pytest.raises(ValueError, match=rf"checkpoint {path}: the saved arrays do not match the config in meta "
                                         r"\(params.w_in: saved float32, meta dtype float16"):
        checkpoint.restore_checkpoint(path)


def test_not_a_checkpoint(tmp_path):
    (tmp_path / "file").write_text("x")
    for p in (tmp_path / "nothing", tmp_path / "file", tmp_path):
        with pytest.raises(ValueError, match=rf"checkpoint {p}: not an armdn checkpoint"):
            checkpoint.restore_checkpoint(p)


def test_save_checks_the_state_against_the_config(tmp_path):
    with pytest.raises(ValueError, match="do not match the config"):
        checkpoint.save_checkpoint(tmp_path / "ckpt", _state(_config(hidden=4)), _config(hidden=8))
    assert not (tmp_path / "ckpt").exists()


def test_save_replaces_an_earlier_checkpoint_whole(tmp_path):
    cfg = _config()
    path = checkpoint.save_checkpoint(tmp_path / "ckpt", _state(cfg, 0), cfg)
    new = _state(cfg, 1)
    assert checkpoint.save_checkpoint(path, new, cfg) == path
    assert_trees_close(checkpoint.restore_checkpoint(path)[0], new, rtol=0, atol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no temporary siblings left


def test_failed_save_leaves_the_earlier_checkpoint_intact(tmp_path, monkeypatch):
    import orbax.checkpoint as ocp

    cfg = _config()
    old = _state(cfg, 0)
    path = checkpoint.save_checkpoint(tmp_path / "ckpt", old, cfg)

    def fail(*args, **kwargs):
        raise OSError("disk full")

    # the arrays are being written when the meta item fails
    monkeypatch.setattr(ocp.JsonCheckpointHandler, "async_save", fail)
    monkeypatch.setattr(ocp.JsonCheckpointHandler, "save", fail)
    with pytest.raises(OSError, match="disk full"):
        checkpoint.save_checkpoint(path, _state(cfg, 1), cfg)
    monkeypatch.undo()
    assert_trees_close(checkpoint.restore_checkpoint(path)[0], old, rtol=0, atol=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
    # a first save that fails leaves nothing under the name
    monkeypatch.setattr(ocp.JsonCheckpointHandler, "async_save", fail)
    monkeypatch.setattr(ocp.JsonCheckpointHandler, "save", fail)
    with pytest.raises(OSError, match="disk full"):
        checkpoint.save_checkpoint(tmp_path / "other", old, cfg)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_save_does_not_replace_what_is_not_a_checkpoint(tmp_path):
    cfg = _config()
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "results.json").write_text("{}")
    with pytest.raises(ValueError, match="not an armdn checkpoint"):
        checkpoint.save_checkpoint(tmp_path / "data", _state(cfg), cfg)
    assert (tmp_path / "data" / "results.json").read_text() == "{}"
    (tmp_path / "empty").mkdir()  # an empty folder is taken
    checkpoint.save_checkpoint(tmp_path / "empty", _state(cfg), cfg)
    np.testing.assert_array_equal(np.asarray(checkpoint.restore_checkpoint(tmp_path / "empty")[0].step), 0)
