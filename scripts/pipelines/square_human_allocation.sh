#!/usr/bin/env bash
# Issue 35 item 4 for one Square human-v3 D3P seed: where its denoising steps go.
#   1. the criticality study on square's Monte-Carlo episodes (the same expert, paired)
#                                         -> results/criticality/square-human-v3-sSEED
#   2. six traced episodes (seeds 100000-100005)  -> results/rl/square/d3p-human-v3-sSEED/trace/S
#   3. the adaptor's stride over 4,000 demonstration states (tuning seed 110000)
#                                         -> results/rl/square/d3p-human-v3-sSEED/adaptor-spread.json
# Every step is skipped once its output exists.
#   scripts/pipelines/square_human_allocation.sh 1
set -euo pipefail
cd "$(dirname "$0")/../.."
seed=${1:?usage: square_human_allocation.sh SEED}
run=checkpoints/square-d3p-human-v3-s$seed
out=results/rl/square/d3p-human-v3-s$seed
crit=results/criticality/square-human-v3-s$seed
[ -f "$crit/summary.json" ] || .venv/bin/d3p-train criticality --expert checkpoints/square-dppo-t-s1 --d3p "$run" \
  --out "$crit" --episodes-from results/criticality/square --episodes 1000 --paired
# The D_phi fit on the same episodes is square/'s, byte for byte: keep one copy.
if [ -f "$crit/predictor.safetensors" ] && cmp -s "$crit/predictor.safetensors" results/criticality/square/predictor.safetensors; then
  rm "$crit/predictor.safetensors"
fi
for s in 100000 100001 100002 100003 100004 100005; do
  [ -f "$out/trace/$s/trace.json" ] || .venv/bin/d3p-train trace --checkpoint "$run" --seed "$s" --out "$out/trace/$s"
done
[ -f "$out/adaptor-spread.json" ] || .venv/bin/python scripts/probes/adaptor_spread.py "$run" data/square-human-v3.hdf5 \
  --states 4000 --seed 110000 --out "$out/adaptor-spread.json"
