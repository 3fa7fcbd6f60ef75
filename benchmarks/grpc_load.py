"""Throughput under a compiled load generator (h2load), against the batched compute ceiling.

    .venv/bin/python benchmarks/grpc_load.py --runs 3 --out results/serving/grpc_load.json

h2load (Debian package nghttp2-client) replays one pre-encoded gRPC unary frame (a zero byte, a
4-byte big-endian length, the serialized ``ActRequest``) over h2c with ``--connections`` closed-loop
connections of one stream each, so the load generator costs the server's cores little. h2load
counts HTTP 200 for gRPC errors too, so answered requests are read from the server's own
``d3p_requests_total{status="ok"}``.

Fixed-10 (``lift-bc``) and d3p (``lift``) are measured in the same run, on ``d3p.v1``'s Act and on
the Open Inference Protocol's ModelInfer (``kserve-…`` rows: the same observation as raw FP32
inputs, the options as request parameters), next to the ceiling: a
fixed-10 chain at batch 64 timed in-process (64 / its time = the most a server could answer), and
the transport's floor: a grpc.aio echo of the same frame on the same event loop (uvloop). For each
point the CPU seconds of the frontend and the engine process per answered request are read from
/proc. Rows report medians over ``--runs``; run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import torch

from d3p.kserve.v2 import inference_pb2 as kpb
from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb
from d3p_loadtest.run import DEFAULT_OBS, load_observations
from d3p_policy import load_checkpoint
from d3p_policy.sampling import denoise_once

ROOT = Path(__file__).resolve().parent.parent
KEYS = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def ceiling_rps(batch: int = 64, repeats: int = 5) -> float:
    """Requests per second of fixed-10 chains at ``batch`` rows, in-process, one thread."""
    torch.set_num_threads(1)
    policy = load_checkpoint(ROOT / "checkpoints" / "lift-bc")
    sched, spec = policy.schedule, policy.spec
    tables = (sched.level_timesteps(), sched.level_alpha_bars())
    o, x = torch.randn(batch, spec.obs_dim), torch.randn(batch, spec.horizon_steps, spec.action_dim)
    times = []
    with torch.inference_mode():
        for r in range(repeats + 1):
            t0 = time.perf_counter()
            for lv in range(10, 0, -1):
                level = torch.full((batch,), lv)
                x = denoise_once(policy.model, tables, o, x, level, level - 1)
            if r:  # the first is a warm-up
                times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


ACT = "/d3p.v1.PolicyService/Act"
MODEL_INFER = "/inference.GRPCInferenceService/ModelInfer"


def frame(policy: str, mode: str, steps: int, protocol: str = "d3p.v1") -> bytes:
    """One gRPC unary frame: a zero byte, a 4-byte big-endian length, the serialized request."""
    obs = load_observations(DEFAULT_OBS)[100]
    if protocol == "kserve":
        params = {"mode": kpb.InferParameter(string_param=mode)}
        if steps:
            params["steps"] = kpb.InferParameter(int64_param=steps)
        req = kpb.ModelInferRequest(
            model_name=policy,
            inputs=[kpb.ModelInferRequest.InferInputTensor(name=k, datatype="FP32", shape=list(obs[k].shape)) for k in KEYS],
            raw_input_contents=[np.ascontiguousarray(obs[k], dtype="<f4").tobytes() for k in KEYS],
            parameters=params,
        )
    else:
        req = pb.ActRequest(
            observation=[codec.encode(k, obs[k]) for k in KEYS], options=pb.ActOptions(policy=policy, mode=codec.MODES[mode], steps=steps)
        )
    body = req.SerializeToString()
    return b"\0" + struct.pack(">I", len(body)) + body


def ok_count(http: str) -> float:
    text = httpx.get(http + "/metrics", timeout=10).text
    return sum(
        float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith("d3p_requests_total") and 'status="ok"' in line
    )


def run_h2load(grpc_port: int, http: str, data: Path, connections: int, duration: float, method: str = ACT) -> dict:
    before = ok_count(http)
    with tempfile.NamedTemporaryFile(suffix=".tsv") as log:
        out = subprocess.run(
            ["h2load", "-c", str(connections), "-m", "1", "-D", str(int(duration)), "-d", str(data), "-H", "content-type: application/grpc",
             "-H", "te: trailers", f"--log-file={log.name}", f"http://127.0.0.1:{grpc_port}{method}"],
            capture_output=True, text=True, timeout=duration + 60,
        ).stdout  # fmt: skip
        # One row per request: start (µs since the epoch), HTTP status, µs until the end of the response.
        lat_ms = np.array([int(line.split("\t")[2]) / 1000 for line in Path(log.name).read_text().splitlines() if line.strip()])
    ok = ok_count(http) - before
    lat = next((line.split() for line in out.splitlines() if line.strip().startswith("time for request:")), [])
    # h2load's "time for request" row: min max mean sd (+/- sd).
    return {
        "ok": ok,
        "rps": ok / duration,
        "latency_mean_ms": _ms(lat[5]) if len(lat) > 5 else None,
        "latency_max_ms": _ms(lat[4]) if len(lat) > 4 else None,
        "latency_p50_ms": float(np.percentile(lat_ms, 50)) if lat_ms.size else None,
        "latency_p99_ms": float(np.percentile(lat_ms, 99)) if lat_ms.size else None,
    }


def _ms(text: str) -> float:
    return float(text[:-2]) if text.endswith("ms") else float(text[:-2]) / 1000 if text.endswith("us") else float(text[:-1]) * 1000


ECHO = """
import asyncio, sys, grpc, uvloop
async def act(request, context):
    return request
async def main():
    server = grpc.aio.server()
    handler = grpc.method_handlers_generic_handler("d3p.v1.PolicyService", {"Act": grpc.unary_unary_rpc_method_handler(act)})
    server.add_generic_rpc_handlers((handler,))
    server.add_insecure_port("127.0.0.1:" + sys.argv[1])
    await server.start()
    print("ready", flush=True)
    await server.wait_for_termination()
uvloop.run(main())
"""


def echo_rps(port: int, data: Path, connections: int, duration: float) -> float:
    """The transport's own floor: a grpc.aio server that returns each raw request as its answer."""
    proc = subprocess.Popen([sys.executable, "-c", ECHO, str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and "ready" in proc.stdout.readline()
        out = subprocess.run(
            ["h2load", "-c", str(connections), "-m", "1", "-D", str(int(duration)), "-d", str(data), "-H", "content-type: application/grpc",
             "-H", "te: trailers", f"http://127.0.0.1:{port}/d3p.v1.PolicyService/Act"],
            capture_output=True, text=True, timeout=duration + 60,
        ).stdout  # fmt: skip
        done = next(line for line in out.splitlines() if line.startswith("requests:"))
        return int(done.split()[7]) / duration  # "requests: N total, N started, N done, N succeeded, ..."
    finally:
        proc.kill()
        proc.wait()


def serve(args: list[str], grpc_port: int, http_port: int) -> tuple[subprocess.Popen, int, list[int]]:
    """Start d3p-server; returns (the process, its engine process's pid, its frontend processes' pids)."""
    cmd = [sys.executable, "-m", "d3p_server.cli", "--host", "127.0.0.1", "--grpc-port", str(grpc_port), "--http-port", str(http_port),
           "--max-inflight", "1024", "--log-level", "warning", *args]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if "ready" not in line:
        raise RuntimeError(f"server did not start: {line!r}")
    parts = line.split()  # d3p-server ready: grpc :P  http :Q  [frontends N (pids A B)  ]engine pid E
    if parts[6] == "frontends":  # a supervisor over N frontend processes
        return proc, int(parts[-1]), [int(p.rstrip(")")) for p in parts[9 : 9 + int(parts[7])]]
    return proc, int(parts[-1]), [proc.pid]


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=8.0, help="seconds of load per point")
    ap.add_argument("--connections", type=int, default=64)
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    ap.add_argument("--server-arg", action="append", default=[], help="extra d3p-server flag, e.g. --server-arg=--slo-p99-ms=50")
    args = ap.parse_args()
    if shutil.which("h2load") is None:
        raise SystemExit("grpc_load: h2load not found; install Debian's nghttp2-client")
    tmp = Path(tempfile.mkdtemp())
    frames = {
        "fixed-10": ("lift-bc", "fixed", 10, "d3p.v1"),
        "d3p": ("lift", "d3p", 0, "d3p.v1"),
        "kserve-fixed-10": ("lift-bc", "fixed", 10, "kserve"),
        "kserve-d3p": ("lift", "d3p", 0, "kserve"),
    }
    methods = {name: MODEL_INFER if spec[3] == "kserve" else ACT for name, spec in frames.items()}
    for name, spec in frames.items():
        (tmp / f"{name}.bin").write_bytes(frame(*spec))
    samples: dict[str, list[dict]] = {}
    ceilings, echoes = [], []
    for run in range(args.runs):
        ceilings.append(ceiling_rps())
        echoes.append(echo_rps(50096, tmp / "fixed-10.bin", args.connections, args.duration))
        print(f"run {run + 1}: ceiling {ceilings[-1]:7.0f} req/s; grpc.aio echo of the same frame: {echoes[-1]:7.0f} req/s", flush=True)
        proc, engine_pid, frontend_pids = serve(args.server_arg, 50095, 8095)
        try:
            for name in frames:
                data = tmp / f"{name}.bin"
                run_h2load(50095, "http://127.0.0.1:8095", data, args.connections, 1.0, methods[name])  # warm-up
                cpu0 = sum(map(cpu_s, frontend_pids)), cpu_s(engine_pid)
                r = run_h2load(50095, "http://127.0.0.1:8095", data, args.connections, args.duration, methods[name])
                cpu1 = sum(map(cpu_s, frontend_pids)), cpu_s(engine_pid)
                r["frontend_cpu_ms_per_request"] = 1000 * (cpu1[0] - cpu0[0]) / max(r["ok"], 1)
                r["engine_cpu_ms_per_request"] = 1000 * (cpu1[1] - cpu0[1]) / max(r["ok"], 1)
                samples.setdefault(name, []).append(r)
                print(
                    f"run {run + 1}: {name:>15}: {r['rps']:7.0f} req/s  (latency mean {r['latency_mean_ms']} ms, p99 {r['latency_p99_ms']:.1f} ms; CPU per request: "
                    f"frontend {r['frontend_cpu_ms_per_request']:.3f} ms, engine {r['engine_cpu_ms_per_request']:.3f} ms)",
                    flush=True,
                )
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    ceiling = statistics.median(ceilings)
    echo = statistics.median(echoes)
    rows = []
    print(f"ceiling (fixed-10 chains at batch 64, in-process): {ceiling:.0f} req/s; grpc.aio echo: {echo:.0f} req/s")
    for name, runs in samples.items():
        v = [r["rps"] for r in runs]
        rps = statistics.median(v)
        row = {
            "mode": name,
            "rps_median": rps,
            "rps_runs": v,
            # Each run's rate over the ceiling measured in that run, then the median: the machine's
            # speed drifts between runs, so a ratio is only meaningful side by side.
            "share_of_ceiling": statistics.median(x / c for x, c in zip(v, ceilings)),
            "share_of_ceiling_runs": [x / c for x, c in zip(v, ceilings)],
            "latency_mean_ms_median": statistics.median(r["latency_mean_ms"] for r in runs),
            "latency_max_ms_median": statistics.median(r["latency_max_ms"] for r in runs),
            "latency_p50_ms_median": statistics.median(r["latency_p50_ms"] for r in runs),
            "latency_p99_ms_median": statistics.median(r["latency_p99_ms"] for r in runs),
            "frontend_cpu_ms_per_request": statistics.median(r["frontend_cpu_ms_per_request"] for r in runs),
            "engine_cpu_ms_per_request": statistics.median(r["engine_cpu_ms_per_request"] for r in runs),
        }
        rows.append(row)
        print(
            f"  {name:>15}: {rps:7.0f} req/s; {row['share_of_ceiling']:.0%} of the ceiling (median of per-run shares; runs {', '.join(f'{x:.0f}' for x in v)}; "
            f"p99 {row['latency_p99_ms_median']:.1f} ms; "
            f"CPU/request frontend {row['frontend_cpu_ms_per_request']:.3f} ms, engine {row['engine_cpu_ms_per_request']:.3f} ms)"
        )
    ratios = [d["rps"] / f["rps"] for d, f in zip(samples["d3p"], samples["fixed-10"])]
    print(f"  d3p / fixed-10 = {statistics.median(ratios):.2f}× (per run: {', '.join(f'{x:.2f}' for x in ratios)})")
    kserve = {m: [k["rps"] / d["rps"] for k, d in zip(samples[f"kserve-{m}"], samples[m])] for m in ("fixed-10", "d3p")}
    for m, v in kserve.items():
        print(f"  kserve-{m} / {m} (d3p.v1) = {statistics.median(v):.2f}× (per run: {', '.join(f'{x:.2f}' for x in v)})")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"command": " ".join(["python", *sys.argv]), "connections": args.connections, "duration_s": args.duration, "runs": args.runs}
        doc = {
            "meta": meta,
            "ceiling_rps": ceiling,
            "ceiling_runs": ceilings,
            "echo_rps": echo,
            "echo_runs": echoes,
            "rows": rows,
            "d3p_over_fixed_runs": ratios,
            "kserve_over_d3p_v1_runs": kserve,
        }
        args.out.write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
