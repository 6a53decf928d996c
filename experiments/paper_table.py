"""`python -m experiments paper-table --runs DIR ...`: the armdn paper table from sweep run folders.

    bash experiments/results/armdn/paper_table_gpu.sh           # the sweeps (GPU), see its header
    python -m experiments paper-table --runs <unpacked folders> --out experiments/results/armdn

Gathers the cells of every `sweep` run folder under --runs (their results.json), one cell per
(protocol, scene, variant, demonstrations); a cell found twice is an error, so the table never
mixes two runs of one configuration silently. Writes paper_table.json (every cell with its
hyperparameters, protocol, demonstration count and dataset hash, per-seed rates, the pooled
Wilson interval, the bootstrap interval over seeds and episodes, the task stages, the device),
paper_table.md (the table as the paper lays it out: variants x scenes, one block per protocol,
demonstration count, training setting and device, each row naming the options only its variant
takes, e.g. a mixture head's sigma floor; then the seconds of every training program and reading),
success_vs_demos.png where a cell was run at several demonstration counts, and
adaptation_<scene>_<protocol>.png (Fig. 3 style) for the auto-conditioned LSTM-MDN.
"""

from __future__ import annotations

import dataclasses
import json
import re
import textwrap
from pathlib import Path
from typing import Any

import numpy as np

import envs
from armdn import scenes
from envs import stages
from experiments import sweep
from experiments.plot import plot_adaptation
from lfd_common.io import save_palette_png, write_json_atomic

PAPER = {"lstm": (80, 0, 0), "ac_lstm": (90, 50, 25), "lstm_mdn": (90, 60, 30), "ac_lstm_mdn": (100, 100, 80)}
"""Success rates (%) of the paper's Table (real Sawyer; reach, pick-and-place, stacking), Zhang et al. 2019."""


@dataclasses.dataclass(frozen=True)
class Config:
    runs: tuple[str, ...] = dataclasses.field(default=(), metadata={
        "help": "folders holding sweep run folders (searched recursively for results.json)"})
    out: str = dataclasses.field(default="experiments/results/armdn", metadata={"help": "output folder"})

    def __post_init__(self):
        if not self.runs:
            raise ValueError("runs: expected at least one folder")
        for r in self.runs:
            if not Path(r).is_dir():
                raise ValueError(f"runs: no such folder {r!r}")


def key_of(cell: dict[str, Any]) -> tuple:
    """(protocol, scene, variant, demonstrations, training setting): one configuration."""
    return (cell.get("protocol", "random"), cell["scene"], cell["variant"], cell["n_demos"], setting(cell))


def dataset_hash(cell: dict[str, Any]) -> str:
    """The hash of the demonstrations a cell was trained on ('' where its results do not say)."""
    return str((cell.get("demos") or {}).get("hash", ""))


def cell_id(cell: dict[str, Any]) -> tuple:
    """`key_of`, the device and the dataset's hash: one measurement (the same configuration on a
    CPU and a GPU, or on two draws of its demonstrations, are two)."""
    return key_of(cell) + (str(cell.get("device")), dataset_hash(cell))


def block_tag(cell: dict[str, Any], cells: list[dict[str, Any]]) -> str:
    """The dataset's hash where another cell of the same configuration and device was trained on
    other demonstrations (their table blocks are then told apart by it), else ''."""
    twins = {dataset_hash(c) for c in cells if cell_id(c)[:-1] == cell_id(cell)[:-1]}
    return dataset_hash(cell) if len(twins) > 1 else ""


def setting(cell: dict[str, Any]) -> str:
    """A cell's whole setting, '3x64 LSTM, 2000 steps, lr 0.001, cosine, held to 360 steps,
    sigma >= 0.3, feedback sample': its training, its `variant_options`, then how its policy
    read the model (`_setting_parts`)."""
    base, opts, how = _setting_parts(cell)
    return base + opts + how


def training_setting(cell: dict[str, Any]) -> str:
    """'3x64 LSTM, 2000 steps, lr 0.001, cosine, held to 360 steps': the part of `setting` that
    every variant of one command shares (and how the policy read the model), one table block."""
    base, _, how = _setting_parts(cell)
    return base + how


def variant_options(cell: dict[str, Any]) -> str:
    """', sigma >= 0.3, feedback sample': the part of `setting` that only some variants take
    (the mixture head's sigma floor and beta-NLL, the auto-conditioning options), '' if none."""
    return _setting_parts(cell)[1]


def _setting_parts(cell: dict[str, Any]) -> tuple[str, str, str]:
    """(training, options, reading) of a cell, the parts of `setting`. Training: the size,
    length, minibatch (', batch 64' where not 16) and learning rate a cell was trained with, and
    how its training sequences were held at rest (', held to 360 steps': every one to the longest
    demonstration + `hold_steps`; cells made before that rule held each one `hold_steps` past its
    own end: ', held +124 steps'). Options: for a mixture head a sigma floor or beta-NLL other
    than the defaults (', sigma >= 0.03', ', beta-NLL 1'), and, for the auto-conditioned
    variants, the auto-conditioning options that differ from the defaults (', feedback sample',
    ', gradient through feedback', ', phi from feedback'). Reading: how its policy read the model
    when it was not the mixture mean (', sampled', ', mode')."""
    h = cell.get("hyper") or {}
    lr = h.get("learning_rate", float("nan")) * cell.get("lr_scale", 1.0)
    how = cell.get("eval_how", "mean")
    hold = h.get("hold_steps", 0) or h.get("hold_to", 0)
    held = "" if not hold else f", held to {cell['held_to']} steps" if cell.get("held_to") else f", held +{hold} steps"
    cos = ", cosine" if h.get("lr_schedule", "constant") == "cosine" else ""
    batch = "" if h.get("batch_size", 16) == 16 else f", batch {h['batch_size']}"
    decay = "" if not h.get("weight_decay", 0.0) else f", weight decay {h['weight_decay']:g}"
    head_kind, auto = scenes.VARIANTS.get(cell.get("variant"), ("mdn", True))
    # teacher forcing feeds nothing back, and an MSE head has no sigma: those options do not act
    ac = "" if not auto else (("" if h.get("feedback", "mean") == "mean" else f", feedback {h['feedback']}")
                              + ("" if h.get("stop_gradient", True) else ", gradient through feedback")
                              + ("" if h.get("phi_input", "data") == "data" else ", phi from feedback"))
    default = scenes.Hyper()
    head = "" if head_kind != "mdn" else (
        ("" if h.get("min_scale", default.min_scale) == default.min_scale else f", sigma >= {h['min_scale']:g}")
        + ("" if h.get("nll_beta", default.nll_beta) == default.nll_beta else f", beta-NLL {h['nll_beta']:g}"))
    return (f"3x{h.get('hidden', '?')} LSTM, {h.get('n_steps', '?')} steps{batch}, lr {lr:.2g}{cos}{decay}{held}", head + ac,
            "" if how == "mean" else {"sample": ", sampled", "mode": ", mode"}[how])


def setting_tag(cell: dict[str, Any]) -> str:
    """The `setting` and the device kind as a file-name part: 'w64_2000steps_lr0.001_cosine_heldto360steps_cpu'
    ('_h100', '_h200' for one of those GPUs, else the device string without spaces and
    punctuation): one per setting and device, so no two cells share a plot."""
    tag = setting(cell).replace("3x", "w", 1).replace(" LSTM", "").replace(", ", "_").replace(" >= ", "_min")
    tag = re.sub(r"[^A-Za-z0-9._+-]+", "", tag)
    device = str(cell.get("device")).lower()
    chip = re.fullmatch(r"1 x nvidia ([a-z]\d{2,4})\b.*", device)
    return tag + "_" + ("cpu" if "cpu" in device else chip.group(1) if chip else re.sub(r"[^a-z0-9]+", "", device))


def gather(folders: tuple[str, ...]) -> tuple[list[dict[str, Any]], dict[tuple, Path]]:
    """Every cell of the results.json files under `folders`, with its run folder."""
    cells, where = [], {}
    for f in folders:
        for res in sorted(Path(f).rglob("results.json")):
            data = json.loads(res.read_text())
            if "cells" not in data:
                continue
            for c in data["cells"]:
                c = dict(c, device=data.get("device"), hyper=data.get("hyper"), eval_seed=data.get("eval_seed"))
                k = cell_id(c)
                if k in where:
                    raise ValueError(f"cell {k} is in both {where[k]} and {res.parent}: keep one run of it")
                where[k] = res.parent
                cells.append(c)
    if not cells:
        raise ValueError(f"runs: no sweep results.json under {folders}")
    return cells, where


def markdown(cells: list[dict[str, Any]]) -> str:
    lines = []
    shown = [s for s in envs.TASKS if any(c["scene"] == s for c in cells)]
    tags = {cell_id(c): block_tag(c, cells) for c in cells}
    block_of = {cell_id(c): (c.get("protocol", "random"), c["n_demos"], training_setting(c), c.get("device"),
                             tags[cell_id(c)]) for c in cells}
    blocks = sorted(set(block_of.values()), key=lambda b: (b[0] != "paper", b[1], b[2], str(b[3]), b[4]))
    for block in blocks:
        proto, n, train, device, tag = block
        mine = [c for c in cells if block_of[cell_id(c)] == block]
        data = f", dataset {tag}" if tag else ""
        lines += [f"**Protocol {proto}, {n} demonstrations per scene, {train}, {device}{data}.** Cells: pooled success "
                  "[95% Wilson] {95% bootstrap over seeds and episodes} (per seed); the paper's rate after the slash; "
                  "a variant's own options in brackets.",
                  "", "| variant | " + " | ".join(shown) + " |", "|---|" + "---|" * len(shown)]
        for v in scenes.VARIANTS:
            for opts in sorted({variant_options(c) for c in mine if c["variant"] == v}):
                row = []
                for s in shown:
                    c = next((c for c in mine if c["variant"] == v and c["scene"] == s and variant_options(c) == opts), None)
                    paper = PAPER[v][envs.TASKS.index(s)]
                    if c is None:
                        row.append(f"– / {paper}%")
                        continue
                    sr = c["success"]
                    boot = sr.get("ci95_seeds", [np.nan, np.nan])
                    row.append(f"{100 * sr['rate']:.1f}% [{100 * sr['ci95'][0]:.1f}, {100 * sr['ci95'][1]:.1f}] "
                               f"{{{100 * boot[0]:.1f}, {100 * boot[1]:.1f}}} ("
                               + " / ".join(f"{100 * p:.0f}" for p in sr["per_seed"]) + f") / {paper}%")
                label = v + (f" ({opts.removeprefix(', ')})" if opts else "")
                lines.append(f"| {label} | " + " | ".join(row) + " |")
        lines.append("")
    staged = [c for c in cells if c.get("stages")]
    if staged:
        lines += ["Task stages (`envs.stages.task_stages`):", "",
                  "| protocol | scene | variant | demos | training | device | dataset | " + " | ".join(stages.STAGES) + " |",
                  "|---|---|---|---|---|---|---|" + "---|" * len(stages.STAGES)]
        for c in sorted(staged, key=cell_id):
            lines.append(f"| {' | '.join(str(x) for x in cell_id(c))} | "
                         + " | ".join(f"{100 * c['stages'][k]:.1f}%" for k in stages.STAGES) + " |")
    split = [c for c in cells if stages.success_by_line(c.get("success_by", {}))]
    if split:
        lines += ["", "Success by what the episode asked for (`envs.stages.episode_conditions`; the "
                  "cells whose results hold it):", "",
                  "| protocol | scene | variant | demos | training | device | dataset | success by condition |",
                  "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {' | '.join(str(x) for x in cell_id(c))} | {stages.success_by_line(c['success_by'])} |"
                  for c in sorted(split, key=cell_id)]
    return "\n".join(lines) + "\n"


def programs(cells: list[dict[str, Any]], where: dict[tuple, Path]) -> list[dict[str, Any]]:
    """The training programs behind `cells`, each with its seconds: one per run folder, protocol,
    scene, demonstration count and set of variants trained together (`trained_with`; its seeds and
    learning-rate scales train in the same program), with `train_s` once and `eval_s` per reading
    (each reading evaluates the program's variants in one call). Cells whose `program` names
    others (one program on several scenes or protocols) count as one program, its readings by cell."""
    progs: dict[tuple, dict[str, Any]] = {}
    for c in sorted(cells, key=cell_id):
        variants = tuple(c.get("trained_with") or [c["variant"]])
        protocol, how = c.get("protocol", "random"), c.get("eval_how", "mean")
        merged = len(c.get("program") or []) > 1  # trained in one program with other scenes / protocols
        key = (str(where[cell_id(c)]),) + ((tuple(c["program"]),) if merged else (protocol, c["scene"], c["n_demos"], variants))
        p = progs.setdefault(key, {"protocol": protocol, "scene": c["scene"], "n_demos": c["n_demos"],
                                   "variants": list(variants), "setting": "", "device": c.get("device"),
                                   "train_s": c.get("train_s"), "eval_s": {}})
        for field, value in (("protocol", protocol), ("scene", c["scene"])):
            if value not in p[field].split(" + "):
                p[field] += f" + {value}"
        p["setting"] = max(p["setting"], setting(dict(c, eval_how="mean")), key=len)  # the auto-conditioned options
        p["eval_s"].setdefault(f"{protocol} {c['scene']} {how}" if merged else how, c.get("eval_s"))
    return list(progs.values())


def time_markdown(progs: list[dict[str, Any]]) -> str:
    """Seconds per training program and reading, and the sum per device. Programs that one GPU
    call ran side by side overlap in time, so a call's wall time is below the sum of its programs'."""
    def sec(x):
        return "–" if x is None else f"{x:.0f}"
    lines = ["Time (seconds) of each training program and of each reading of its variants (`train_s`, `eval_s`):", "",
             "| protocol | scene | variants (one program) | demos | training | device | train | evaluation per reading |",
             "|---|---|---|---|---|---|---|---|"]
    for p in sorted(progs, key=lambda p: (p["protocol"], p["scene"], str(p["device"]), p["n_demos"], p["setting"])):
        reads = ", ".join(f"{how} {sec(s)}" for how, s in p["eval_s"].items())
        lines.append(f"| {p['protocol']} | {p['scene']} | {', '.join(p['variants'])} | {p['n_demos']} | {p['setting']} "
                     f"| {p['device']} | {sec(p['train_s'])} | {reads} |")
    lines += ["", "| device | programs | train | evaluation | total |", "|---|---|---|---|---|"]
    for device in sorted({str(p["device"]) for p in progs}):
        mine = [p for p in progs if str(p["device"]) == device]
        train = sum(p["train_s"] or 0.0 for p in mine)
        ev = sum(s or 0.0 for p in mine for s in p["eval_s"].values())
        lines.append(f"| {device} | {len(mine)} | {train:.0f} | {ev:.0f} | {train + ev:.0f} |")
    return "\n".join(lines) + "\n"


def plot_vs_demos(cells: list[dict[str, Any]], path: Path) -> Path | None:
    """Success against the number of demonstrations, one line per (protocol, scene, variant,
    training setting, device); the lines are set a little apart along x so that equal rates
    (e.g. several at 100%) stay visible."""
    groups: dict[tuple, list] = {}
    for c in cells:
        k = key_of(c)
        groups.setdefault(k[:3] + k[4:] + (str(c.get("device")),), []).append(c)
    groups = {k: sorted(v, key=lambda c: c["n_demos"]) for k, v in groups.items() if len(v) > 1}
    if not groups:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    ticks = set()
    markers = "osD^vP"
    for i, ((proto, scene, variant, train, device), cs) in enumerate(sorted(groups.items())):
        n = [c["n_demos"] for c in cs]
        ticks.update(n)
        dodge = 1.0 + 0.025 * (i - (len(groups) - 1) / 2)
        r = np.array([100 * c["success"]["rate"] for c in cs])
        lo = r - np.array([100 * c["success"].get("ci95_seeds", c["success"]["ci95"])[0] for c in cs])
        hi = np.array([100 * c["success"].get("ci95_seeds", c["success"]["ci95"])[1] for c in cs]) - r
        label = textwrap.fill(f"{scene} {variant} ({proto}, {train}; {device})", 70)
        ax.errorbar(np.array(n) * dodge, r, yerr=np.maximum(0.0, [lo, hi]), marker=markers[i % len(markers)],
                    capsize=3, label=label)
    ax.set_xscale("log")
    ax.minorticks_off()
    ax.set_xticks(sorted(ticks), [str(t) for t in sorted(ticks)])
    ax.set_xlabel("demonstrations")
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 102)
    ax.set_title("armdn: success vs demonstrations (95% bootstrap over seeds and episodes)", fontsize=8)
    fig.tight_layout()
    # below the axes and their label (no point hidden); the saved figure grows to hold it
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    save_palette_png(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def run(config: Config) -> dict[str, Any]:
    cells, where = gather(config.runs)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    progs = programs(cells, where)
    table = {"paper_reference": {"source": "Zhang et al. 2019, real Sawyer; reach / pick_place / stack (%)",
                                 "rates": PAPER}, "cells": sorted(cells, key=key_of), "programs": progs}
    write_json_atomic(out / "paper_table.json", table)
    (out / "paper_table.md").write_text(markdown(cells) + "\n" + time_markdown(progs))
    written = [out / "paper_table.json", out / "paper_table.md"]
    curve = plot_vs_demos(cells, out / "success_vs_demos.png")
    if curve is not None:
        written.append(curve)
    for c in cells:
        proto, scene, variant, n, train = key_of(c)
        if variant != "ac_lstm_mdn" or scene == "reach":
            continue
        ex = where[cell_id(c)] / f"examples_{sweep.examples_name(c)}.npz"
        if ex.exists():
            with np.load(ex) as f:
                ex = {k: f[k] for k in f.files}
            if "lr_scale" in ex:  # one row per sweep point of the run: this cell's learning rate
                rows = np.isclose(ex["lr_scale"], c.get("lr_scale", 1.0))
                ex = {k: v[rows] if k in ("ee_pos", "goal", "gripper", "phi", "qpos") else v for k, v in ex.items()}
            tag = block_tag(c, cells)
            written.append(plot_adaptation(
                ex["ee_pos"], ex["goal"], out / f"adaptation_{scene}_{proto}_n{n}_{setting_tag(c)}{'_' + tag if tag else ''}.png",
                title=f"{scene}, {proto} protocol, auto-conditioned LSTM-MDN ({n} demos, {train}): gripper path",
                longest_demo=c["longest_demo"], gripper=ex.get("gripper")))
    print(markdown(cells))
    for p in written:
        print(f"wrote {p}")
    return {"cells": len(cells), "written": [str(p) for p in written]}
