"""`python -m experiments sweep` and `eval` as two processes of JAX's multi-process runtime
(`jax.distributed`, CPU devices, gloo) give the one-process results, and only process 0 writes."""

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import sweep

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 300
SWEEP = dict(scenes=("reach",), variants=("ac_lstm_mdn",), seeds=2, n_demos=(4,), hidden=8, n_components=2, n_steps=4,
             episodes=3, eval_batch=3)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def sweep_flags(config: dict) -> list[str]:
    flags = []
    for k, v in config.items():
        flags += [f"--{k.replace('_', '-')}", *map(str, v if isinstance(v, tuple) else (v,))]
    return flags


def crashed(stderr: str) -> bool:
    return "Traceback (most recent call last)" in stderr


def launch(argv: list[str], n: int, logs: Path, devices_per_process: int = 1) -> list[tuple[str, str]]:
    """Run `python -m experiments ARGV` as n processes of one jax.distributed job on localhost;
    (stdout, stderr) of each. All are stopped once one fails or after TIMEOUT_S."""
    port, procs, files = free_port(), [], []
    for i in range(n):
        env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                   JAX_NUM_PROCESSES=str(n), JAX_PROCESS_ID=str(i),
                   XLA_FLAGS=f"--xla_force_host_platform_device_count={devices_per_process}")
        out, err = logs / f"{i}.out", logs / f"{i}.err"
        files.append((out, err))
        with open(out, "w") as fo, open(err, "w") as fe:
            procs.append(subprocess.Popen([sys.executable, "-m", "experiments", *argv], cwd=ROOT, env=env,
                                          stdout=fo, stderr=fe))
    deadline = time.monotonic() + TIMEOUT_S
    # a process that raised waits in jax's shutdown barrier for the others (minutes): stop at its traceback
    while time.monotonic() < deadline and any(p.poll() is None for p in procs) \
            and not any(p.returncode for p in procs) and not any(crashed(err.read_text()) for _, err in files):
        time.sleep(0.5)
    time.sleep(1.0)  # let a traceback finish
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()
    texts = [(out.read_text(), err.read_text()) for out, err in files]
    for i in sorted(range(n), key=lambda i: not crashed(texts[i][1])):  # the one that raised first
        code = procs[i].returncode
        assert code == 0, f"process {i}: exit {code} (-9: killed, on timeout or a failure)\n{texts[i][1][-3000:]}"
    return texts


def quiet(stdout: str) -> bool:
    """Nothing printed but gloo's own connection line."""
    return all(line.startswith("[Gloo]") for line in stdout.splitlines())


def table(cells: list[dict]) -> list[tuple]:
    return [(c["scene"], c["variant"], c["lr_scale"], c["eval_how"], c["success"]["per_seed"]) for c in cells]


@pytest.mark.slow
def test_two_process_sweep_equals_one_process_sweep_and_writes_once(reach_demos, tmp_path):
    config = dict(SWEEP, demos_dir=str(reach_demos))
    one = sweep.run(sweep.Config(**config, out=str(tmp_path / "one")))
    out, logs = tmp_path / "two", tmp_path / "logs"
    logs.mkdir()
    (out0, _), (out1, _) = launch(["sweep", *sweep_flags(config), "--out", str(out)], n=2, logs=logs)
    (run_dir,) = out.iterdir()  # exactly one run folder, process 0's
    assert run_dir.name.startswith("sweep-")
    two = json.loads((run_dir / "results.json").read_text())
    assert table(two["cells"]) == table(one["cells"])
    for a, b in zip(two["cells"], one["cells"]):
        np.testing.assert_allclose(a["loss_last"], b["loss_last"], rtol=1e-4)
        np.testing.assert_allclose(a["final_dist_cm_median"], b["final_dist_cm_median"], rtol=1e-3)
        assert a["success"]["n_episodes"] == 6
    assert two["device"].startswith("2 x ")  # the mesh spans both processes' devices
    assert [p.name for p in (run_dir / "runs").iterdir()] == ["reach_ac_lstm_mdn_random_n4"]
    assert sorted(p.name for p in (run_dir / "runs" / "reach_ac_lstm_mdn_random_n4" / "checkpoints").iterdir()) == [
        "seed_0", "seed_1"]
    assert {"config.json", "results.json", "results.md", "success.png"} <= {p.name for p in run_dir.iterdir()}
    assert "run folder" in out0 and quiet(out1)


@pytest.mark.slow
def test_two_process_eval_equals_one_process_eval_and_writes_once(reach_demos, tmp_path):
    from experiments import evaluate, train

    train.run(train.Config(scene="reach", variant="lstm", demos=str(reach_demos / "reach.npz"), n_demos=3, seeds=2,
                           hidden=8, n_steps=3, out=str(tmp_path / "train")))
    (trained,) = (tmp_path / "train").glob("train-reach-lstm-*")
    one_dir, two_dir = shutil.copytree(trained, tmp_path / "one"), shutil.copytree(trained, tmp_path / "two")
    one = evaluate.run(evaluate.Config(run=str(one_dir), episodes=3, batch=3, horizon=12))
    logs = tmp_path / "logs"
    logs.mkdir()
    before = {p.name for p in two_dir.iterdir()}
    (out0, _), (out1, _) = launch(["eval", "--run", str(two_dir), "--episodes", "3", "--batch", "3",
                                   "--horizon", "12"], n=2, logs=logs)
    two = json.loads((two_dir / "eval.json").read_text())
    assert two["success"]["per_seed"] == one["success"]["per_seed"] and two["success"]["n_episodes"] == 6
    np.testing.assert_allclose(two["final_dist_cm_median"], one["final_dist_cm_median"], rtol=1e-3)
    assert {p.name for p in two_dir.iterdir()} - before == {"eval.json", "examples.npz", "adaptation.png"}
    assert "success" in out0 and quiet(out1)
