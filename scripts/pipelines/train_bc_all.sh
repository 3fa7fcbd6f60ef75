#!/usr/bin/env bash
# Behaviour cloning for one task, in the background, resumable: rerun the same line after an
# interruption and it continues from the last checkpoint in checkpoints/<task>-bc/.
#   nohup scripts/pipelines/train_bc_all.sh lift 50000 > logs/bc-lift.log 2>&1 &
set -euo pipefail
task=$1; iters=$2
cd "$(dirname "$0")/../.."
start=$(date +%s)
.venv/bin/d3p-train bc --task "$task" --dataset "data/$task.hdf5" --out "checkpoints/$task-bc" --iterations "$iters"
echo "bc $task finished in $(( $(date +%s) - start )) s (this invocation)"
