#!/bin/bash
# thread vs loop in-process engine, alternating rounds, one-client latency
mkdir -p /tmp/ab
cd "$(dirname "$0")/../../../.."  # the repository root; run at commit 3fd2222, which has LoopEngine
for r in 1 2 3; do
  for v in thread loop; do
    if [ $v = loop ]; then export D3P_LOOP_ENGINE=1; else unset D3P_LOOP_ENGINE; fi
    .venv/bin/python benchmarks/serving.py --only latency --engine inprocess --repeats 5 --out /tmp/ab/$v-r$r > /tmp/ab/$v-r$r.log 2>&1
  done
done
# outputs: /tmp/ab/VARIANT-rN/latency.json and .log (copied here as VARIANT-rN.json / .log)
