"""Study: the auto-conditioned LSTM-MDN's closed-loop reach success vs its MDN head and feedback.

    python -m experiments.studies.mdn_head DEMOS.npz --seeds 3 1:isotropic:0.001:0 5:isotropic:0.1:1:sample

Each spec is m:covariance:min_scale:nll_beta[:feedback] (feedback: the prediction fed back on
the self-fed training steps, mean (default) or sample). Training seeds 0..S-1 as one vmapped
program, the sweep's other hyperparameters (armdn.scenes.Hyper), 256 reach episodes
with a goal change (the sweep's evaluation episodes, batch 256), prediction = mixture mean.
Prints one line per spec: pooled success, per-seed success, median final distance.
"""

import argparse
import dataclasses
import time

import numpy as np

from armdn import evaluation, scenes, train


def spec_config(spec: str) -> train.TrainConfig:
    """The ac_lstm_mdn TrainConfig of one spec m:covariance:min_scale:nll_beta[:feedback]."""
    m, cov, min_scale, beta, *rest = spec.split(":")
    tcfg = scenes.train_config("ac_lstm_mdn", "reach", scenes.Hyper(n_components=int(m), min_scale=float(min_scale), nll_beta=float(beta)))
    return dataclasses.replace(tcfg, model=dataclasses.replace(tcfg.model, covariance=cov),
                               unroll=dataclasses.replace(tcfg.unroll, feedback=rest[0] if rest else "mean"))


def main(path: str, specs: list[str], n_seeds: int = 1) -> None:
    demos, _ = scenes.load_demos("reach", path, 50)
    for spec in specs:
        tcfg = spec_config(spec)
        t0 = time.time()
        res = scenes.train_seeds(tcfg, train.data_from_demos(demos, tcfg.model), list(range(n_seeds)))
        t_train = time.time() - t0
        ev, _ = evaluation.evaluate(tcfg, res.state, "reach", 256, batch=256, how="mean")
        per_seed = np.round(100 * ev.success.mean(axis=1), 1).tolist()
        print(f"{spec}: success {ev.success.mean():.3f} (per seed % {per_seed}), median final distance "
              f"{100 * np.median(ev.final_dist):.2f} cm (train {t_train:.0f} s, {n_seeds} seeds)", flush=True)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("demos")
    p.add_argument("specs", nargs="+")
    p.add_argument("--seeds", type=int, default=1)
    a = p.parse_args()
    main(a.demos, a.specs, a.seeds)
