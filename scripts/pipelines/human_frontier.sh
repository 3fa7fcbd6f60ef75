#!/usr/bin/env bash
# The BC fixed-K frontier on human-style demonstrations (collect --style human), for one task, beside
# the scripted one: collect, BC (the same recipe as the task's scripted base), then 100 evaluation
# episodes at K = 10, 5, 4, 3, 2, 1 on seeds 100000-100099. Every step resumes where it stopped.
#   nohup scripts/pipelines/human_frontier.sh square > logs/human-square.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/../.."
task=${1:?usage: human_frontier.sh lift|can|square}
data=data/$task-human.hdf5
ckpt=checkpoints/$task-bc-human
samplers=(--sampler fixed:10 --sampler fixed:5 --sampler fixed:4 --sampler fixed:3 --sampler fixed:2 --sampler fixed:1)
case $task in
  square)  # as square-bc-t: 500 demos with gripper faults, grasps chosen from the wrist's yaw, 1024 wide
    collect=(--num-demos 500 --seed 1000 --fault-rate 0.3 --grasp-yaw current)
    bc=(--iterations 60000 --hidden-dim 1024 --threads 2) ;;
  lift|can)  # as lift-bc and can-bc: 100 demos, 512 wide
    collect=(--num-demos 100 --seed 0)
    bc=(--iterations 50000 --threads 2) ;;
  *) echo "unknown task $task" >&2; exit 2 ;;
esac
[ -f "$data" ] || .venv/bin/d3p-train collect --task "$task" --out "$data" --workers 2 --style human "${collect[@]}"
cp "${data%.hdf5}.stats.json" "results/collect/$task-human.json"
[ -f "$ckpt/manifest.json" ] && grep -q '"final": true' "$ckpt/manifest.json" ||
  .venv/bin/d3p-train bc --task "$task" --dataset "$data" --out "$ckpt" "${bc[@]}"
.venv/bin/d3p-train evaluate --checkpoint "$ckpt" --out "results/bc/$task-human" --episodes 100 --workers 2 "${samplers[@]}"
