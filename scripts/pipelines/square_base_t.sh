#!/usr/bin/env bash
# Square base candidate: demonstrations whose grasp choice follows the wrist (--grasp-yaw current)
# with executed-only gripper and wrist-turn faults, a DPPO-size BC on them, 100 evaluation episodes
# at K = 10 on seeds 100000-100099, and the per-yaw breakdown of its failures. Each step resumes.
#   nohup scripts/pipelines/square_base_t.sh > logs/square-base-t.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/../.."
data=data/square500t.hdf5
ckpt=checkpoints/square-bc-t
[ -f "$data" ] || .venv/bin/d3p-train collect --task square --num-demos 500 --out "$data" --workers 2 --seed 1000 \
  --fault-rate 0.3 --turn-fault-rate 0.3 --grasp-yaw current
.venv/bin/d3p-train bc --task square --dataset "$data" --out "$ckpt" --iterations 60000 --hidden-dim 1024 --threads 2
.venv/bin/d3p-train evaluate --checkpoint "$ckpt" --out results/bc/square-t --episodes 100 --workers 2 --sampler fixed:10
.venv/bin/python scripts/probes/square_yaw_breakdown.py results/bc/square-t/episodes-fixed10.jsonl --grasp-yaw current
