"""The paper-table command and the intervals it reports."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import paper_table
from lfd_common import stats


def _cell(protocol, scene, variant, n, rates, episodes=200, seed=0):
    rng = np.random.default_rng(seed)
    success = np.stack([rng.uniform(size=episodes) < r for r in rates])
    return {"protocol": protocol, "scene": scene, "variant": variant, "n_demos": n, "success": stats.success_summary(success),
            "stages": {}, "longest_demo": 236, "horizon": 360}


def _write(folder, cells):
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps({"device": "1 x test", "hyper": {"hidden": 8}, "cells": cells}))


def test_table_gathers_cells_and_refuses_duplicates(tmp_path):
    _write(tmp_path / "a" / "sweep-1", [_cell("paper", "pick_place", "ac_lstm_mdn", 200, [0.9, 0.95, 0.92])])
    _write(tmp_path / "b" / "sweep-2", [_cell("paper", "stack", "ac_lstm", 200, [0.5, 0.6, 0.4]),
                                        _cell("random", "stack", "ac_lstm", 50, [0.1, 0.2, 0.1])])
    out = tmp_path / "out"
    res = paper_table.run(paper_table.Config(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(out)))
    assert res["cells"] == 3
    table = json.loads((out / "paper_table.json").read_text())
    keys = [paper_table.key_of(c) for c in table["cells"]]
    assert ("paper", "pick_place", "ac_lstm_mdn", 200, "3x8 LSTM, ? steps, lr nan") in keys
    assert all(c["device"] == "1 x test" for c in table["cells"])
    md = (out / "paper_table.md").read_text()
    assert "Protocol paper, 200 demonstrations per scene, 3x8 LSTM" in md and "Protocol random, 50 demonstrations" in md
    assert "/ 100%" in md  # the paper's rate beside the measured one
    assert "success by condition" not in md  # no cell holds a breakdown
    _write(tmp_path / "c" / "sweep-3", [_cell("paper", "stack", "ac_lstm", 200, [0.5])])
    with pytest.raises(ValueError, match="both"):
        paper_table.run(paper_table.Config(runs=(str(tmp_path / "b"), str(tmp_path / "c")), out=str(out)))
    with pytest.raises(ValueError, match="runs"):
        paper_table.Config(runs=())


def test_one_configuration_on_two_datasets_is_two_cells(tmp_path):
    """The same cell trained on two draws of its demonstrations: both kept, each block named by
    its dataset's hash; the same dataset twice is still refused."""
    one = dict(_cell("random", "pick_place", "ac_lstm_mdn", 200, [1.0, 1.0]), demos={"hash": "aaaa"})
    other = dict(_cell("random", "pick_place", "ac_lstm_mdn", 200, [0.0, 0.0], seed=1), demos={"hash": "bbbb"})
    alone = dict(_cell("random", "stack", "ac_lstm_mdn", 200, [0.7, 0.7]), demos={"hash": "cccc"})
    _write(tmp_path / "a" / "sweep-1", [one, alone])
    _write(tmp_path / "b" / "sweep-2", [other])
    out = tmp_path / "out"
    assert paper_table.run(paper_table.Config(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(out)))["cells"] == 3
    md = (out / "paper_table.md").read_text()
    heads = [line for line in md.splitlines() if line.startswith("**Protocol random")]
    assert len(heads) == 3 and sum(", dataset aaaa." in h for h in heads) == 1 and sum(", dataset bbbb." in h for h in heads) == 1
    assert sum(h.startswith("**Protocol random, 200 demonstrations per scene, 3x8 LSTM, ? steps, lr nan, 1 x test.**")
               for h in heads) == 1  # the stack cell has no twin: its block is not tagged
    blocks = md.split("**Protocol")
    assert "| 100.0%" in next(b for b in blocks if "dataset aaaa." in b)
    assert "| 0.0%" in next(b for b in blocks if "dataset bbbb." in b)
    _write(tmp_path / "c" / "sweep-3", [dict(other)])
    with pytest.raises(ValueError, match="both"):
        paper_table.run(paper_table.Config(runs=(str(tmp_path / "b"), str(tmp_path / "c")), out=str(out)))


def test_setting_names_what_a_cell_was_trained_with():
    base = {"hidden": 64, "n_steps": 2000, "learning_rate": 3e-3, "lr_schedule": "cosine", "hold_steps": 52}
    cell = {"hyper": base, "held_to": 160}
    assert paper_table.setting(cell) == "3x64 LSTM, 2000 steps, lr 0.003, cosine, held to 160 steps"
    assert paper_table.setting({"hyper": dict(base, feedback="mean", stop_gradient=True, phi_input="data"),
                                "held_to": 160}) == paper_table.setting(cell)  # the defaults are not named
    named = paper_table.setting({"hyper": dict(base, feedback="sample", stop_gradient=False, phi_input="fed",
                                               batch_size=64), "held_to": 160, "eval_how": "sample"})
    assert named == ("3x64 LSTM, 2000 steps, batch 64, lr 0.003, cosine, held to 160 steps, feedback sample, "
                     "gradient through feedback, phi from feedback, sampled")
    # a teacher-forced variant trained beside an auto-conditioned one with the same flags: the options do not act
    assert paper_table.setting({"hyper": dict(base, feedback="sample", stop_gradient=False), "held_to": 160,
                                "variant": "lstm_mdn"}) == paper_table.setting(cell)
    floor = dict(base, min_scale=0.03, nll_beta=1.0)
    assert paper_table.setting({"hyper": floor, "held_to": 160, "variant": "ac_lstm_mdn"}).endswith(
        "held to 160 steps, sigma >= 0.03, beta-NLL 1")
    assert paper_table.setting({"hyper": floor, "held_to": 160, "variant": "ac_lstm"}) == paper_table.setting(cell)
    assert paper_table.setting({"hyper": dict(base, weight_decay=0.5), "held_to": 160}) == (
        "3x64 LSTM, 2000 steps, lr 0.003, cosine, weight decay 0.5, held to 160 steps")
    assert paper_table.setting({"hyper": dict(base, weight_decay=0.0), "held_to": 160}) == paper_table.setting(cell)
    # a cell from before the one-horizon hold
    assert paper_table.setting({"hyper": base}).endswith("held +52 steps")


def test_table_shows_the_success_breakdown_of_cells_that_hold_one(tmp_path):
    by = {"grasp_mode": {"top": {"rate": 0.75, "n": 4}, "side": {"rate": 0.25, "n": 4}}}
    _write(tmp_path / "a" / "sweep-1", [dict(_cell("random", "stack", "ac_lstm_mdn", 200, [0.5, 0.5]), success_by=by),
                                        _cell("random", "pick_place", "ac_lstm_mdn", 200, [0.5, 0.5])])
    out = tmp_path / "out"
    paper_table.run(paper_table.Config(runs=(str(tmp_path / "a"),), out=str(out)))
    md = (out / "paper_table.md").read_text()
    rows = [line for line in md.splitlines() if "grasp_mode:" in line]
    assert len(rows) == 1 and "| random | stack | ac_lstm_mdn | 200 |" in rows[0]
    assert "top 75.0% (n 4), side 25.0% (n 4)" in rows[0]


def test_setting_tags_name_size_length_and_device_apart():
    base = {"hyper": {"hidden": 64, "n_steps": 2000, "learning_rate": 1e-3, "lr_schedule": "cosine", "hold_steps": 81,
                      "feedback": "sample"}, "held_to": 360, "device": "1 x cpu"}
    wide = dict(base, hyper=dict(base["hyper"], hidden=128, n_steps=4000, batch_size=64), device="1 x NVIDIA H200")
    assert paper_table.setting_tag(base) == "w64_2000steps_lr0.001_cosine_heldto360steps_feedbacksample_cpu"
    assert paper_table.setting_tag(wide) == "w128_4000steps_batch64_lr0.001_cosine_heldto360steps_feedbacksample_h200"
    assert paper_table.setting_tag(dict(base, device="1 x NVIDIA H100 80GB HBM3")).endswith("feedbacksample_h100")
    assert paper_table.setting_tag(dict(base, device="8 x NVIDIA H100 80GB HBM3")).endswith("_8xnvidiah10080gbhbm3")
    assert paper_table.setting_tag(dict(base, device=None)).endswith("feedbacksample_none")
    floor = dict(base, hyper=dict(base["hyper"], min_scale=0.3))  # file-name characters only
    assert paper_table.setting_tag(floor) == "w64_2000steps_lr0.001_cosine_heldto360steps_sigma_min0.3_feedbacksample_cpu"


def test_time_counts_each_training_program_once_and_each_reading_apart(tmp_path):
    pair = {"trained_with": ["ac_lstm", "lstm"], "train_s": 100.0}
    _write(tmp_path / "a" / "sweep-1", [
        dict(_cell("random", "stack", "ac_lstm", 200, [0.5]), **pair, eval_s=10.0),
        dict(_cell("random", "stack", "lstm", 200, [0.4]), **pair, eval_s=10.0),
        dict(_cell("random", "stack", "ac_lstm", 200, [0.6]), **pair, eval_s=12.0, eval_how="mode"),
        dict(_cell("random", "stack", "lstm", 200, [0.3]), **pair, eval_s=12.0, eval_how="mode")])
    _write(tmp_path / "b" / "sweep-2", [dict(_cell("random", "stack", "lstm_mdn", 200, [0.2]), train_s=50.0, eval_s=7.0)])
    out = tmp_path / "out"
    paper_table.run(paper_table.Config(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(out)))
    progs = json.loads((out / "paper_table.json").read_text())["programs"]
    assert sorted((p["variants"], p["train_s"], p["eval_s"]) for p in progs) == [
        (["ac_lstm", "lstm"], 100.0, {"mean": 10.0, "mode": 12.0}), (["lstm_mdn"], 50.0, {"mean": 7.0})]
    md = (out / "paper_table.md").read_text()
    assert "| 1 x test | 2 | 150 | 29 | 179 |" in md  # 100 + 50 trained, 10 + 12 + 7 evaluated
    assert "| random | stack | ac_lstm, lstm | 200 |" in md and "mean 10, mode 12 |" in md


def test_the_variants_of_one_command_share_a_block_with_their_own_options_in_their_rows(tmp_path):
    """A sigma floor acts only on the mixture heads and the fed-back sample only on the
    auto-conditioned variants: the four variants of one command still share one block, each row
    naming the options it took; another floor of the same head is a row of its own."""
    folder = tmp_path / "a" / "sweep-1"
    folder.mkdir(parents=True)
    hyper = {"hidden": 8, "min_scale": 0.3, "feedback": "sample"}
    cells = [_cell("random", "stack", v, 200, [r], seed=i) for i, (v, r) in enumerate(
        [("lstm", 0.1), ("ac_lstm", 0.2), ("lstm_mdn", 0.3), ("ac_lstm_mdn", 0.6)])]
    (folder / "results.json").write_text(json.dumps({"device": "1 x test", "hyper": hyper, "cells": cells}))
    _write(tmp_path / "b" / "sweep-2", [_cell("random", "stack", "ac_lstm_mdn", 200, [0.5], seed=9)])
    out = tmp_path / "out"
    paper_table.run(paper_table.Config(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(out)))
    md = (out / "paper_table.md").read_text()
    (block,) = [b for b in md.split("**Protocol")[1:] if b.startswith(" random")]
    table = block.split("\n\n")[1]  # the block's header, its table, then the sections after it
    rows = [line.split(" | ")[0].removeprefix("| ") for line in table.splitlines()[2:]]
    assert rows == ["lstm", "ac_lstm (feedback sample)", "lstm_mdn (sigma >= 0.3)", "ac_lstm_mdn",
                    "ac_lstm_mdn (sigma >= 0.3, feedback sample)"]
    assert block.startswith(" random, 200 demonstrations per scene, 3x8 LSTM, ? steps, lr nan, 1 x test.**")
