#!/usr/bin/env bash
# What sets the quickstart's reach rate: its training (the quickstart's Hyper, or the table's
# reach recipe) against the number of demonstrations (48 or 200), 3 seeds x 128 episodes each,
# the auto-conditioned LSTM-MDN at the quickstart's size (3x64, 1500 steps). CPU, about 25 min
# on 2 cores. Writes $OUT/<demos>_<training>/sweep-*/results.{json,md} (default OUT=/tmp/reach_study).
#
#   bash experiments/results/quickstart/reach_study.sh
set -euo pipefail
OUT=${OUT:-/tmp/reach_study}
for n in 48 200; do
  python -m experiments demos --task reach --n $n --batch $((n < 64 ? n : 64)) --seed 0 \
    --goal-change-prob 1.0 --plot 0 --out "$OUT/demos_n$n/reach.npz"
  common="--protocols random --scenes reach --variants ac_lstm_mdn --seeds 3 --n-demos $n
    --n-steps 1500 --episodes 128 --demos-dir $OUT/demos_n$n --learning-rate 3e-3"
  # the quickstart's training: constant lr, the mixture mean fed back, sigma >= 0.1
  python -m experiments sweep $common --out "$OUT/n${n}_quickstart"
  # the table's reach recipe: cosine lr, a sample fed back, sigma >= 0.3, held at rest to 160 steps
  python -m experiments sweep $common --lr-schedule cosine --feedback sample --min-scale 0.3 \
    --hold-to 160 --out "$OUT/n${n}_recipe"
done
