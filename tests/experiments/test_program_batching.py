"""The program the batching study times is the one `armdn.scenes.train_group` trains."""

from __future__ import annotations

import json

import numpy as np
import pytest

from armdn import scenes
from experiments.studies import program_batching as study


def test_timed_program_trains_what_train_group_trains():
    """The same seeds, data and hyperparameters: the same per-step losses, model by model."""
    data = study.random_data(6, 12)
    hyper = scenes.Hyper(hidden=8, n_steps=3, batch_size=2, learning_rate=1e-3, feedback="sample")
    program, args = study.train_program(hyper, 2, data)
    got = np.asarray(program(*args).metrics["loss"])
    _, want = scenes.train_group(("ac_lstm_mdn",), "pick_place", data, [0, 1], (1.0,), hyper)
    assert got.shape == (2, 3)
    np.testing.assert_allclose(got, np.asarray(want.metrics["loss"]), rtol=1e-5, atol=1e-6)


def test_run_writes_each_case_with_its_ratio(tmp_path):
    path = study.run(hidden=(8,), points=(1, 2), steps=2, batch=2, time_steps=8, runs=1, out=tmp_path)
    doc = json.loads(path.read_text())
    recs = doc["records"]
    assert [r["sizes"]["models"] for r in recs] == [1, 2]
    assert recs[0]["vs_one_program"] == pytest.approx(1.0)
    # two programs of one model one after another, over one program of two
    assert recs[1]["vs_one_program"] == pytest.approx(2 * recs[0]["median_s"] / recs[1]["median_s"])
    assert recs[1]["s_per_step_per_model"] == pytest.approx(recs[1]["median_s"] / 2 / 2)


@pytest.mark.parametrize("kw", [dict(points=()), dict(hidden=(0,)), dict(steps=0), dict(time_steps=1)])
def test_bad_sizes_are_value_errors(kw, tmp_path):
    with pytest.raises(ValueError):
        study.run(**kw, out=tmp_path)
