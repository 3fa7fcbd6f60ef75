#!/usr/bin/env bash
# Square D3P, seed 0, with the adaptor started at a mean stride of 3 (NFE about 4.3 stochastic, 4
# deterministic) rather than 1.9 (7.0 / 10): the BC base holds its success from K = 10 down to K = 2
# (86-90%), so RL starts where the base is already cheap and the adaptor learns where to add steps.
# ζ2 moves to 3 so stage 3 (fewer update epochs) is not entered at once. Everything else is
# square-d3p-s0's; its equal-data DPPO is square-dppo-s0 (same BC, seed and iterations). Resumes.
#   nohup scripts/pipelines/square_d3p_init3.sh > logs/square-d3p-init3-s0.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/../.."
out=checkpoints/square-d3p-init3-s0
# A finished run has a manifest and no resume state; d3p-train rl refuses to start over it.
[ -f "$out/manifest.json" ] && [ ! -f "$out/resume.json" ] ||
  .venv/bin/d3p-train rl --task square --mode d3p --checkpoint checkpoints/square-bc-dppo-size --out "$out" --seed 0 --iterations 60 \
    --set adaptor_clip=0.1 --set adaptor_lr=1e-3 --set adaptor_init_log_std=-0.5 --set adaptor_init_stride=3.0 --set beta=0.3 --set zeta2=3.0
.venv/bin/d3p-train evaluate --episodes 100 --workers 2 --checkpoint "$out" --out results/rl/square/d3p-init3-s0 --sampler d3p
