"""Client CPU per ``act``: what the SDK costs the machine that runs the robot's loop.

    .venv/bin/python benchmarks/sdk_cost.py --runs 5 --calls 2000 --out results/serving/sdk_cost.json

The server is a grpc.aio echo in another process that answers every Act with one pre-serialized
``ActResponse`` (a Lift chunk), so nothing on the server side is timed. In this process, each
variant makes ``--calls`` sequential calls and its CPU time (``time.process_time``: every thread
of this process, gRPC's own included) is divided by the calls. Variants, measured in the same run:

- ``raw bytes``: a pre-serialized request through ``channel.unary_unary`` with no (de)serializers,
  the transport's floor;
- ``bare stub``: the generated stub with a pre-built ``ActRequest`` (protobuf encode and decode);
- ``PolicyClient.act``: the SDK from an observation dict (checks, encode, call, decode);
- ``PolicyClient.act, check_inputs=False``;
- ``AsyncPolicyClient.act``: the asyncio client, awaited one call at a time, on asyncio's loop and
  on uvloop's.

Rows report the median over ``--runs``; run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import grpc
import uvloop

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb
from d3p.v1 import policy_pb2_grpc as pb_grpc
from d3p_client import AsyncPolicyClient, PolicyClient
from d3p_loadtest.run import DEFAULT_OBS, load_observations

SERVER = """
import asyncio, sys, grpc
import numpy as np
from d3p.v1 import codec, policy_pb2 as pb
info = pb.PolicyInfo(name="lift", task="lift", act_steps=8, num_levels=10, default_mode=pb.MODE_FIXED, is_default=True,
    action=pb.TensorSpec(name="actions", shape=[16, 7], dtype=pb.DTYPE_FLOAT32),
    observation=[pb.TensorSpec(name=k, shape=[n], dtype=pb.DTYPE_FLOAT32) for k, n in
                 (("object", 10), ("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2))])
answer = pb.ActResponse(actions=codec.encode("actions", np.zeros((16, 7), np.float32)), nfe=10, levels=list(range(10, 0, -1)),
    timing=pb.Timing(queue_ms=0.1, compute_ms=4.0, total_ms=4.1), policy="lift", act_steps=8, mode=pb.MODE_FIXED,
    checkpoint_digest="0" * 64).SerializeToString()
info_bytes = info.SerializeToString()
async def act(request, context):
    return answer
async def get_info(request, context):
    return info_bytes
async def main():
    server = grpc.aio.server()
    handlers = {"Act": grpc.unary_unary_rpc_method_handler(act), "GetPolicyInfo": grpc.unary_unary_rpc_method_handler(get_info)}
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("d3p.v1.PolicyService", handlers),))
    server.add_insecure_port("127.0.0.1:" + sys.argv[1])
    await server.start()
    print("ready", flush=True)
    await server.wait_for_termination()
asyncio.run(main())
"""


def cpu_per_call_ms(fn: Callable[[], object], calls: int) -> float:
    for _ in range(100):  # warm-up
        fn()
    c0 = time.process_time()
    for _ in range(calls):
        fn()
    return (time.process_time() - c0) / calls * 1000


def async_cpu_per_call_ms(url: str, obs: dict, calls: int, loop: str = "asyncio") -> float:
    async def run() -> float:
        async with AsyncPolicyClient(url, timeout=5) as c:
            for _ in range(100):
                await c.act(obs, mode="fixed", steps=10)
            c0 = time.process_time()
            for _ in range(calls):
                await c.act(obs, mode="fixed", steps=10)
            return (time.process_time() - c0) / calls * 1000

    return uvloop.run(run()) if loop == "uvloop" else asyncio.run(run())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--port", type=int, default=50097)
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    args = ap.parse_args()
    server = subprocess.Popen([sys.executable, "-c", SERVER, str(args.port)], stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None and "ready" in server.stdout.readline()
        url = f"grpc://127.0.0.1:{args.port}"
        obs = load_observations(DEFAULT_OBS)[100]
        request = pb.ActRequest(
            observation=[codec.encode(k, v) for k, v in obs.items()], options=pb.ActOptions(mode=pb.MODE_FIXED, steps=10)
        )
        body = request.SerializeToString()
        samples: dict[str, list[float]] = {}
        with grpc.insecure_channel(f"127.0.0.1:{args.port}") as channel, PolicyClient(url, timeout=5) as sdk:
            raw = channel.unary_unary("/d3p.v1.PolicyService/Act")
            stub = pb_grpc.PolicyServiceStub(channel)
            unchecked = PolicyClient(url, timeout=5, check_inputs=False)
            variants: dict[str, Callable[[], object]] = {
                "raw bytes": lambda: raw(body, timeout=5),
                "bare stub": lambda: stub.Act(request, timeout=5),
                "PolicyClient.act": lambda: sdk.act(obs, mode="fixed", steps=10),
                "PolicyClient.act, check_inputs=False": lambda: unchecked.act(obs, mode="fixed", steps=10),
            }
            for run in range(args.runs):
                for name, fn in variants.items():
                    samples.setdefault(name, []).append(cpu_per_call_ms(fn, args.calls))
                samples.setdefault("AsyncPolicyClient.act", []).append(async_cpu_per_call_ms(url, obs, args.calls))
                samples.setdefault("AsyncPolicyClient.act on uvloop", []).append(async_cpu_per_call_ms(url, obs, args.calls, "uvloop"))
                print(f"run {run + 1}: " + ", ".join(f"{k} {v[-1]:.3f}" for k, v in samples.items()) + " ms CPU per call", flush=True)
            unchecked.close()
    finally:
        server.kill()
        server.wait()
    rows = [{"variant": k, "cpu_ms_per_call_median": statistics.median(v), "runs": v} for k, v in samples.items()]
    floor = statistics.median(samples["bare stub"])
    print("client CPU per call, median of the runs:")
    for r in rows:
        print(
            f"  {r['variant']:>38}: {r['cpu_ms_per_call_median']:.3f} ms  ({r['cpu_ms_per_call_median'] - floor:+.3f} ms over the bare stub)"
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"command": " ".join(["python", *sys.argv]), "runs": args.runs, "calls": args.calls}
        args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
