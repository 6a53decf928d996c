"""Benchmark: the armdn train step (forward, backward, clipped Adam update) in JAX and PyTorch.

    python -m experiments.bench_armdn --suite cpu            # small sizes, any machine
    python -m experiments.bench_armdn --suite gpu --out DIR  # B=256, T=100, 3 x 256, m=20, S=16

Times a jitted `armdn.train.make_train_step` under teacher forcing (v = 0; wavefront and
layer-by-layer scans) and auto-conditioning (u = v = 5; with and without the teacher-forced
replay of the fed inputs), and in the gpu suite the PyTorch peer of the same model and
schedule (`experiments/bench_armdn_torch.py`: cuDNN `nn.LSTM` for teacher forcing, an
`nn.LSTMCell` loop for auto-conditioning) in the same process; each JAX record gets its
speed-up over the peer of its schedule. Each JAX record carries the analytic FLOPs of a step
(XLA's cost analysis counts a loop body once, so it is not used), the time floor at the
device's peak rate (TF32 tensor cores for JAX's default f32 matmul precision on GPUs, FP32
for "highest") and the distance to it (median / floor). JSON:
experiments/results/bench/armdn_train_step_<suite>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from armdn import model, train, unroll
from experiments import bench_harness
from experiments import bench_armdn_torch as peer

SUITES = {
    # full size: B=256, T=100, 3 x 256 LSTM, m=20 isotropic, state dim 16 (predicted whole)
    "gpu": dict(B=256, T=100, L=3, H=256, M=20, S=16, n_runs=20),
    "cpu": dict(B=16, T=50, L=3, H=64, M=5, S=16, n_runs=10),
}

# dense peak rates (FLOP/s) by device kind: fp32 (CUDA cores), tf32 and bf16 (tensor cores)
PEAKS = {
    "H100": {"fp32": 67e12, "tf32": 494.7e12, "bf16": 989.4e12},
    "H200": {"fp32": 67e12, "tf32": 494.7e12, "bf16": 989.4e12},
}


@dataclasses.dataclass(frozen=True)
class Config:
    suite: str = dataclasses.field(default="cpu", metadata={"help": "problem sizes", "choices": tuple(SUITES)})
    out: str = dataclasses.field(default="", metadata={"help": "output folder (default experiments/results/bench)"})
    torch: bool = dataclasses.field(default=False, metadata={"help": "also time the PyTorch peer in the cpu suite (the gpu suite always tries)"})


def model_config(sz: dict[str, int]) -> model.ModelConfig:
    """S = 8 + n_phi + 3 = 16 (n_phi 5), the whole state predicted (D = S), as the torch peer."""
    return model.ModelConfig(n_phi=sz["S"] - 11, n_layers=sz["L"], hidden=sz["H"], n_components=sz["M"], predict="state",
                             phi_frame="world")


def step_flops(sz: dict[str, int], auto_conditioning: bool) -> float:
    """Matmul FLOPs of one train step: 3x the forward (the backward costs two matmuls per one).

    Forward per time step: sum_l 2 B (S + [l > 0] H + H) 4H for the gates, 2 B (L H) P for the
    head (P = m (D + 2)); auto-conditioning adds the in-scan mixture mean 2 B (L H) m (D + 1) and
    the feedback projection 2 B D (L 4H). Elementwise work is not counted.
    """
    B, Tn, L, H, Mc, S = sz["B"], sz["T"], sz["L"], sz["H"], sz["M"], sz["S"]
    D = S
    gates = sum(2 * B * (S + (H if l > 0 else 0) + H) * 4 * H for l in range(L))
    head = 2 * B * L * H * Mc * (D + 2)
    ac = (2 * B * L * H * Mc * (D + 1) + 2 * B * D * L * 4 * H) if auto_conditioning else 0
    return 3.0 * Tn * (gates + head) + Tn * ac  # the in-scan head has no gradient (stop_gradient)


def _peak(kind: str) -> dict[str, float] | None:
    return next((v for k, v in PEAKS.items() if k in kind), None)


def _jax_case(name: str, sz: dict[str, int], ucfg: unroll.UnrollConfig, precision: str | None = None) -> dict[str, Any]:
    mcfg = model_config(sz)
    cfg = train.TrainConfig(model=mcfg, unroll=ucfg, batch_size=sz["B"])
    states = jax.random.normal(jax.random.key(0), (sz["B"], sz["T"], sz["S"]), jnp.float32)
    lengths = jnp.full((sz["B"],), sz["T"], jnp.int32)
    data = train.TrainData(states, lengths)
    state = train.init_state(jax.random.key(1), data, cfg)
    step = train.make_train_step(cfg)
    if precision is not None:
        inner = step
        step = lambda *a: _with_precision(precision, inner, *a)  # noqa: E731
    fn = jax.jit(step)
    key = jax.random.key(2)
    ac = ucfg.v > 0
    rec = bench_harness.time_fn(name, fn, state, states, lengths, key, n_runs=sz["n_runs"], n_warmup=3,
                        sizes={k: v for k, v in sz.items() if k != "n_runs"},
                        schedule={"u": ucfg.u, "v": ucfg.v, "feedback": ucfg.feedback, "wavefront": ucfg.wavefront,
                                  "scan_unroll": ucfg.scan_unroll},
                        matmul_precision=precision or "default", framework="jax")
    flops = step_flops(sz, ac)
    rec["flops_analytic"] = flops
    rec["achieved_flops_per_s"] = flops / rec["median_s"]
    peak = _peak(rec["device"]["device_kind"])
    if peak is not None:
        kind = "fp32" if precision == "highest" else "tf32"
        rec["peak_flops_per_s"] = peak[kind]
        rec["peak_kind"] = kind
        rec["floor_s"] = flops / peak[kind]
        rec["distance_to_floor"] = rec["median_s"] / rec["floor_s"]
    return rec


def _with_precision(precision, fn, *args):
    with jax.default_matmul_precision(precision):
        return fn(*args)


def run(suite: str | Config = "cpu", out_dir: str | None = None, *, with_torch: bool | None = None) -> list[dict[str, Any]]:
    """Run a suite, print a Markdown table, write armdn_train_step_<suite>.json; return the records.

    The PyTorch peer runs where torch imports, by default in the gpu suite only (`with_torch`
    overrides); where it cannot, a skipped record says why.
    """
    if isinstance(suite, Config):
        suite, out_dir, with_torch = suite.suite, suite.out or None, (True if suite.torch else None)
    if suite not in SUITES:
        raise ValueError(f"suite: expected one of {sorted(SUITES)}, got {suite!r}")
    sz = SUITES[suite]
    ac = dict(u=5, v=5, feedback="mean", stop_gradient=True)
    cases = [
        ("jax teacher forcing, wavefront scan", unroll.UnrollConfig(v=0, wavefront=True)),
        ("jax teacher forcing, layer-by-layer scan", unroll.UnrollConfig(v=0, wavefront=False)),
        ("jax auto-conditioning u=5 v=5", unroll.UnrollConfig(**ac)),
        ("jax auto-conditioning u=5 v=5, no replay", unroll.UnrollConfig(**ac, replay=False)),
    ]
    if suite == "gpu":
        cases += [
            ("jax teacher forcing, wavefront scan, unroll 4", unroll.UnrollConfig(v=0, wavefront=True, scan_unroll=4)),
            ("jax auto-conditioning u=5 v=5, unroll 5", unroll.UnrollConfig(**ac, scan_unroll=5)),
            ("jax auto-conditioning u=5 v=5, unroll 10", unroll.UnrollConfig(**ac, scan_unroll=10)),
        ]
    records = []
    for name, ucfg in cases:
        records.append(_jax_case(name, sz, ucfg))
        print(f"{name}: {1e3 * records[-1]['median_s']:.3f} ms", flush=True)
    if suite == "gpu":
        records.append(_jax_case("jax teacher forcing, wavefront scan, fp32 highest", sz,
                                 unroll.UnrollConfig(v=0, wavefront=True), precision="highest"))
        records.append(_jax_case("jax auto-conditioning u=5 v=5, fp32 highest", sz, unroll.UnrollConfig(**ac),
                                 precision="highest"))
    if with_torch is None:
        with_torch = suite == "gpu"
    ok, why = (False, "not requested (the peer runs in the gpu suite, or with --torch)") if not with_torch else _torch_available()
    torch_recs = []
    if ok:
        tsz = {k: sz[k] for k in ("B", "T", "L", "H", "M", "S")}
        tsz["D"] = sz["S"]
        n = max(3, sz["n_runs"] // 2)
        torch_recs = [peer.time_train_step(tsz, auto_conditioning=False, n_runs=n),
                      peer.time_train_step(tsz, auto_conditioning=True, n_runs=n)]
        records += torch_recs
    else:
        records.append(bench_harness.skipped("torch peer", why, {k: v for k, v in sz.items() if k != "n_runs"}))
    by_name = {r["name"]: r for r in records}
    if torch_recs:
        tf_base, ac_base = torch_recs
        for r in records:
            if r.get("framework") == "jax":
                bench_harness.add_ratio(r, ac_base if r["schedule"]["v"] > 0 else tf_base, key="speedup_vs_torch")
    else:  # no peer: ratios against the plain scans (layer by layer; auto-conditioning without replay)
        tf_base = by_name["jax teacher forcing, layer-by-layer scan"]
        ac_base = by_name["jax auto-conditioning u=5 v=5, no replay"]
        for r in records:
            if r.get("framework") == "jax" and r is not tf_base and r is not ac_base:
                bench_harness.add_ratio(r, ac_base if r["schedule"]["v"] > 0 else tf_base, key="speedup_vs_plain_scan")
    path = bench_harness.write_json(f"armdn_train_step_{suite}", records, out_dir)
    print(bench_harness.markdown_table(records))
    print(f"wrote {path}")
    return records


def _torch_available() -> tuple[bool, str]:
    return peer.available()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", choices=sorted(SUITES), default="cpu")
    p.add_argument("--out", default=None, help="output folder (default experiments/results/bench)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--torch", dest="torch", action="store_true", default=None, help="time the PyTorch peer")
    g.add_argument("--no-torch", dest="torch", action="store_false", help="skip the PyTorch peer")
    a = p.parse_args(argv)
    run(a.suite, a.out, with_torch=a.torch)


if __name__ == "__main__":
    main()
