"""``d3p-loadtest``: many clients against one server, on loopback or wherever it runs.

    d3p-loadtest closed --url grpc://127.0.0.1:50051 --clients 64 --duration 20
    d3p-loadtest open   --url grpc://127.0.0.1:50051 --rate 300 --duration 20 --json out.json

``closed``: N simulated robots, each with its own connection, each asking for its next chunk when
the last one is due (``--call-hz``; 0 = back to back), with real observations recorded from
demonstrations. ``open``: requests arrive as a Poisson process at ``--rate`` per second whatever
the server does (this is what exposes overload). Both report throughput, latency p50/p95/p99 (of
answered requests), mean NFE, rejections and errors, printed as a table and optionally as JSON.
The run is bounded in time and in request count and stops by itself.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from d3p_client import AsyncPolicyClient, ClientError, DeadlineExceeded, Overloaded, RetryPolicy

HERE = Path(__file__).resolve().parent
DEFAULT_OBS = HERE / "observations" / "lift.npz"


def load_observations(path: Path) -> list[dict[str, np.ndarray]]:
    """Recorded observations: an .npz with one (n, ...) array per observation key."""
    with np.load(path) as data:
        keys = list(data.keys())
        n = len(data[keys[0]])
        return [{k: data[k][i].astype(np.float32) for k in keys} for i in range(n)]


@dataclass
class Tally:
    latencies_ms: list[float] = field(default_factory=list)
    server_ms: list[float] = field(default_factory=list)
    nfe: list[int] = field(default_factory=list)
    capped: int = 0  # answers whose chain the server's latency objective capped
    rejected: int = 0
    deadline: int = 0
    errors: int = 0
    error_examples: list[str] = field(default_factory=list)

    def ok(self, r) -> None:
        self.latencies_ms.append(r.latency_ms)
        self.server_ms.append(r.timing.total_ms)
        self.nfe.append(r.nfe)
        self.capped += r.nfe_cap > 0

    def fail(self, e: Exception) -> None:
        if isinstance(e, Overloaded):
            self.rejected += 1
        elif isinstance(e, DeadlineExceeded):
            self.deadline += 1
        else:
            self.errors += 1
            if len(self.error_examples) < 5:
                self.error_examples.append(f"{type(e).__name__}: {e}")

    def report(self, wall_s: float, **meta: Any) -> dict[str, Any]:
        lat = np.asarray(self.latencies_ms)
        pct = (lambda q: float(np.percentile(lat, q))) if lat.size else (lambda q: float("nan"))
        return {
            **meta,
            "wall_s": round(wall_s, 2),
            "answered": int(lat.size),
            "throughput_rps": lat.size / wall_s if wall_s > 0 else 0.0,
            "latency_ms_p50": pct(50),
            "latency_ms_p95": pct(95),
            "latency_ms_p99": pct(99),
            "server_ms_p50": float(np.percentile(self.server_ms, 50)) if self.server_ms else float("nan"),
            "server_ms_p99": float(np.percentile(self.server_ms, 99)) if self.server_ms else float("nan"),
            "nfe_mean": float(np.mean(self.nfe)) if self.nfe else 0.0,
            "nfe_cap_share": self.capped / lat.size if lat.size else 0.0,
            "rejected": self.rejected,
            "deadline_exceeded": self.deadline,
            "errors": self.errors,
            "error_examples": self.error_examples,
            "client_max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }


def _options(args) -> dict[str, Any]:
    opts: dict[str, Any] = {"mode": args.mode, "steps": args.steps, "timeout": args.timeout}
    if args.policy:
        opts["policy"] = args.policy
    if args.max_nfe:
        opts["max_nfe"] = args.max_nfe
    return opts


async def closed_loop(args) -> dict[str, Any]:
    observations = load_observations(args.observations)
    tally = Tally()
    deadline = time.perf_counter() + args.duration
    opts = _options(args)
    retry = RetryPolicy(attempts=1)
    budget = [args.max_requests]

    async def robot(i: int) -> None:
        rng = random.Random(i)
        start = rng.randrange(len(observations))
        async with AsyncPolicyClient(args.url, timeout=args.timeout, token=args.token, retry=retry) as client:
            await client.info(args.policy)
            k = 0
            next_call = time.perf_counter() + (rng.random() / args.call_hz if args.call_hz else 0.0)
            while time.perf_counter() < deadline and budget[0] > 0:
                if args.call_hz:
                    await asyncio.sleep(max(0.0, next_call - time.perf_counter()))
                    next_call += 1.0 / args.call_hz
                budget[0] -= 1
                obs = observations[(start + k) % len(observations)]
                k += 1
                try:
                    tally.ok(await client.act(obs, **opts))
                except Exception as e:  # counted, never fatal: the load goes on
                    tally.fail(e)

    t0 = time.perf_counter()
    await asyncio.gather(*(robot(i) for i in range(args.clients)))
    return tally.report(
        time.perf_counter() - t0, kind="closed", url=args.url, clients=args.clients, call_hz=args.call_hz, mode=args.mode, steps=args.steps
    )


async def open_loop(args) -> dict[str, Any]:
    observations = load_observations(args.observations)
    tally = Tally()
    opts = _options(args)
    rng = np.random.default_rng(0)
    n_total = min(args.max_requests, int(args.rate * args.duration))
    arrivals = np.cumsum(rng.exponential(1.0 / args.rate, size=n_total))
    arrivals = arrivals[arrivals < args.duration]
    pool = [
        AsyncPolicyClient(args.url, timeout=args.timeout, token=args.token, retry=RetryPolicy(attempts=1)) for _ in range(args.connections)
    ]
    await asyncio.gather(*(c.info(args.policy) for c in pool))  # observation specs, before the clock starts
    tasks = []

    async def one(i: int) -> None:
        try:
            tally.ok(await pool[i % len(pool)].act(observations[i % len(observations)], **opts))
        except Exception as e:
            tally.fail(e)

    t0 = time.perf_counter()
    for i, at in enumerate(arrivals):
        delay = t0 + at - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(i)))
    await asyncio.gather(*tasks)
    wall = time.perf_counter() - t0
    for c in pool:
        await c.close()
    return tally.report(wall, kind="open", url=args.url, offered_rps=args.rate, sent=len(arrivals), mode=args.mode, steps=args.steps)


async def preflight(args) -> None:
    """Before any load: the observations load, the URL parses and the server answers for the policy."""
    if not args.observations.is_file():
        raise ValueError(f"observations file {args.observations} does not exist")
    load_observations(args.observations)
    async with AsyncPolicyClient(args.url, timeout=min(args.timeout, 5.0), token=args.token, retry=RetryPolicy(attempts=2)) as c:
        try:
            await c.info(args.policy)
        except ClientError as e:
            raise ClientError(f"{args.url}: {e}") from None


def print_table(r: dict[str, Any]) -> None:
    head = f"{r['kind']} loop, {r.get('clients', '')} clients" if r["kind"] == "closed" else f"open loop, {r['offered_rps']} req/s offered"
    print(head)
    print(f"  answered {r['answered']} in {r['wall_s']} s  →  {r['throughput_rps']:.1f} req/s")
    print(
        f"  latency ms  p50 {r['latency_ms_p50']:.2f}  p95 {r['latency_ms_p95']:.2f}  p99 {r['latency_ms_p99']:.2f}  (server p50 {r['server_ms_p50']:.2f})"
    )
    print(f"  NFE mean {r['nfe_mean']:.2f}   rejected {r['rejected']}   deadline {r['deadline_exceeded']}   errors {r['errors']}")
    for e in r["error_examples"]:
        print(f"    {e}")


def _run(main):
    """On uvloop where it is installed: the load generator shares the machine's cores with the
    server, and uvloop's loop costs the clients less CPU per call (benchmarks/sdk_cost.py)."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    return uvloop.run(main)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="d3p-loadtest", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="kind", required=True)
    for name in ("closed", "open"):
        s = sub.add_parser(name)
        s.add_argument("--url", required=True, help="grpc://host:port or http://host:port")
        s.add_argument("--duration", type=float, default=10.0, help="seconds of load (default 10)")
        s.add_argument("--max-requests", type=int, default=1_000_000, help="hard cap on requests sent")
        s.add_argument("--mode", default="", help="d3p | fixed | '' (the policy's default)")
        s.add_argument("--steps", type=int, default=0, help="K for mode fixed")
        s.add_argument("--max-nfe", type=int, default=0)
        s.add_argument("--policy", default="", help="policy name (default: the server's)")
        s.add_argument("--timeout", type=float, default=5.0, help="per-request timeout in seconds")
        s.add_argument("--token", default=os.environ.get("D3P_TOKEN"), help="bearer token (env D3P_TOKEN)")
        s.add_argument("--observations", type=Path, default=DEFAULT_OBS, help=".npz of recorded observations")
        s.add_argument("--json", type=Path, default=None, help="also write the report here")
        if name == "closed":
            s.add_argument("--clients", type=int, default=8, help="simulated robots")
            s.add_argument("--call-hz", type=float, default=5.0, help="act calls per robot per second (20 Hz / Ta=4); 0 = back to back")
        else:
            s.add_argument("--rate", type=float, required=True, help="mean arrivals per second (Poisson)")
            s.add_argument("--connections", type=int, default=8, help="client connections the arrivals share")
    args = p.parse_args(argv)
    try:
        _run(preflight(args))
    except (ValueError, OSError, ClientError) as e:  # a bad URL or file, or no server there: one line
        print(f"d3p-loadtest: {e}", file=sys.stderr)
        return 2
    report = _run(closed_loop(args) if args.kind == "closed" else open_loop(args))
    print_table(report)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0 if report["errors"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
