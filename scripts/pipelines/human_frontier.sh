#!/usr/bin/env bash
# The BC fixed-K frontier on human-style demonstrations (collect --style human), for one task, beside
# the scripted one: collect, BC (the same recipe as the task's scripted base), then 100 evaluation
# episodes at K = 10, 5, 4, 3, 2, 1 on seeds 100000-100099. Every step resumes where it stopped.
#   nohup scripts/pipelines/human_frontier.sh square > logs/human-square.log 2>&1 &
# IDLE=executed picks the second version (pauses and the late close happen in execution only, the
# labels keep the last command) and the tag human-v2: data/, checkpoints/ and results/ are named
# <task>-human-v2 and <task>-bc-human-v2. IDLE=recorded (the default) is the first version, tag human.
# TURN_FAULTS=1 (Square, with IDLE=executed) is the third version, tag human-v3: the second with the
# scripted recipe's wrong-way first turns put back (--turn-fault-rate 0.3, executed only).
set -euo pipefail
cd "$(dirname "$0")/../.."
task=${1:?usage: [IDLE=recorded|executed] [TURN_FAULTS=1] human_frontier.sh lift|can|square}
idle=${IDLE:-recorded}
case $idle in
  recorded) tag=human ;;
  executed) tag=human-v2 ;;
  *) echo "IDLE must be recorded or executed, not $idle" >&2; exit 2 ;;
esac
extra=()
if [ "${TURN_FAULTS:-0}" = 1 ]; then
  [ "$task" = square ] && [ "$idle" = executed ] || { echo "TURN_FAULTS=1 needs square and IDLE=executed" >&2; exit 2; }
  tag=human-v3
  extra=(--turn-fault-rate 0.3)
fi
data=data/$task-$tag.hdf5
ckpt=checkpoints/$task-bc-$tag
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
mkdir -p data
[ -f "$data" ] || .venv/bin/d3p-train collect --task "$task" --out "$data" --workers 2 --style human \
  --idle "$idle" "${collect[@]}" "${extra[@]}"
cp "${data%.hdf5}.stats.json" "results/collect/$task-$tag.json"
[ -f "$ckpt/manifest.json" ] && grep -q '"final": true' "$ckpt/manifest.json" ||
  .venv/bin/d3p-train bc --task "$task" --dataset "$data" --out "$ckpt" "${bc[@]}"
rm -f "$ckpt"/resume.*
.venv/bin/d3p-train evaluate --checkpoint "$ckpt" --out "results/bc/$task-$tag" --episodes 100 --workers 2 "${samplers[@]}"
