#!/usr/bin/env bash
# The scale studies on one GPU, as run on the lent machine: the HSMM forward formulations
# (`experiments.studies.hsmm_forward_variants`), the HSMM kernels' GPU suite
# (`experiments.bench_hsmm --suite gpu`), then the physics budget of the contact scenes
# (`experiments.studies.physics_budget --speed true`) for the candidates in CANDIDATES, and the
# armdn training program's time against the models it trains (`experiments.studies.program_batching`,
# STUDIES=programs), and the fidelity of CANDIDATES under the platform's float32 matmuls (TF32 on
# these GPUs) and under full float32 (`JAX_DEFAULT_MATMUL_PRECISION=highest`), each candidate
# under both before the next, into $OUT/default and $OUT/highest (STUDIES=precision), until
# LIMIT seconds have passed; and the hsmm plan's stacking side grasps
# (`experiments.studies.hsmm_side_grasp_backends`, STUDIES=sidegrasp, SIDE_EPISODES episodes,
# default 500) with the skills it learns here (written to $OUT/side_grasp_skills_gpu.npz) and,
# with SKILLS=<file>.npz, with skills learned on another machine. Each study writes its JSON after every case, so a run stopped at the
# limit keeps what it finished; the JSONs and logs go to $OUT (default /tmp/out).
#
#   CANDIDATES="reference|solver limits" SCENES="pick_place" bash experiments/studies/scale_gpu.sh
#
# CANDIDATES are `physics_budget.CANDIDATES` names separated by |; STUDIES (default
# "hsmm bench physics") picks the studies; EPISODES (1000) and HSMM_EPISODES (1000) the fidelity runs;
# PHYSICS_ARGS more flags of the physics study, e.g. "--speed-only true --speed-batches 8192";
# HSMM_VARIANTS the forward formulations to time (default: all of the study's); HSMM_OPTIONS the
# XLA compiler option sets to time each under (`hsmm_forward_variants.OPTION_SETS`, default "default").
set -u
OUT=${OUT:-/tmp/out}
LIMIT=${LIMIT:-570}
STUDIES=${STUDIES:-hsmm bench physics}
SCENES=${SCENES:-pick_place stack}
CANDIDATES=${CANDIDATES:-reference|solver limits}
EPISODES=${EPISODES:-1000}
HSMM_EPISODES=${HSMM_EPISODES:-1000}
PHYSICS_ARGS=${PHYSICS_ARGS:-}
start=$(date +%s)
. experiments/gpu_env.sh || exit 1
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/device.txt" 2>&1
left() { echo $(( LIMIT - ($(date +%s) - start) )); }
for s in $STUDIES; do
  case $s in
    hsmm) timeout "$(left)" python3 -m experiments.studies.hsmm_forward_variants ${HSMM_VARIANTS:+--variants $HSMM_VARIANTS} \
        ${HSMM_OPTIONS:+--options $HSMM_OPTIONS} \
        --out "$OUT" 2>&1 | tee "$OUT/hsmm_forward_variants.log" ;;
    bench) timeout "$(left)" python3 -m experiments.bench_hsmm --suite gpu --out "$OUT" > "$OUT/bench_hsmm.log" 2>&1
      echo "bench_hsmm rc $?"; grep -E "^\| (forward|viterbi|posterior)" "$OUT/bench_hsmm.log" | cut -c1-160 ;;
    physics)
      IFS='|' read -r -a cands <<< "$CANDIDATES"
      timeout "$(left)" python3 -m experiments.studies.physics_budget --scenes $SCENES --candidates "${cands[@]}" \
        --episodes "$EPISODES" --batch "$EPISODES" --hsmm-episodes "$HSMM_EPISODES" --hsmm-batch "$EPISODES" --speed true $PHYSICS_ARGS --out "$OUT" \
        > "$OUT/physics_budget.log" 2>&1
      echo "physics_budget rc $?"; grep -v "^ *$" "$OUT/physics_budget.log" | tail -8 ;;
    precision)
      IFS='|' read -r -a cands <<< "$CANDIDATES"
      for c in "${cands[@]}"; do for p in default highest; do
        [ "$(left)" -gt 1 ] || { echo "physics_budget, $c, $p: no time left"; break 2; }
        mkdir -p "$OUT/$p"
        ( [ "$p" = highest ] && export JAX_DEFAULT_MATMUL_PRECISION=highest
          timeout "$(left)" python3 -m experiments.studies.physics_budget --scenes $SCENES --candidates "$c" \
            --episodes "$EPISODES" --batch "$EPISODES" --hsmm-episodes 0 --speed false $PHYSICS_ARGS --out "$OUT/$p" \
            >> "$OUT/$p/physics_budget.log" 2>&1 )
        echo "physics_budget, $c, $p matmul precision: rc $?"; grep -v "^ *$" "$OUT/$p/physics_budget.log" | tail -4
      done; done ;;
    sidegrasp)
      n=${SIDE_EPISODES:-500}
      timeout "$(left)" python3 -m experiments.studies.hsmm_side_grasp_backends --backends jax --episodes "$n" --batch "$n" \
        --save-skills "$OUT/side_grasp_skills_gpu.npz" --out "$OUT/side_grasp_own" > "$OUT/side_grasp_own.log" 2>&1
      echo "side grasps, the skills learned here: rc $?"; tail -2 "$OUT/side_grasp_own.log"
      if [ -n "${SKILLS:-}" ] && [ "$(left)" -gt 1 ]; then
        timeout "$(left)" python3 -m experiments.studies.hsmm_side_grasp_backends --backends jax --episodes "$n" --batch "$n" \
          --skills "$SKILLS" --out "$OUT/side_grasp_given" > "$OUT/side_grasp_given.log" 2>&1
        echo "side grasps, the skills of $SKILLS: rc $?"; tail -2 "$OUT/side_grasp_given.log"
      fi ;;
    programs) timeout "$(left)" python3 -m experiments.studies.program_batching --hidden ${PROGRAM_HIDDEN:-256} \
        --out "$OUT" 2>&1 | tee "$OUT/program_batching.log" ;;
    *) echo "unknown study $s" ;;
  esac
done
echo "script wall $(( $(date +%s) - start )) s"
