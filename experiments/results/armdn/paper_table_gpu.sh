#!/usr/bin/env bash
# The armdn paper table on one GPU, as run on the lent machine: expert demonstrations of each
# (scene, protocol), then one `python -m experiments sweep` process per cell, several at once
# on the one GPU (each cell trains 3 seeds in one jit(vmap); a cell alone leaves the GPU idle
# most of the time, so cells side by side share it).
#
#   CELLS="paper:pick_place:ac_lstm_mdn:200 paper:stack:ac_lstm_mdn:200:124" \
#     bash experiments/results/armdn/paper_table_gpu.sh
#   CELLS_FILE=experiments/results/armdn/table_cells.txt LIMIT=0 JOBS=4 \
#     bash experiments/results/armdn/paper_table_gpu.sh     # the whole table, one command
#
# Each cell is protocol:scene:variants:demonstrations[:hold steps[:hidden:steps:batch[:lr[:options]]]]
# (protocols and scenes +-separated: one sweep; with `hold-to=<steps>` in the options, a head's
# programs on every scene and protocol of the cell train as one; variants comma-separated: those
# of one head train as one program; `--hold-steps`, default 0;
# the next four default to HIDDEN, STEPS, BATCH, LR; options: more sweep flags as
# name=value,name=value, e.g. phi-input=fed,feedback=sample; several values joined by +, e.g.
# how=mean+mode); LR, SCHEDULE (constant / cosine), SEEDS,
# EPISODES and LRS set the rest; SIDE=<episodes> adds a side-by-side of every manipulation cell
# with the hsmm plan (SIDE_HOW: armdn's prediction); DEMOS names a
# folder of datasets made beforehand (<scene>[_paper].npz; the missing ones are made here). Writes under $OUT (default /tmp/out):
# table.tar.gz with every cell's results.json / results.md / examples npz, the demonstration
# summaries and the logs, and the table itself (`python -m experiments paper-table` of these cells,
# in table/). CELLS_FILE: the cells one per line (# comments), when CELLS is not set. JOBS: at most
# this many cells at once (default all). LIMIT=0: no time limit (the lent machine stops a command
# at 10 minutes; a user's machine need not). Deterministic GPU ops (XLA_FLAGS) so a rerun gives the
# same table. RESUME=<steps>: each cell trains in chunks of that many steps, its state written
# after each into /tmp/resume/<cell tag> (a warm lent machine keeps /tmp between calls): a cell
# stopped at LIMIT continues from its last chunk when the same command runs again there.
# Time on an H200, to size LIMIT: a 3x256 cell of 200 pick_place demonstrations trains its 3 seeds
# in about 220 s, each reading of 3 x 1000 episodes takes 40-65 s, a SIDE=500 side-by-side about
# 135 s; making 500 demonstrations here takes about 60 s (paper_table.md, the time section). With
# stop-gradient=false,phi-input=fed the same cell trains longer than one 10-minute call: RESUME=1000
# and the command twice (on an H100 the first call trained it in under 477 s, the second evaluated).
set -u
OUT=${OUT:-/tmp/out}
LIMIT=${LIMIT:-540}            # seconds for the whole script (cells still running are stopped)
HIDDEN=${HIDDEN:-256}
STEPS=${STEPS:-5000}
EPISODES=${EPISODES:-1000}
LR=${LR:-1e-3}
SEEDS=${SEEDS:-3}
SCHEDULE=${SCHEDULE:-constant}
BATCH=${BATCH:-16}
LRS=${LRS:-1}                  # learning-rate multipliers trained together (--lr-scales), space-separated
NMAX=${NMAX:-200}
CELLS=${CELLS:-$( [ -n "${CELLS_FILE:-}" ] && sed 's/#.*//' "$CELLS_FILE" | tr -s ' \n' ' ')}
[ -n "$CELLS" ] || { echo "no cells: set CELLS or CELLS_FILE"; exit 1; }
JOBS=${JOBS:-0}                # cells at once; 0: all
start=$(date +%s)
# seconds left before LIMIT (less a margin); 0 means no limit (timeout 0 runs without one)
left() { [ "$LIMIT" -eq 0 ] && echo 0 || echo $(( LIMIT - ($(date +%s) - start) - 20 )); }
. experiments/gpu_env.sh || exit 1
D=${DEMOS:-/tmp/demos}; R=/tmp/runs; L=$OUT/logs
rm -rf "$R" /tmp/pack  # a warm machine keeps /tmp between calls: pack only this call's cells
mkdir -p "$D" "$R" "$L"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$L/device.txt" 2>&1

# the datasets the cells need, made in parallel
needed=$(for c in $CELLS; do IFS=: read -r p s v n h <<< "$c"; for pp in ${p//+/ }; do for ss in ${s//+/ }; do
  echo "$ss:$pp"; done; done; done | sort -u)
for sp in $needed; do
  IFS=: read -r s p <<< "$sp"
  f="$D/$s$([ "$p" = random ] || echo "_$p").npz"
  gc=$([ "$s" = stack ] && echo -1 || echo 1)
  [ -f "$f" ] && continue
  python3 -m experiments demos --task "$s" --protocol "$p" --n "$NMAX" --batch "$NMAX" --only-success true \
    --plot 0 --goal-change-prob "$gc" --seed 0 --out "$f" > "$L/demos_${s}_$p.log" 2>&1 &
done
wait
cp "$D"/*.summary.json "$L"/ 2>/dev/null

if [ "$LIMIT" -gt 0 ] && [ "$(left)" -lt 1 ]; then echo "no time left for the cells (LIMIT=$LIMIT s, datasets took $(( $(date +%s) - start )) s)"; exit 1; fi
for c in $CELLS; do
  while [ "$JOBS" -gt 0 ] && [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
  left=$(left)
  if [ "$LIMIT" -gt 0 ] && [ "$left" -lt 1 ]; then echo "cell $c: not started, no time left"; continue; fi
  IFS=: read -r p s v n h w k b r o <<< "$c"
  h=${h:-0}; w=${w:-$HIDDEN}; k=${k:-$STEPS}; b=${b:-$BATCH}; r=${r:-$LR}
  tag="$p-$s-$v-n$n-h$h-w$w-k$k-b$b-lr$r${o:+-${o//[=,+]/-}}$([ "$LRS" = 1 ] || echo "-lrx${LRS// /-}")"
  extra=""; for kv in ${o//,/ }; do val=${kv#*=}; extra="$extra --${kv%%=*} ${val//+/ }"; done
  { timeout "$left" python3 -m experiments sweep --protocols ${p//+/ } --scenes ${s//+/ } --variants ${v//,/ } --seeds "$SEEDS" \
      --n-demos "$n" --hidden "$w" --n-steps "$k" --batch-size "$b" --learning-rate "$r" --lr-scales $LRS --lr-schedule "$SCHEDULE" \
      --hold-steps "$h" --episodes "$EPISODES" --eval-batch "$EPISODES" \
      --demos-dir "$D" --out "$R/$tag" $extra \
      $([ -n "${RESUME:-}" ] && echo "--chunk-steps $RESUME --resume-dir /tmp/resume/$tag") > "$L/sweep_$tag.log" 2>&1
    [ $? -eq 124 ] && echo "cell $tag: stopped at the script's time limit ($left s left when it started)" | tee -a "$L/sweep_$tag.log"
  } &
done
wait
# SIDE=<episodes>: each manipulation cell's trained models and the hsmm plan on the same episodes
# (`python -m experiments side-by-side`, prediction SIDE_HOW), in the time left
if [ "${SIDE:-0}" -gt 0 ]; then
  for run in "$R"/*/sweep-*/runs/*; do
    case $(basename "$run") in reach_*) continue ;; esac
    left=$(left)
    [ "$LIMIT" -eq 0 ] || [ "$left" -gt 30 ] || { echo "side-by-side $run: no time left"; break; }
    name=$(basename "$(dirname "$(dirname "$(dirname "$run")")")")_$(basename "$run")  # <cell tag>_<sweep cell>
    timeout "$left" python3 -m experiments side-by-side --run "$run" --episodes "$SIDE" --batch "$SIDE" \
      --how "${SIDE_HOW:-mean}" --out "$run" > "$L/side_by_side_$name.log" 2>&1
    echo "side-by-side $name rc $?"; grep -E "success" "$L/side_by_side_$name.log" | tail -3
  done
fi
for d in "$R"/*/sweep-*; do
  [ -f "$d/results.json" ] || continue
  tag=$(basename "$(dirname "$d")")
  mkdir -p "/tmp/pack/$tag"
  cp "$d"/results.json "$d"/results.md "$d"/config.json "$d"/examples_*.npz "/tmp/pack/$tag/" 2>/dev/null
  for f in "$d"/runs/*/side_by_side_*; do [ -f "$f" ] && cp "$f" "/tmp/pack/$tag/$(basename "$(dirname "$f")")_$(basename "$f")"; done
done
mkdir -p /tmp/pack && cp -r "$L" /tmp/pack/
ls /tmp/pack/*/results.json > /dev/null 2>&1 && python3 -m experiments paper-table --runs /tmp/pack --out /tmp/pack/table \
  > "/tmp/pack/logs/paper_table.log" 2>&1
tar czf "$OUT/table.tar.gz" -C /tmp/pack .
rm -rf "$L"
grep -h "success" /tmp/pack/logs/sweep_*.log | grep -v "^ *stages" | tail -20
echo "script wall $(( $(date +%s) - start )) s"
