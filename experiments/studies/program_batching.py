"""Study: how the time of one armdn training program grows with the models it trains.

    python -m experiments.studies.program_batching                      # a GPU: the table's sizes
    python -m experiments.studies.program_batching --hidden 16 --points 1 2 --steps 3 --time 40   # a CPU check

A cell of the armdn paper table trains its seeds (and variants of one head, and learning-rate
scales) as one `jit(vmap(train))` (`armdn.scenes.train_group`). Where the device is bound by
the latency of the scan's steps and not by their arithmetic, a program of P models takes about
as long as a program of one, and cells that share shapes gain by training together rather than
side by side in separate processes. This study measures that: for each width and each P, the
seconds per optimiser step of `train_group` on random sequences of the table's shape
(200 sequences of `--time` steps, pick_place's 21-D state, minibatch `--batch`, the
auto-conditioned LSTM-MDN with a sample fed back), as the median of `--runs` programs of
`--steps` steps after a compile and a warm-up (compile apart). Each record has
`s_per_step`, `s_per_step_per_model` and `vs_one_program`: the time of P / P0 programs of the
smallest size P0 run one after another, over this program's time (the speed-up of training
together).
Writes experiments/results/studies/program_batching_<device>.json after every case.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import envs
from armdn import scenes, train
from experiments import bench_harness
from lfd_common.io import write_json_atomic

OUT_DIR = Path(__file__).resolve().parents[1] / "results" / "studies"


def random_data(n: int, t: int, scene: str = "pick_place", seed: int = 0) -> train.TrainData:
    """n random sequences of t steps with the state size of `scene` (delta q, gripper, phi, psi)."""
    dims = envs.state_dims(scene)
    s = 7 + 1 + dims["n_phi"] + dims["n_psi"]
    states = np.random.default_rng(seed).normal(size=(n, t, s)).astype(np.float32)
    return train.TrainData(jnp.asarray(states), jnp.full((n,), t, jnp.int32))


def train_program(hyper: scenes.Hyper, points: int, data: train.TrainData):
    """(fn, args): `fn(*args)` trains `points` seeds of the auto-conditioned LSTM-MDN of `hyper`
    on `data`: `armdn.scenes.group_program`, jitted once so that only its first call compiles."""
    prog = scenes.group_program(("ac_lstm_mdn",), "pick_place", data, range(points), (1.0,), hyper)
    return jax.jit(jax.vmap(train.make_train(prog.config), in_axes=prog.in_axes)), prog.args


def time_program(hidden: int, points: int, steps: int, batch: int, data: train.TrainData, runs: int) -> dict[str, Any]:
    """One record: `points` models of width `hidden` trained `steps` steps as one program."""
    hyper = scenes.Hyper(hidden=hidden, n_steps=steps, batch_size=batch, learning_rate=1e-3, feedback="sample")
    program, args = train_program(hyper, points, data)
    rec = bench_harness.time_fn(f"train program, 3x{hidden}, {points} models", lambda *a: program(*a).metrics["loss"],
                                *args, n_runs=runs, n_warmup=1,
                                sizes={"hidden": hidden, "models": points, "steps": steps, "batch": batch,
                                       "T": int(data.states.shape[1]), "N": int(data.states.shape[0])})
    rec["s_per_step"] = rec["median_s"] / steps
    rec["s_per_step_per_model"] = rec["s_per_step"] / points
    return rec


def run(hidden: Sequence[int] = (128, 256), points: Sequence[int] = (3, 6, 12, 24), steps: int = 50, batch: int = 64,
        time_steps: int = 360, runs: int = 3, out: str | Path = OUT_DIR) -> Path:
    """Every (width, models) case; the JSON rewritten after each. Returns its path."""
    if not hidden or not points or min(hidden) < 1 or min(points) < 1:
        raise ValueError(f"hidden, points: expected positive sizes, got {tuple(hidden)}, {tuple(points)}")
    if steps < 1 or batch < 1 or time_steps < 2 or runs < 1:
        raise ValueError(f"steps, batch, time, runs: expected >= 1 (time >= 2), got {steps}, {batch}, {time_steps}, {runs}")
    dev = bench_harness.device_info()
    path = Path(out) / f"program_batching_{bench_harness.device_tag(dev)}.json"
    data = random_data(200, time_steps)
    records: list[dict[str, Any]] = []
    for h in hidden:
        base = None
        for p in sorted(points):
            rec = time_program(h, p, steps, batch, data, runs)
            base = base or rec
            rec["vs_one_program"] = (p / base["sizes"]["models"]) * base["median_s"] / rec["median_s"]
            records.append(rec)
            print(f"3x{h}, {p} models: {1e3 * rec['s_per_step']:.2f} ms per step "
                  f"({1e3 * rec['s_per_step_per_model']:.2f} per model; x{rec['vs_one_program']:.2f} vs "
                  f"{p // base['sizes']['models']} programs of {base['sizes']['models']}), compile {rec['compile_s']:.1f} s",
                  flush=True)
            write_json_atomic(path, {"study": "program_batching", "device": dev, "records": records})
    return path


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 256])
    p.add_argument("--points", type=int, nargs="+", default=[3, 6, 12, 24], help="models per program")
    p.add_argument("--steps", type=int, default=50, help="optimiser steps per timed program")
    p.add_argument("--batch", type=int, default=64, help="sequences per minibatch per model")
    p.add_argument("--time", type=int, default=360, help="steps per training sequence")
    p.add_argument("--runs", type=int, default=3, help="timed programs per case")
    p.add_argument("--out", default=str(OUT_DIR))
    a = p.parse_args(argv)
    print(f"wrote {run(a.hidden, a.points, a.steps, a.batch, a.time, a.runs, a.out)}")


if __name__ == "__main__":
    main()
