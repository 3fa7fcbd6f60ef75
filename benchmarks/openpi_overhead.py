"""One openpi client against the openpi websocket endpoint, beside an openpi-style server on the same
checkpoint: what each server adds to the policy's own compute.

    .venv/bin/python benchmarks/openpi_overhead.py --runs 3 --out results/serving/openpi_overhead.json

Three servers, each in its own process, one torch thread, the same checkpoint (``lift-bc``, fixed
10 steps, so every call costs the same compute), driven in turn by ``openpi_client``'s
``WebsocketClientPolicy`` with one observation, one call at a time:

- ``d3p``: ``d3p-server --openpi-port`` (the frontend decodes and validates, the engine process
  batches and samples, answers cross a Unix socket);
- ``openpi-style``: openpi's serving loop (``openpi.serving.websocket_policy_server``: msgpack
  decode, the policy called in the event loop, msgpack encode, ``server_timing``), written here
  from its published behaviour because the ``openpi`` package is not on PyPI; the policy call is
  the same ``DiffusionPolicy.sample`` the engine runs;
- ``echo``: a websocket server that returns a fixed answer of the same size: the transport's floor.

Overhead = the median round trip minus the median in-process ``sample`` time measured in this
process between the runs. Run it on an otherwise idle machine; rows report medians over ``--runs``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from d3p_loadtest.run import DEFAULT_OBS, load_observations
from d3p_policy import load_checkpoint

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINT = ROOT / "checkpoints" / "lift-bc"
SAMPLER = "fixed:10"
OPTIONS = {"d3p": {"mode": "fixed", "steps": 10}}  # what each server is asked for: SAMPLER on d3p

OPENPI_STYLE = """
import asyncio, sys, time, torch, numpy as np
import websockets.asyncio.server as ws_server
from openpi_client import msgpack_numpy
from d3p_policy import load_checkpoint
torch.set_num_threads(1)
policy = load_checkpoint(sys.argv[2])
keys = policy.spec.obs_keys
gen = torch.Generator().manual_seed(0)

def infer(obs):
    flat = np.concatenate([np.asarray(obs[k], np.float32).ravel() for k in keys])[None]
    with torch.inference_mode():
        actions, chain = policy.sample(flat, "fixed:10", generator=gen)
    return {"actions": actions[0], "nfe": int(chain.nfe[0])}

async def handler(ws):
    packer = msgpack_numpy.Packer()
    await ws.send(packer.pack({}))
    prev = None
    while True:
        try:
            start = time.monotonic()
            obs = msgpack_numpy.unpackb(await ws.recv())
            t = time.monotonic()
            action = infer(obs)
            action["server_timing"] = {"infer_ms": (time.monotonic() - t) * 1000}
            if prev is not None:
                action["server_timing"]["prev_total_ms"] = prev * 1000
            await ws.send(packer.pack(action))
            prev = time.monotonic() - start
        except Exception:
            return

async def main():
    async with ws_server.serve(handler, "127.0.0.1", int(sys.argv[1]), compression=None, max_size=None) as s:
        print("ready", flush=True)
        await s.serve_forever()

asyncio.run(main())
"""

ECHO = """
import asyncio, sys, numpy as np
import websockets.asyncio.server as ws_server
from openpi_client import msgpack_numpy
answer = msgpack_numpy.packb({"actions": np.zeros((4, 7), np.float32), "nfe": 10})

async def handler(ws):
    await ws.send(msgpack_numpy.packb({}))
    async for _ in ws:
        await ws.send(answer)

async def main():
    async with ws_server.serve(handler, "127.0.0.1", int(sys.argv[1]), compression=None, max_size=None) as s:
        print("ready", flush=True)
        await s.serve_forever()

asyncio.run(main())
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(kind: str, port: int) -> subprocess.Popen:
    if kind == "d3p":
        cmd = [sys.executable, "-m", "d3p_server.cli", "--host", "127.0.0.1", "--grpc-port", "0", "--http-port", "0",
               "--openpi-port", str(port), "--policy", f"lift-bc={CHECKPOINT}", "--log-level", "warning"]  # fmt: skip
    else:
        cmd = [sys.executable, "-c", OPENPI_STYLE if kind == "openpi-style" else ECHO, str(port), str(CHECKPOINT)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline() if proc.stdout else ""
    if "ready" not in line:
        proc.kill()
        raise RuntimeError(f"{kind} server did not start: {line!r}")
    return proc


@contextlib.contextmanager
def serving(kind: str) -> Iterator[int]:
    """One server of ``kind`` on a free port, for the length of the block."""
    port = free_port()
    proc = start(kind, port)
    try:
        yield port
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def round_trips(port: int, obs: dict, calls: int, options: dict | None, clients: int = 1) -> tuple[list[float], dict[str, list[float]]]:
    """Round-trip times (ms) of ``clients`` clients calling at once, each on its own connection and
    thread (a control loop per robot), ``calls`` calls each; and the server's own timings of each
    answer that has them (d3p's ``policy_timing``: queue_ms, compute_ms, total_ms; ``server_timing.infer_ms``)."""
    barrier = threading.Barrier(clients)
    out: list[list[float]] = [[] for _ in range(clients)]
    timings: dict[str, list[float]] = {}
    message = {**obs, **({"options": options} if options else {})}

    def one(i: int) -> None:
        client = WebsocketClientPolicy("127.0.0.1", port)
        for _ in range(20):  # warm-up
            client.infer(message)
        barrier.wait()
        for _ in range(calls):
            t0 = time.perf_counter()
            answer = client.infer(message)
            out[i].append((time.perf_counter() - t0) * 1000)
            for k, v in {**answer.get("policy_timing", {}), **answer.get("server_timing", {})}.items():
                timings.setdefault(k, []).append(float(v))
        client._ws.close()

    threads = [threading.Thread(target=one, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return [x for times in out for x in times], timings


def compute_ms(obs: dict, calls: int) -> float:
    """Median in-process ``sample`` time of one observation (one torch thread), as both servers run it."""
    torch.set_num_threads(1)
    policy = load_checkpoint(CHECKPOINT)
    flat = np.concatenate([obs[k].ravel() for k in policy.spec.obs_keys])[None]
    gen = torch.Generator().manual_seed(0)
    times = []
    with torch.inference_mode():
        for i in range(calls + 20):
            t0 = time.perf_counter()
            policy.sample(flat, SAMPLER, generator=gen)
            if i >= 20:
                times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--calls", type=int, default=300, help="calls per server per run")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument(
        "--clients", type=int, nargs="*", default=[4], help="also run this many clients at once against d3p and openpi-style (none: skip)"
    )
    args = ap.parse_args()
    obs = {k: np.asarray(v, np.float32) for k, v in load_observations(DEFAULT_OBS)[100].items()}
    kinds = ("d3p", "openpi-style", "echo")
    rtt: dict[str, list[dict]] = {k: [] for k in kinds}
    many: dict[tuple[str, int], list[dict]] = {}
    computes = []
    for run in range(args.runs):
        computes.append(compute_ms(obs, args.calls))
        for kind in kinds:
            with serving(kind) as port:
                times, timings = round_trips(port, obs, args.calls, OPTIONS.get(kind))
            row = {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99))}
            row.update({f"server_{k}_p50": float(np.percentile(v, 50)) for k, v in timings.items() if k != "prev_total_ms"})
            rtt[kind].append(row)
            server = ", ".join(
                f"{k.removeprefix('server_').removesuffix('_p50')} {v:.3f}" for k, v in row.items() if k.startswith("server_")
            )
            print(
                f"run {run + 1}: {kind:>12}: round trip p50 {row['p50_ms']:.3f} ms, p99 {row['p99_ms']:.3f} ms; server p50 (ms): {server or '-'}",
                flush=True,
            )
        for n in args.clients:
            for kind in ("d3p", "openpi-style"):
                with serving(kind) as port:
                    times, _ = round_trips(port, obs, args.calls // n, OPTIONS.get(kind), clients=n)
                row = {"clients": n, "p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99))}
                many.setdefault((kind, n), []).append(row)
                print(f"run {run + 1}: {kind:>12}, {n} clients at once: round trip p50 {row['p50_ms']:.3f} ms, p99 {row['p99_ms']:.3f} ms")
        print(f"run {run + 1}: in-process sample ({SAMPLER}): {computes[-1]:.3f} ms", flush=True)
    compute = statistics.median(computes)
    rows = []
    for kind in kinds:
        p50 = statistics.median(r["p50_ms"] for r in rtt[kind])
        overheads = [r["p50_ms"] - c for r, c in zip(rtt[kind], computes)] if kind != "echo" else [r["p50_ms"] for r in rtt[kind]]
        rows.append(
            {
                "server": kind,
                "round_trip_p50_ms": p50,
                "round_trip_p99_ms": statistics.median(r["p99_ms"] for r in rtt[kind]),
                "overhead_ms": statistics.median(overheads),
                "overhead_runs_ms": overheads,
                # the server's own timings, median over runs of each run's p50: where the overhead goes
                **{k: statistics.median(r[k] for r in rtt[kind]) for k in rtt[kind][0] if k.startswith("server_")},
            }
        )
    print(f"in-process compute ({SAMPLER}, one thread): {compute:.3f} ms (median of {args.runs} runs)")
    for r in rows:
        what = "round trip (no compute)" if r["server"] == "echo" else "over the compute"
        print(
            f"  {r['server']:>12}: p50 {r['round_trip_p50_ms']:.3f} ms, p99 {r['round_trip_p99_ms']:.3f} ms; {what} {r['overhead_ms']:.3f} ms"
        )
    d3p, style = rows[0], rows[1]
    if "server_compute_ms_p50" in d3p:
        # Where d3p's round trip goes (medians, so the parts only roughly add up): the engine's steps
        # against the same sample in-process; submit to the first step (the hop to the engine); the
        # answer's hop back and the frontend's decode, validation and encode; the websocket itself.
        parts = {
            "engine steps - in-process sample": d3p["server_compute_ms_p50"] - compute,
            "submit -> first step (hop to the engine)": d3p["server_queue_ms_p50"],
            "frontend (decode, validate, hop back, encode)": d3p["server_infer_ms_p50"] - d3p["server_total_ms_p50"],
            "websocket round trip beyond infer_ms": d3p["round_trip_p50_ms"] - d3p["server_infer_ms_p50"],
        }
        if "server_infer_ms_p50" in style:
            parts["openpi-style: websocket round trip beyond infer_ms"] = style["round_trip_p50_ms"] - style["server_infer_ms_p50"]
            parts["openpi-style: infer_ms - in-process sample"] = style["server_infer_ms_p50"] - compute
        print("  d3p's overhead by part:")
        for what, ms in parts.items():
            print(f"    {what}: {ms:+.3f} ms")
    concurrency = [
        {
            "server": kind,
            "clients": n,
            "round_trip_p50_ms": statistics.median(r["p50_ms"] for r in runs),
            "round_trip_p99_ms": statistics.median(r["p99_ms"] for r in runs),
        }
        for (kind, n), runs in many.items()
    ]
    for r in concurrency:
        print(
            f"  {r['server']:>12}, {r['clients']} clients at once: p50 {r['round_trip_p50_ms']:.3f} ms, p99 {r['round_trip_p99_ms']:.3f} ms"
        )
    ours, theirs = rows[0]["overhead_runs_ms"], rows[1]["overhead_runs_ms"]
    print(
        f"  d3p overhead - openpi-style overhead: {statistics.median(a - b for a, b in zip(ours, theirs)):+.3f} ms (per run, then the median)"
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"command": " ".join(["python", *sys.argv]), "checkpoint": "checkpoints/lift-bc", "sampler": SAMPLER, "calls": args.calls}
        args.out.write_text(
            json.dumps(
                {"meta": meta, "compute_ms": compute, "compute_runs_ms": computes, "rows": rows, "concurrent": concurrency}, indent=2
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
