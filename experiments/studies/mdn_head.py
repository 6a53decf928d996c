"""Study: the auto-conditioned LSTM-MDN's closed-loop reach success vs mixture size, covariance, beta-NLL.

    python -m experiments.studies.mdn_head DEMOS.npz 1:isotropic:0.001:0 5:diagonal:0.001:0 5:isotropic:0.001:1

Each spec is m:covariance:min_scale:nll_beta. One training seed (0), the sweep's other
hyperparameters (experiments.armdn_paper.Hyper), 256 reach episodes with a goal change (the
sweep's evaluation episodes, batch 256), prediction = mixture mean. Prints one line per spec.
"""

import dataclasses
import sys
import time

import numpy as np

from armdn import train as T
from experiments import armdn_paper as A


def main(path: str, specs: list[str]) -> None:
    demos, _ = A.load_demos("reach", path, 50)
    for spec in specs:
        m, cov, min_scale, beta = spec.split(":")
        tcfg = A.train_config("ac_lstm_mdn", 3, A.Hyper(n_components=int(m)))
        tcfg = dataclasses.replace(tcfg, nll_beta=float(beta),
                                   model=dataclasses.replace(tcfg.model, covariance=cov, min_scale=float(min_scale)))
        t0 = time.time()
        res = A.train_seeds(tcfg, T.data_from_demos(demos, tcfg.model), [0])
        ev, _ = A.evaluate(tcfg, res.state, "reach", 256, batch=256, how="mean")
        print(f"{spec}: success {ev.success.mean():.3f}, median final distance {100 * np.median(ev.final_dist):.2f} cm "
              f"(train {time.time() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
