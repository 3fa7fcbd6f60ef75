"""Serving benchmarks: latency against the compute floor, batching throughput, overload.

    .venv/bin/python benchmarks/serving.py --out results/serving            # all three
    .venv/bin/python benchmarks/serving.py --only latency --repeats 5

1. ``latency``: one client, ``act`` over gRPC and HTTP, d3p and fixed-10, in each engine layout
   (``--engine process`` and ``inprocess``, side by side in one run), against the in-process sample
   (``DiffusionPolicy.sample`` at batch 1, the same observations and sampler), the compute floor
   (NFE × the batch-1 forward + DDIM step) and each transport's own round trip: an echo server on
   the same library, answering at once (hot) and, for gRPC, after the in-process sample's time
   (delayed). Median of ``--repeats`` runs.
2. ``throughput``: closed-loop clients (back to back) at 1, 8, 32, 64, 128, against the same
   server with continuous batching and with batching off (max batch 1: one request at a time).
3. ``overload``: open-loop Poisson arrivals at 2× the sustainable rate measured in (2); admitted
   requests' p99, the rejected share, and the server's resident memory before and after.

Every server is a separate ``d3p-server`` process on loopback, with the bundled policies.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from argparse import Namespace
from pathlib import Path

import grpc
import httpx
import numpy as np
import torch
import uvloop
from grpc_load import ECHO as GRPC_ECHO  # the same grpc.aio echo as the load benchmark's floor
from grpc_load import ceiling_rps

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb
from d3p_client import PolicyClient
from d3p_loadtest.run import DEFAULT_OBS, closed_loop, load_observations, open_loop
from d3p_policy import load_checkpoint
from d3p_policy.sampling import denoise_once

ROOT = Path(__file__).resolve().parent.parent
LIFT = ROOT / "checkpoints" / "lift-d3p"


SERVER_ARGS: list[str] = []  # extra d3p-server flags for every server this benchmark starts (--server-arg)


class ServerProcess:
    def __init__(self, grpc_port: int, http_port: int, max_batch_size: int = 64, max_inflight: int = 256, extra: tuple[str, ...] = ()):
        self.grpc_port, self.http_port = grpc_port, http_port
        cmd = [sys.executable, "-m", "d3p_server.cli", "--host", "127.0.0.1", "--grpc-port", str(grpc_port), "--http-port", str(http_port),
               "--max-batch-size", str(max_batch_size), "--max-inflight", str(max_inflight), "--log-level", "warning", *SERVER_ARGS, *extra]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        line = self.proc.stdout.readline() if self.proc.stdout else ""
        if "ready" not in line:
            raise RuntimeError(f"server did not start: {line!r}")

    def rss_mb(self) -> float:
        """Resident memory of the frontend and its engine process together (Linux /proc)."""
        pids = [self.proc.pid, *map(int, Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text().split())]
        total = 0
        for pid in pids:
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        return total / 1024

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def compute_floor_ms(repeats: int = 7, inner: int = 200) -> float:
    """Median time of one batch-1 engine step in-process (forward + DDIM step), one thread."""
    torch.set_num_threads(1)
    policy = load_checkpoint(LIFT)
    spec, sched = policy.spec, policy.schedule
    tables = (sched.level_timesteps(), sched.level_alpha_bars())
    x, o = torch.randn(1, spec.horizon_steps, spec.action_dim), torch.randn(1, spec.obs_dim)
    lv = torch.tensor([10])
    times = []
    with torch.inference_mode():
        for _ in range(50):
            denoise_once(policy.model, tables, o, x, lv, lv - 1)
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(inner):
                denoise_once(policy.model, tables, o, x, lv, lv - 1)
            times.append((time.perf_counter() - t0) / inner * 1e3)
    return statistics.median(times)


def sample_ms(repeats: int, calls: int) -> dict[str, float]:
    """Median p50 of one in-process ``DiffusionPolicy.sample`` at batch 1, torch threads 1, for
    each latency row's policy and sampler: what a robot computing its chunks itself pays."""
    torch.set_num_threads(1)
    obs = load_observations(DEFAULT_OBS)
    out = {}
    for label, path, sampler in (("d3p", LIFT, "d3p"), ("fixed-10", ROOT / "checkpoints" / "lift-bc", "fixed:10")):
        policy = load_checkpoint(path)
        flats = [np.concatenate([o[k].ravel() for k in policy.spec.obs_keys])[None].astype(np.float32) for o in obs]
        it = iter(range(10**9))

        def call(policy=policy, flats=flats, sampler=sampler, it=it) -> None:
            policy.sample(flats[next(it) % len(flats)], sampler)

        out[label] = _median_p50_ms(call, repeats, calls)
    return out


def _empty_call_ms(c: PolicyClient, repeats: int, calls: int) -> float:
    """Median round trip of the cheapest call on the same server and client (gRPC GetPolicyInfo,
    HTTP GET /healthz): what the transport costs before any request handling."""
    if c.kind == "grpc":
        from d3p.v1 import policy_pb2 as pb

        def call() -> None:
            c._stub.GetPolicyInfo(pb.GetPolicyInfoRequest(), timeout=5)
    else:

        def call() -> None:
            c._http.get("/healthz").raise_for_status()

    return _median_p50_ms(call, repeats, calls)


def _median_p50_ms(call, repeats: int, calls: int) -> float:
    """The median over ``repeats`` runs of the p50 of ``calls`` sequential calls (after 20 warm-up calls)."""
    p50s = []
    for _ in range(repeats):
        for _ in range(20):
            call()
        lat = []
        for _ in range(calls):
            t0 = time.perf_counter()
            call()
            lat.append((time.perf_counter() - t0) * 1e3)
        p50s.append(float(np.percentile(lat, 50)))
    return statistics.median(p50s)


HTTP_ECHO = """
import sys, uvicorn
async def app(scope, receive, send):
    if scope["type"] == "lifespan":
        while (await receive())["type"] != "lifespan.shutdown":
            await send({"type": "lifespan.startup.complete"})
        return
    body, more = b"", True
    while more:
        m = await receive()
        body, more = body + m.get("body", b""), m.get("more_body", False)
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-type", b"application/x-protobuf")]})
    await send({"type": "http.response.body", "body": body})
print("ready", flush=True)
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning", loop="uvloop")
"""


# grpc_load's echo, answering after a delay (ms, argv[2]): what any gRPC server pays for an answer
# that comes late (the client's and server's threads go idle in between), with no hand-off at all.
GRPC_DELAYED_ECHO = GRPC_ECHO.replace(
    "async def act(request, context):\n    return request",
    "async def act(request, context):\n    await asyncio.sleep(float(sys.argv[2]) / 1000)\n    return request",
)


def echo_rtt_ms(repeats: int, calls: int, grpc_delay_ms: float | None = None) -> dict[str, float]:
    """Each transport's own round trip, p50: the Act request's bytes sent to an echo server on the
    same library and event loop as d3p-server (grpc.aio; uvicorn), from the same client library
    (a grpcio channel; httpx). What a served call cannot go below. With ``grpc_delay_ms``, only
    the gRPC echo, answering that long after each request arrives (the delay included)."""
    obs = load_observations(DEFAULT_OBS)[0]
    body = pb.ActRequest(observation=[codec.encode(k, v) for k, v in obs.items()]).SerializeToString()
    out = {}
    servers = [("grpc", GRPC_ECHO, 50089, []), ("http", HTTP_ECHO, 8089, [])]
    if grpc_delay_ms is not None:
        servers = [("grpc", GRPC_DELAYED_ECHO, 50088, [f"{grpc_delay_ms:.4f}"])]
    for transport, code, port, extra in servers:
        proc = subprocess.Popen([sys.executable, "-c", code, str(port), *extra], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None and "ready" in proc.stdout.readline()
            if transport == "grpc":
                channel = grpc.insecure_channel(f"127.0.0.1:{port}")
                grpc.channel_ready_future(channel).result(timeout=10)
                out[transport] = _median_p50_ms(
                    functools.partial(channel.unary_unary("/d3p.v1.PolicyService/Act"), body, timeout=5), repeats, calls
                )
                channel.close()
            else:
                with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=5) as http:
                    for _ in range(50):  # uvicorn prints before it listens: wait for the socket
                        try:
                            http.post("/", content=body)
                            break
                        except httpx.TransportError:
                            time.sleep(0.1)
                    post = functools.partial(http.post, "/", content=body, headers={"content-type": "application/x-protobuf"})
                    out[transport] = _median_p50_ms(post, repeats, calls)
        finally:
            proc.kill()
            proc.wait()
    return out


def bench_latency(repeats: int, calls: int, engines: list[str]) -> dict:
    floor = compute_floor_ms()
    sample = sample_ms(repeats, calls)
    echo = echo_rtt_ms(repeats, calls)
    delayed = echo_rtt_ms(repeats, calls, grpc_delay_ms=sample["fixed-10"])["grpc"]
    obs = load_observations(DEFAULT_OBS)
    rows = []
    for engine in engines:
        srv = ServerProcess(50091, 8091, extra=("--engine", engine))
        try:
            for transport, url in (("grpc", "grpc://127.0.0.1:50091"), ("http", "http://127.0.0.1:8091")):
                with PolicyClient(url, timeout=5) as c:
                    empty = _empty_call_ms(c, repeats, calls)
                    for label, opts in (
                        ("d3p", {"policy": "lift"}),
                        ("fixed-10", {"policy": "lift-bc", "mode": "fixed", "steps": 10}),
                    ):
                        p50s, p99s, server50, nfe = [], [], [], []
                        for _ in range(repeats):
                            for i in range(20):
                                c.act(obs[i], **opts)  # warm
                            lat, srv_ms = [], []
                            for i in range(calls):
                                r = c.act(obs[i % len(obs)], **opts)
                                lat.append(r.latency_ms)
                                srv_ms.append(r.timing.total_ms)
                                nfe.append(r.nfe)
                            p50s.append(float(np.percentile(lat, 50)))
                            p99s.append(float(np.percentile(lat, 99)))
                            server50.append(float(np.percentile(srv_ms, 50)))
                        mean_nfe, p50 = float(np.mean(nfe)), statistics.median(p50s)
                        rows.append({
                            "engine": engine, "transport": transport, "mode": label, "nfe_mean": mean_nfe,
                            "latency_ms_p50": p50, "latency_ms_p99": statistics.median(p99s),
                            "server_ms_p50": statistics.median(server50), "compute_floor_ms": mean_nfe * floor,
                            "in_process_sample_ms_p50": sample[label], "overhead_over_sample_ms_p50": p50 - sample[label],
                            "overhead_ms_p50": p50 - mean_nfe * floor,
                            "transport_overhead_ms_p50": p50 - statistics.median(server50),
                            "empty_call_ms_p50": empty, "echo_rtt_ms_p50": echo[transport],
                            "overhead_over_echo_ms_p50": p50 - sample[label] - echo[transport],
                        })  # fmt: skip
        finally:
            srv.stop()
    return {"step_floor_ms": floor, "in_process_sample_ms_p50": sample, "echo_rtt_ms_p50": echo, "grpc_delayed_echo_ms_p50": delayed,
            "grpc_echo_delay_ms": sample["fixed-10"], "repeats": repeats, "calls_per_repeat": calls, "engines": engines, "rows": rows}  # fmt: skip


def _closed(url: str, clients: int, duration: float, mode: str = "fixed", steps: int = 10) -> dict:
    args = Namespace(url=url, clients=clients, call_hz=0.0, duration=duration, max_requests=10_000_000, mode=mode, steps=steps, max_nfe=0,
                     policy="lift", timeout=30.0, token=None, observations=DEFAULT_OBS)  # fmt: skip
    return uvloop.run(closed_loop(args))  # as d3p-loadtest runs it


def bench_throughput(duration: float, clients_list: list[int], runs: int) -> dict:
    """``runs`` sweeps; each sweep measures batched and unbatched at every client count back to back,
    so each run's ratio is measured side by side. Rows report the median over runs."""
    per_run: list[list[dict]] = []
    ceilings: list[float] = []
    for run in range(runs):
        ceilings.append(ceiling_rps())  # fixed-10 chains at batch 64, in-process: this run's ceiling
        print(f"  run {run + 1}/{runs}: ceiling {ceilings[-1]:.0f} req/s", flush=True)
        rows = []
        for batching, max_batch in (("continuous", 128), ("off", 1)):
            srv = ServerProcess(50092, 8092, max_batch_size=max_batch, max_inflight=1024)
            try:
                for n in clients_list:
                    r = _closed("grpc://127.0.0.1:50092", n, duration)
                    rows.append(
                        {
                            "batching": batching,
                            "clients": n,
                            **{k: r[k] for k in ("throughput_rps", "latency_ms_p50", "latency_ms_p99", "errors", "rejected")},
                        }
                    )
                    print(
                        f"  run {run + 1}/{runs} batching {batching:>10}, {n:>3} clients: {r['throughput_rps']:8.1f} req/s  p99 {r['latency_ms_p99']:8.1f} ms",
                        flush=True,
                    )
            finally:
                srv.stop()
        per_run.append(rows)
    summary = []
    for batching in ("continuous", "off"):
        for n in clients_list:
            pts = [r for rows in per_run for r in rows if r["batching"] == batching and r["clients"] == n]
            summary.append({"batching": batching, "clients": n, "runs": len(pts),
                            **{k: statistics.median(p[k] for p in pts) for k in ("throughput_rps", "latency_ms_p50", "latency_ms_p99")},
                            "errors": sum(p["errors"] for p in pts), "rejected": sum(p["rejected"] for p in pts)})  # fmt: skip
    ratios = {}
    for n in clients_list:
        rs = []
        for rows in per_run:
            by = {(r["batching"], r["clients"]): r["throughput_rps"] for r in rows}
            rs.append(by[("continuous", n)] / by[("off", n)])
        ratios[str(n)] = {"median": statistics.median(rs), "per_run": rs}
    shares = {}
    for n in clients_list:  # each run's batched rate over that run's ceiling
        rs = [
            next(r["throughput_rps"] for r in rows if r["batching"] == "continuous" and r["clients"] == n) / c
            for rows, c in zip(per_run, ceilings)
        ]
        shares[str(n)] = {"median": statistics.median(rs), "per_run": rs}
    return {"duration_s": duration, "mode": "fixed-10", "runs": runs, "rows": summary, "ratio_by_clients": ratios, "per_run": per_run,
            "ceiling_runs": ceilings, "share_of_ceiling_by_clients": shares}  # fmt: skip


def bench_overload(sustainable_rps: float | None, duration: float, mode: str = "fixed", slo_ms: float | None = None) -> dict:
    """Three rounds of Poisson arrivals at twice the peak. ``mode="d3p"`` with ``slo_ms``: the
    server has ``--slo-p99-ms``, the peak is measured here first (64 closed-loop clients, d3p), and
    the NFE cap is read from each answer and sampled from ``/metrics`` during the rounds."""
    extra = ("--slo-p99-ms", str(slo_ms)) if slo_ms else ()
    srv = ServerProcess(50093, 8093, max_batch_size=128, max_inflight=128, extra=extra)
    steps = 10 if mode == "fixed" else 0
    caps: list[float] = []
    sampling = threading.Event()

    def sample_cap() -> None:
        while not sampling.wait(0.25):
            with contextlib.suppress(httpx.HTTPError):
                text = httpx.get("http://127.0.0.1:8093/metrics", timeout=2).text
                caps.extend(float(line.split()[1]) for line in text.splitlines() if line.startswith("d3p_nfe_cap "))

    try:
        warm = _closed("grpc://127.0.0.1:50093", 32, 3.0, mode=mode, steps=steps)  # noqa: F841 - warms the server
        peak = None
        if sustainable_rps is None:
            peak = _closed("grpc://127.0.0.1:50093", 64, duration, mode=mode, steps=steps)
            sustainable_rps = peak["throughput_rps"]
            print(f"  {mode} peak, 64 closed-loop clients: {sustainable_rps:.0f} req/s, p99 {peak['latency_ms_p99']:.1f} ms", flush=True)
        rss = [srv.rss_mb()]
        reports = []
        poller = threading.Thread(target=sample_cap, daemon=True)
        poller.start()
        for _ in range(3):
            args = Namespace(url="grpc://127.0.0.1:50093", rate=2 * sustainable_rps, duration=duration, max_requests=10_000_000, mode=mode, steps=steps,
                             max_nfe=0, policy="lift", timeout=30.0, token=None, observations=DEFAULT_OBS, connections=16)  # fmt: skip
            reports.append(uvloop.run(open_loop(args)))
            rss.append(srv.rss_mb())
        sampling.set()
        poller.join()
        metrics = httpx.get("http://127.0.0.1:8093/metrics").text
    finally:
        srv.stop()
    keys = ("sent", "answered", "throughput_rps", "wall_s", "latency_ms_p50", "latency_ms_p99", "server_ms_p50", "server_ms_p99", "nfe_mean",
            "nfe_cap_share", "rejected", "deadline_exceeded", "errors", "error_examples")  # fmt: skip
    return {
        "mode": mode,
        "slo_p99_ms": slo_ms,
        "peak_rps": sustainable_rps,
        "peak": None if peak is None else {k: peak[k] for k in ("throughput_rps", "latency_ms_p50", "latency_ms_p99", "nfe_mean")},
        "offered_rps": 2 * sustainable_rps,
        "rounds": [{k: r.get(k) for k in keys} for r in reports],
        "server_rss_mb": rss,  # before the first round, then after each
        "rejected_metric_present": "d3p_rejected_total" in metrics,
        "nfe_cap_gauge_samples": {
            "count": len(caps),
            "nonzero": sum(c > 0 for c in caps),
            "min_nonzero": min((c for c in caps if c > 0), default=0),
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "serving")
    ap.add_argument("--only", choices=["latency", "throughput", "overload", "overload-slo"], action="append")
    ap.add_argument("--slo-ms", type=float, default=50.0, help="overload-slo: the server's --slo-p99-ms")
    ap.add_argument("--repeats", type=int, default=5, help="latency: runs whose medians are reported")
    ap.add_argument("--calls", type=int, default=200, help="latency: calls per run")
    ap.add_argument("--engine", action="append", choices=["process", "inprocess"], help="latency: engine layouts (default both)")
    ap.add_argument("--duration", type=float, default=8.0, help="throughput/overload: seconds per point")
    ap.add_argument("--runs", type=int, default=3, help="throughput: full sweeps; rows report medians")
    ap.add_argument("--clients", type=int, action="append", default=None, help="throughput: client counts (default 1 8 32 64 128)")
    ap.add_argument("--server-arg", action="append", default=[], help="extra d3p-server flag, e.g. --server-arg=--slo-p99-ms=50")
    args = ap.parse_args()
    SERVER_ARGS.extend(args.server_arg)
    args.out.mkdir(parents=True, exist_ok=True)
    only = set(args.only or ["latency", "throughput", "overload"])
    meta = {
        "command": " ".join(["python", *sys.argv]),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "machine": "2-core CPU, no GPU; client and server share the cores",
        "server_args": list(args.server_arg),
    }
    if "latency" in only:
        r = bench_latency(args.repeats, args.calls, args.engine or ["process", "inprocess"])
        (args.out / "latency.json").write_text(json.dumps({"meta": meta, **r}, indent=2) + "\n")
        sample, echo = r["in_process_sample_ms_p50"], r["echo_rtt_ms_p50"]
        print(
            f"batch-1 step floor {r['step_floor_ms']:.3f} ms; in-process sample d3p {sample['d3p']:.2f} ms, fixed-10 {sample['fixed-10']:.2f} ms"
        )
        print(f"echo p50: gRPC {echo['grpc']:.2f} ms hot, {r['grpc_delayed_echo_ms_p50']:.2f} ms answering after {r['grpc_echo_delay_ms']:.2f} ms"
              f" ({r['grpc_delayed_echo_ms_p50'] - r['grpc_echo_delay_ms']:.2f} ms beyond the delay); HTTP {echo['http']:.2f} ms")  # fmt: skip
        for row in r["rows"]:
            print(f"  {row['engine']:>9} {row['transport']:>4} {row['mode']:>8}: p50 {row['latency_ms_p50']:.2f} ms  p99 {row['latency_ms_p99']:.2f} ms  "
                  f"sample {row['in_process_sample_ms_p50']:.2f} ms  overhead {row['overhead_over_sample_ms_p50']:.2f} ms "
                  f"(minus the hot echo {row['overhead_over_echo_ms_p50']:.2f} ms)  server p50 {row['server_ms_p50']:.2f} ms")  # fmt: skip
    sustainable = None
    if "throughput" in only:
        r = bench_throughput(args.duration, args.clients or [1, 8, 32, 64, 128], args.runs)
        (args.out / "throughput.json").write_text(json.dumps({"meta": meta, **r}, indent=2) + "\n")
        by = {(row["batching"], row["clients"]): row for row in r["rows"]}
        if ("continuous", 64) in by and ("off", 64) in by:
            print(
                f"  64 clients: {by[('continuous', 64)]['throughput_rps'] / by[('off', 64)]['throughput_rps']:.2f}x the unbatched throughput"
            )
        sustainable = max(row["throughput_rps"] for row in r["rows"] if row["batching"] == "continuous")
    if "overload" in only:
        if sustainable is None:
            prev = json.loads((args.out / "throughput.json").read_text())
            sustainable = max(row["throughput_rps"] for row in prev["rows"] if row["batching"] == "continuous")
        r = bench_overload(sustainable, args.duration)
        (args.out / "overload.json").write_text(json.dumps({"meta": meta, **r}, indent=2) + "\n")
        for rd in r["rounds"]:
            print(
                f"  offered {r['offered_rps']:.0f} req/s: answered {rd['answered']}/{rd['sent']}  rejected {rd['rejected']}  p99 {rd['latency_ms_p99']:.1f} ms (server-side {rd['server_ms_p99']:.1f} ms)"
            )
        print("  server RSS MB: " + " -> ".join(f"{m:.1f}" for m in r["server_rss_mb"]))
    if "overload-slo" in only:
        r = bench_overload(None, args.duration, mode="d3p", slo_ms=args.slo_ms)
        (args.out / "overload_slo.json").write_text(json.dumps({"meta": meta, **r}, indent=2) + "\n")
        for rd in r["rounds"]:
            print(
                f"  d3p, SLO {args.slo_ms:g} ms, offered {r['offered_rps']:.0f} req/s: answered {rd['answered']}/{rd['sent']} ({rd['throughput_rps']:.0f} req/s)  "
                f"rejected {rd['rejected']}  p99 {rd['latency_ms_p99']:.1f} ms (server-side {rd['server_ms_p99']:.1f} ms)  NFE mean {rd['nfe_mean']:.2f}  "
                f"capped {100 * rd['nfe_cap_share']:.0f}%"
            )
        print(f"  d3p_nfe_cap samples: {r['nfe_cap_gauge_samples']}")


if __name__ == "__main__":
    main()
