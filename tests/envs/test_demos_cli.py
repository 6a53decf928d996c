"""The `demos` subcommand: flags -> frozen Config, validation, and a tiny end-to-end run."""

from __future__ import annotations

import argparse
import importlib.metadata
import json

import jax
import numpy as np
import pytest

from envs import data
from experiments import demos
from experiments.cli import add_config_arguments, config_from_args


def _parse(argv):
    p = argparse.ArgumentParser()
    add_config_arguments(p, demos.Config)
    return config_from_args(demos.Config, p.parse_args(argv))


def test_flags_map_onto_config():
    c = _parse(["--task", "stack", "--n", "7", "--out", "x.npz", "--seed", "3", "--backend", "warp"])
    assert c == demos.Config(task="stack", n=7, out="x.npz", seed=3, backend="warp")
    hash(c)
    with pytest.raises(SystemExit):
        _parse(["--task", "juggle"])


def test_config_validation():
    with pytest.raises(ValueError, match="n, batch"):
        demos.Config(n=0)
    with pytest.raises(ValueError, match="out"):
        demos.Config(out="demos.csv")


@pytest.mark.slow
def test_tiny_run_writes_a_valid_dataset(tmp_path):
    out = tmp_path / "reach.npz"
    summary = demos.run(demos.Config(task="reach", n=3, batch=2, out=str(out), backend="warp"))
    d = data.load(out)
    assert d.qpos.shape[0] == 3 and str(d.task) == "reach"
    assert np.all(d.grasp_mode == -1) and d.phi.shape[-1] == 3
    s = json.loads(out.with_suffix(".summary.json").read_text())
    assert s["episodes_run"] == 4 and s["n"] == 3 and 0.0 <= summary["success_rate"] <= 1.0
    assert s["packages"]["jax"] == jax.__version__ and s["packages"]["mujoco"] == importlib.metadata.version("mujoco")
