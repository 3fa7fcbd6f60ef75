#!/usr/bin/env bash
# Issue 35 item 5 on the controlled task: the adaptor warm-started from the action gap
# (--adaptor-warm-start-nfe, rl/warmstart.py) against the allocation recipe's constant start, at
# equal env steps (150 and 600 iterations), on training seeds 0 and 1, each measured on the 100
# held-out episodes from seed 400000 the gate table uses. The budget, 1.5, is the NFE the recipe's
# runs end at (1.54 and 1.50), so both spend the same. Every run resumes; finished ones are skipped.
#   nohup scripts/pipelines/warm_start_gate.sh > logs/warm-start-gate.log 2>&1 &
set -euo pipefail
cd "$(dirname "$0")/../.."
recipe=(--no-train-base --adaptor-credit chain --adaptor-env-lambda 0 --adaptor-init-stride 10
  --adaptor-init-log-std 0.7 --adaptor-lr 1e-3 --adaptor-clip 0.1 --beta 1.0 --zeta2 1.0)
heldout() {  # checkpoint, results folder
  [ -f "results/rl/gate/$2/allocation-heldout.json" ] ||
    .venv/bin/python scripts/probes/gate_oracle.py "checkpoints/$1" --sampler d3p --episodes 100 --seed 400000 \
      --out "results/rl/gate/$2/allocation-heldout.json"
}
for seed in 0 1; do
  for its in 150 600; do
    for variant in warm const; do
      [ "$variant$its" = const600 ] && continue  # gate-d3p-held-s0/-s1 are that run
      name=gate-d3p-held-$variant$its-s$seed
      extra=()
      [ "$variant" = warm ] && extra=(--adaptor-warm-start-nfe 1.5)
      # A finished run has a manifest and no resume state (removed below); a killed one resumes.
      [ -f "checkpoints/$name/manifest.json" ] && [ ! -f "checkpoints/$name/resume.json" ] ||
        .venv/bin/d3p-train rl --task gate --checkpoint checkpoints/gate-bc --out "checkpoints/$name" --seed "$seed" \
          --iterations "$its" "${recipe[@]}" "${extra[@]}"
      rm -f "checkpoints/$name"/resume.*
      heldout "$name" "${name#gate-}"
    done
  done
done
# The warm start alone, no RL: where the action-gap signal puts the steps, on the tuning seeds the
# budget was looked at on (100000+), then held out at the budget the runs use.
[ -f results/rl/gate/probes/warm-start-tuning.json ] ||
  .venv/bin/python scripts/probes/warm_start_gate.py --budget 1.3 --budget 1.5 --budget 1.6 --eval-seed 100000 \
    --out results/rl/gate/probes/warm-start-tuning.json
[ -f results/rl/gate/probes/warm-start-only.json ] ||
  .venv/bin/python scripts/probes/warm_start_gate.py --budget 1.5 --eval-seed 400000 --out results/rl/gate/probes/warm-start-only.json
