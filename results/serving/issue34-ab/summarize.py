"""Medians over the A/B rounds of results/serving/issue34-ab/run.sh: throughput (share of each
run's ceiling, req/s) and one-client p50 latency, before (41740c9) and after, side by side.

    .venv/bin/python results/serving/issue34-ab/summarize.py > results/serving/issue34-ab/summary.md
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

HERE = Path(__file__).resolve().parent


def rounds(pattern: str) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(HERE.glob(pattern))]


def main() -> None:
    print("# Issue 34 A/B: before (41740c9) and after, alternately\n")
    print("## Throughput (`benchmarks/grpc_load.py --runs 3`, h2load, 64 connections): median over rounds of each round's median\n")
    print("| mode | before: share of ceiling | after | before: req/s | after | rounds |")
    print("|---|---|---|---|---|---|")
    old, new = rounds("grpc_load-old-r*.json"), rounds("grpc_load-new-r*.json")
    for mode in [r["mode"] for r in old[0]["rows"]]:

        def pick(docs: list[dict], key: str, mode: str = mode) -> list[float]:
            return [next(r[key] for r in d["rows"] if r["mode"] == mode) for d in docs]

        so, sn, ro, rn = pick(old, "share_of_ceiling"), pick(new, "share_of_ceiling"), pick(old, "rps_median"), pick(new, "rps_median")
        print(
            f"| {mode} | {statistics.median(so):.0%} ({', '.join(f'{x:.0%}' for x in so)}) | {statistics.median(sn):.0%} "
            f"({', '.join(f'{x:.0%}' for x in sn)}) | {statistics.median(ro):,.0f} | {statistics.median(rn):,.0f} | {len(so)}, {len(sn)} |"
        )
    print("\nCPU per answered request, read from /proc (ms; median over rounds): steadier than a rate on a machine whose speed drifts\n")
    print("| mode | before: frontend | after | before: engine | after |")
    print("|---|---|---|---|---|")
    for mode in [r["mode"] for r in old[0]["rows"]]:

        def cpu(docs: list[dict], key: str, mode: str = mode) -> float:
            return statistics.median(next(r[key] for r in d["rows"] if r["mode"] == mode) for d in docs)

        f, e = "frontend_cpu_ms_per_request", "engine_cpu_ms_per_request"
        print(f"| {mode} | {cpu(old, f):.3f} | {cpu(new, f):.3f} | {cpu(old, e):.3f} | {cpu(new, e):.3f} |")
    print("\n## One client (`benchmarks/serving.py --only latency --repeats 5`): p50 in ms, median over rounds\n")
    print(
        "| request | before | after, engine process | after, in-process engine | after: in-process sample | after: hot / delayed gRPC echo |"
    )
    print("|---|---|---|---|---|---|")
    lo, ln = rounds("latency-old-r*/latency.json"), rounds("latency-new-r*/latency.json")
    for transport, mode in (("grpc", "fixed-10"), ("grpc", "d3p"), ("http", "fixed-10"), ("http", "d3p")):

        def p50(docs: list[dict], engine: str | None, transport: str = transport, mode: str = mode) -> list[float]:
            return [next(r["latency_ms_p50"] for r in d["rows"] if r["transport"] == transport and r["mode"] == mode
                         and r.get("engine", "process") == (engine or "process")) for d in docs]  # fmt: skip

        b, p, i = p50(lo, None), p50(ln, "process"), p50(ln, "inprocess")
        sample = statistics.median(d["in_process_sample_ms_p50"][mode] for d in ln)
        echo = statistics.median(d["echo_rtt_ms_p50"][transport] for d in ln)
        delayed = statistics.median(d["grpc_delayed_echo_ms_p50"] - d["grpc_echo_delay_ms"] for d in ln)
        fmt = lambda v: f"{statistics.median(v):.2f} ({', '.join(f'{x:.2f}' for x in v)})"  # noqa: E731
        echoes = f"{echo:.2f} / +{delayed:.2f}" if transport == "grpc" else f"{echo:.2f}"
        print(f"| {transport} {mode} | {fmt(b)} | {fmt(p)} | {fmt(i)} | {sample:.2f} | {echoes} |")
    print(
        "\nEach round's batch-1 step floor (ms; the machine's speed): before "
        + ", ".join(f"{d['step_floor_ms']:.3f}" for d in lo)
        + "; after "
        + ", ".join(f"{d['step_floor_ms']:.3f}" for d in ln)
    )
    print("\n## The in-process engine's one-client overhead over the in-process sample (gRPC), per round\n")
    print("| round | mode | overhead, in-process engine | overhead, engine process | hot echo | delayed echo beyond its delay |")
    print("|---|---|---|---|---|---|")
    for n, d in enumerate(ln, 1):
        for mode in ("fixed-10", "d3p"):
            by = {r["engine"]: r for r in d["rows"] if r["transport"] == "grpc" and r["mode"] == mode}
            print(
                f"| {n} | {mode} | {by['inprocess']['overhead_over_sample_ms_p50']:.2f} | {by['process']['overhead_over_sample_ms_p50']:.2f} | "
                f"{d['echo_rtt_ms_p50']['grpc']:.2f} | {d['grpc_delayed_echo_ms_p50'] - d['grpc_echo_delay_ms']:.2f} |"
            )


if __name__ == "__main__":
    main()
