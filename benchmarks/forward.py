"""Forward time of the base network and the adaptor: the compute floor serving is compared against.

    python benchmarks/forward.py                         # the default 512-wide Lift-sized nets
    python benchmarks/forward.py --checkpoint checkpoints/lift-bc --json results/bench/forward.json

Prints the median (and p10/p90) over ``--repeats`` timed runs of ``--inner`` forwards each, per
batch size, under ``torch.inference_mode`` on the chosen device and thread count.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from d3p_policy import Adaptor, AdaptorConfig, DiffusionMLP, NetworkConfig, count_parameters, load_checkpoint


def _time(fn, inner: int, repeats: int, sync) -> list[float]:
    for _ in range(max(3, inner // 5)):
        fn()
    sync()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        sync()
        out.append((time.perf_counter() - t0) / inner)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=None, help="take the networks' shapes (and weights) from a checkpoint")
    ap.add_argument("--batch", type=int, action="append", default=None, help="batch sizes (default 1, 8, 64, 256)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per batch size (default 7)")
    ap.add_argument("--inner", type=int, default=50, help="forwards per timed run (default 50)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dev = torch.device(args.device)
    if args.checkpoint:
        policy = load_checkpoint(args.checkpoint, device=dev)
        model = policy.model
        cfg = model.config
        adaptor = policy.adaptor or Adaptor(AdaptorConfig(cfg.obs_dim, cfg.action_dim, cfg.horizon_steps)).to(dev)
    else:
        cfg = NetworkConfig(obs_dim=19, action_dim=7, horizon_steps=4)
        model = DiffusionMLP(cfg).to(dev)
        adaptor = Adaptor(AdaptorConfig(cfg.obs_dim, cfg.action_dim, cfg.horizon_steps)).to(dev)
    model.eval()
    adaptor.eval()
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    rows = []
    with torch.inference_mode():
        for b in args.batch or [1, 8, 64, 256]:
            x = torch.randn(b, cfg.horizon_steps, cfg.action_dim, device=dev)
            o = torch.randn(b, cfg.obs_dim, device=dev)
            t = torch.randint(0, 100, (b,), device=dev)
            lv = torch.randint(1, 11, (b,), device=dev)
            nets = {"base": (model, (x, t, o)), "adaptor": (adaptor, (o, x, lv))}
            for name, (net, inputs) in nets.items():
                ts = sorted(_time(lambda net=net, inputs=inputs: net(*inputs), args.inner, args.repeats, sync))
                rows.append(
                    {
                        "net": name,
                        "batch": b,
                        "median_ms": statistics.median(ts) * 1e3,
                        "p10_ms": ts[max(0, len(ts) // 10)] * 1e3,
                        "p90_ms": ts[min(len(ts) - 1, (9 * len(ts)) // 10)] * 1e3,
                        "median_us_per_row": statistics.median(ts) * 1e6 / b,
                    }
                )
    params = {"base": count_parameters(model), "adaptor": count_parameters(adaptor)}
    print(f"device {dev}, threads {args.threads}, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    print(f"parameters: base {params['base']:,}  adaptor {params['adaptor']:,}  (ratio 1/{params['base'] / params['adaptor']:.0f})")
    print(f"{'net':>8} {'batch':>6} {'median ms':>10} {'p10':>8} {'p90':>8} {'us/row':>8}")
    for r in rows:
        print(
            f"{r['net']:>8} {r['batch']:>6} {r['median_ms']:>10.3f} {r['p10_ms']:>8.3f} {r['p90_ms']:>8.3f} {r['median_us_per_row']:>8.2f}"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        meta = {
            "command": " ".join(["python", *sys.argv]),
            "device": str(dev),
            "threads": args.threads,
            "repeats": args.repeats,
            "inner": args.inner,
            "cpus": os.cpu_count(),
            "torch": torch.__version__,
        }
        args.json.write_text(json.dumps({"meta": meta, "parameters": params, "network": cfg.to_dict(), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
