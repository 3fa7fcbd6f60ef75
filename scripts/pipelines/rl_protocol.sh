#!/usr/bin/env bash
# One seed of the equal-data comparison on one task, in the fixed results layout:
#   1. D3P from the task's BC checkpoint        -> checkpoints/TASK-d3p-[BASE-]sSEED
#   2. DPPO (fixed K = 10) from the same BC checkpoint, with the same seed, the same iterations and
#      so the same environment steps           -> checkpoints/TASK-dppo-[BASE-]sSEED
#   3. 100 episodes per cell on seeds 100000-100099 (the same initial states in every cell):
#      D3P with its adaptor                     -> results/rl/TASK/d3p-[BASE-]sSEED/episodes-d3p.jsonl
#      DPPO at K = 10, 5, 4, 3, 2 and ceil(D3P's mean NFE)
#                                               -> results/rl/TASK/dppo-[BASE-]sSEED/episodes-fixedK.jsonl
#      BC at the same K                         -> results/rl/TASK/protocol-bc[-BASE]/episodes-fixedK.jsonl
# BASE names the BC checkpoint when a task's base changed after runs on an earlier one had been
# committed: Square's protocol base is square-bc-t (91/100 at K = 10, tag "t"); its first runs,
# untagged, started from square-bc-dppo-size (86/100). BC=path and TAG=name (TAG= for none)
# override both, e.g. to finish the earlier base's cells:
#   BC=checkpoints/square-bc-dppo-size TAG= STAGE=eval scripts/pipelines/rl_protocol.sh square 0 60 ...
# Every step resumes: rerun the same line after an interruption (training continues from its last
# checkpoint, evaluation keeps the finished episodes). Extra arguments go to both training runs
# (e.g. --set beta=0.3); they are part of each run's config, so keep them the same when resuming.
#   nohup scripts/pipelines/rl_protocol.sh square 0 60 > logs/protocol-square-s0.log 2>&1 &
# STAGE=train or STAGE=eval runs only that half. D3P_ARGS="..." goes to the D3P run only (flags a
# DPPO run refuses, such as --adaptor-warm-start-nfe or --nfe-plateau-window 10).
# BC_FRONTIER=results/bc/... (an evaluation of the same BC checkpoint on the same seeds, such as its
# fixed-K frontier) lends the BC cells the episodes it already holds, so they are not run again.
set -euo pipefail
task=$1; seed=$2; iterations=$3; shift 3
cd "$(dirname "$0")/../.."
case $task in
  square) bc=checkpoints/square-bc-t tag=t ;;
  *) bc=checkpoints/$task-bc tag= ;;
esac
bc=${BC:-$bc}
tag=${TAG-$tag}
run=${tag:+$tag-}s$seed  # the run's name after the mode: s0, or t-s0 on a tagged base
d3p=checkpoints/$task-d3p-$run
dppo=checkpoints/$task-dppo-$run
bc_cells=results/rl/$task/protocol-bc${tag:+-$tag}
stage=${STAGE:-all}
episodes=${EPISODES:-100}
read -r -a d3p_only <<< "${D3P_ARGS:-}"

# A finished run keeps its manifest and loses its resume state (docs/design.md); d3p-train rl
# refuses to start over it, so a rerun passes it by. A killed run has both and resumes.
finished() { [ -f "$1/manifest.json" ] && [ ! -f "$1/resume.json" ]; }

if [ "$stage" != eval ]; then
  finished "$d3p" || .venv/bin/d3p-train rl --task "$task" --mode d3p --checkpoint "$bc" --out "$d3p" --seed "$seed" --iterations "$iterations" "$@" "${d3p_only[@]}"
  # DPPO gets the iterations (and so the env steps) the D3P run took: fewer than asked where
  # D3P_ARGS="--nfe-plateau-window 10" stopped it once its rollout NFE had stopped moving.
  d3p_iterations=$(.venv/bin/python -c 'import json, sys; print(json.load(open(sys.argv[1]))["provenance"]["iterations"])' "$d3p/manifest.json")
  finished "$dppo" || .venv/bin/d3p-train rl --task "$task" --mode dppo --checkpoint "$bc" --out "$dppo" --seed "$seed" --iterations "$d3p_iterations" "$@"
fi
[ "$stage" = train ] && exit 0

ev() { .venv/bin/d3p-train evaluate --episodes "$episodes" --workers 2 "$@"; }
ev --checkpoint "$d3p" --out "results/rl/$task/d3p-$run" --sampler d3p
nfe_k=$(.venv/bin/python - "results/rl/$task/d3p-$run/summary.json" <<'EOF'
import json, math, sys
s = json.load(open(sys.argv[1]))
print(max(1, min(10, math.ceil(s["samplers"]["d3p"]["nfe_mean"]))))
EOF
)
samplers=()
for k in 10 5 4 3 2 "$nfe_k"; do
  case " ${samplers[*]} " in *" --sampler fixed:$k "*) ;; *) samplers+=(--sampler "fixed:$k") ;; esac
done
ev --checkpoint "$dppo" --out "results/rl/$task/dppo-$run" "${samplers[@]}"
ev --checkpoint "$bc" --out "$bc_cells" ${BC_FRONTIER:+--episodes-from "$BC_FRONTIER"} "${samplers[@]}"
