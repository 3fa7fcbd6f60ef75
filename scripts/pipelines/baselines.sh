#!/usr/bin/env bash
# The paper's other baselines for one protocol seed, both derived from that seed's DPPO policy (as the
# paper derives them), in the results layout of scripts/pipelines/rl_protocol.sh:
#   1. the demonstrations the task's BC base learned from, regenerated (collection is seeded) when
#      data/ lacks them: the CP student distils on the same data
#   2. CP: d3p-train distill --teacher checkpoints/TASK-dppo-RUN -> checkpoints/TASK-cp-RUN
#   3. 100 episodes per cell on seeds 100000-100099, the protocol's:
#      CP with 1, 3 and 5 jumps              -> results/rl/TASK/cp-RUN/episodes-cpK.jsonl
#      Falcon on the DPPO policy, EPS swept  -> results/rl/TASK/falcon-RUN/episodes-falconEPS.jsonl
# RUN is sSEED, or TAG-sSEED on a tagged base (Square: t-sSEED). Every step resumes: rerun the same line.
#   nohup scripts/pipelines/baselines.sh lift 0 > logs/baselines-lift-s0.log 2>&1 &
# STAGE=cp or STAGE=falcon runs only that baseline; ITERATIONS (default 3000) is the distillation's
# length, FALCON_EPS (default "0.005 0.01 0.02 0.05 0.1") the thresholds, EPISODES (default 100).
set -euo pipefail
task=$1; seed=$2; shift 2
cd "$(dirname "$0")/../.."
case $task in
  lift) data=data/lift.hdf5 collect=(--task lift --num-demos 100) tag= ;;
  can) data=data/can.hdf5 collect=(--task can --num-demos 100) tag= ;;
  square) data=data/square500t.hdf5 tag=t
    collect=(--task square --num-demos 500 --seed 1000 --fault-rate 0.3 --turn-fault-rate 0.3 --grasp-yaw current) ;;
  *) echo "task must be lift, can or square, got $task" >&2; exit 2 ;;
esac
tag=${TAG-$tag}
run=${tag:+$tag-}s$seed
dppo=checkpoints/$task-dppo-$run
cp=checkpoints/$task-cp-$run
stage=${STAGE:-all}
episodes=${EPISODES:-100}
[ -f "$dppo/manifest.json" ] || { echo "no DPPO policy $dppo: run scripts/pipelines/rl_protocol.sh $task $seed first" >&2; exit 2; }
ev() { .venv/bin/d3p-train evaluate --episodes "$episodes" --workers 2 "$@"; }

if [ "$stage" != falcon ]; then
  [ -f "$data" ] || .venv/bin/d3p-train collect "${collect[@]}" --out "$data" --workers 2
  .venv/bin/d3p-train distill --teacher "$dppo" --dataset "$data" --out "$cp" --iterations "${ITERATIONS:-3000}" "$@"
  ev --checkpoint "$cp" --out "results/rl/$task/cp-$run" --sampler cp:1 --sampler cp:3 --sampler cp:5
fi
if [ "$stage" != cp ]; then
  samplers=()
  for eps in ${FALCON_EPS:-0.005 0.01 0.02 0.05 0.1}; do samplers+=(--sampler "falcon:$eps"); done
  ev --checkpoint "$dppo" --out "results/rl/$task/falcon-$run" "${samplers[@]}"
fi
