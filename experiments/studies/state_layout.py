"""Study: which armdn state layout lets the closed loop reach the goal (reach scene, one seed).

    python -m experiments.studies.state_layout DEMOS.npz

Trains the auto-conditioned LSTM-MDN (3x64, m=5, u=5, v=5, 1500 steps) with each of the state
layouts (delta: measured / commanded) x (phi: world / relative to the end effector) and
evaluates 128 reach episodes with a goal change, 160 steps, prediction = mixture mean. Prints
success and the median final distance per layout.
"""

import dataclasses
import sys

import numpy as np

from armdn import evaluation, scenes, train
from armdn.unroll import UnrollConfig


def main(path: str) -> None:
    demos, _ = scenes.load_demos("reach", path, 50)
    for delta, frame in (("measured", "world"), ("measured", "ee"), ("commanded", "ee")):
        tcfg = scenes.train_config("ac_lstm_mdn", "reach", scenes.Hyper(v=5))
        tcfg = dataclasses.replace(tcfg, unroll=UnrollConfig(u=5, v=5),
                                   model=dataclasses.replace(tcfg.model, delta=delta, phi_frame=frame))
        res = scenes.train_seeds(tcfg, train.data_from_demos(demos, tcfg.model), [0])
        ev, _ = evaluation.evaluate(tcfg, res.state, "reach", 128, batch=128, how="mean")
        print(f"delta={delta}, phi_frame={frame}: success {ev.success.mean():.3f}, "
              f"median final distance {100 * np.median(ev.final_dist):.1f} cm", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
