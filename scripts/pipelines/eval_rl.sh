#!/usr/bin/env bash
# Evaluate a task's RL results against the fixed-step baselines, 100 episodes per cell on seeds
# 100000-100099 (the same initial states for every cell), resumable (rerun: finished episodes are kept):
#   the D3P checkpoint with its adaptor (sampler d3p),
#   the DPPO-fine-tuned checkpoint at K = 10, 5, 4, 3 (checkpoints/TASK-dppo, a separate DPPO run;
#   without one, the D3P run's own stage-1 policy checkpoints/TASK-d3p/stage1),
#   the BC checkpoint at the same K, into results/rl/TASK/bc (the episodes of the earlier BC
#   evaluation on the same seeds are copied in first, so only the missing ones run).
#   nohup scripts/pipelines/eval_rl.sh lift > logs/eval-rl-lift.log 2>&1 &
set -euo pipefail
task=$1; episodes=${2:-100}; workers=${3:-2}
cd "$(dirname "$0")/../.."
bc=checkpoints/$task-bc
[ "$task" = square ] && bc=checkpoints/square-bc-canonical
bc_out=results/bc/$task
[ "$task" = square ] && bc_out=results/bc/square-canonical
dppo=checkpoints/$task-dppo
[ -d "$dppo" ] || dppo=checkpoints/$task-d3p/stage1
ev() { .venv/bin/d3p-train evaluate --episodes "$episodes" --workers "$workers" "$@"; }
ev --checkpoint "checkpoints/$task-d3p" --out "results/rl/$task/d3p" --sampler d3p
ev --checkpoint "$dppo" --out "results/rl/$task/dppo" \
   --sampler fixed:10 --sampler fixed:5 --sampler fixed:4 --sampler fixed:3
mkdir -p "results/rl/$task/bc"
for k in 10 5 4 3; do
  if [ -f "$bc_out/episodes-fixed$k.jsonl" ]; then cp -n "$bc_out/episodes-fixed$k.jsonl" "results/rl/$task/bc/"; fi
done
ev --checkpoint "$bc" --out "results/rl/$task/bc" --sampler fixed:10 --sampler fixed:5 --sampler fixed:4 --sampler fixed:3
