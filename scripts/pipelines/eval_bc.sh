#!/usr/bin/env bash
# Evaluate a task's BC checkpoint at K = 10, 5, 3, 2, 1 (50 episodes each, same seeds), in the
# background, resumable: rerun the same line and finished episodes are kept.
#   nohup scripts/pipelines/eval_bc.sh lift > logs/eval-lift.log 2>&1 &
set -euo pipefail
task=$1; episodes=${2:-50}; workers=${3:-2}
cd "$(dirname "$0")/../.."
.venv/bin/d3p-train evaluate --checkpoint "checkpoints/$task-bc" --out "results/bc/$task" \
  --episodes "$episodes" --workers "$workers" \
  --sampler fixed:10 --sampler fixed:5 --sampler fixed:3 --sampler fixed:2 --sampler fixed:1
