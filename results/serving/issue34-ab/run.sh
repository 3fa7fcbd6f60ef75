#!/usr/bin/env bash
# Issue 34's A/B: the server before the redesign (41740c9) and after it (NEW, default HEAD), each
# from its own worktree, alternately, ROUNDS times, on an otherwise idle machine. Each side runs
# its own benchmarks (the old tree's serving.py measures the process layout only).
#   results/serving/issue34-ab/run.sh [ROUNDS] [NEW] [FIRST]     (rounds FIRST..ROUNDS, default 1..2)
set -euo pipefail
cd "$(dirname "$0")/../../.."
root=$(pwd)
out=$root/results/serving/issue34-ab
py=$root/.venv/bin/python
rounds=${1:-2}
new_rev=${2:-HEAD}
first=${3:-1}
declare -A tree=([old]=/tmp/d3p-ab-old [new]=/tmp/d3p-ab-new)
[ -d "${tree[old]}" ] || git worktree add -q --detach "${tree[old]}" 41740c9
[ -d "${tree[new]}" ] || git worktree add -q --detach "${tree[new]}" "$new_rev"
for r in $(seq "$first" "$rounds"); do
  for side in old new; do
    t=${tree[$side]}
    # the side's own packages ahead of the editable installs in .venv
    export PYTHONPATH="$t/proto:$t/policy:$t/sim:$t/client:$t/server:$t/training:$t/loadtest:$t/benchmarks"
    echo "[ab] round $r $side ($(git -C "$t" rev-parse --short HEAD)) $(date -u +%H:%M:%S)"
    (cd "$t" && "$py" benchmarks/grpc_load.py --runs 3 --out "$out/grpc_load-$side-r$r.json") > "$out/grpc_load-$side-r$r.log" 2>&1
    (cd "$t" && "$py" benchmarks/serving.py --only latency --repeats 5 --out "$out/latency-$side-r$r") > "$out/latency-$side-r$r.log" 2>&1
  done
done
echo "[ab] done $(date -u +%H:%M:%S)"
