"""``d3p-train``: demonstrations, behaviour cloning and evaluation from one command.

d3p-train collect  --task lift --num-demos 100 --out data/lift.hdf5
d3p-train bc       --task lift --dataset data/lift.hdf5 --out checkpoints/lift-bc
d3p-train evaluate --checkpoint checkpoints/lift-bc --sampler fixed:10 --sampler fixed:1
d3p-train rl       --task lift --checkpoint checkpoints/lift-bc --out checkpoints/lift-d3p
d3p-train rl       --task lift --checkpoint checkpoints/lift-bc --out checkpoints/lift-dppo --mode dppo
"""

from __future__ import annotations

import argparse
import json
import sys
import typing
from pathlib import Path
from typing import Any

from d3p_sim import TASKS

from .experts import GRASP_YAW_CHOICES


class UsageError(Exception):
    """A command that cannot run as given: ``main`` prints it as one line and exits 2."""


def _add_collect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="scripted demonstrations into a robomimic-layout HDF5 file")
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="task to demonstrate")
    p.add_argument("--num-demos", type=int, default=100, help="successful episodes to keep (default 100)")
    p.add_argument("--out", type=Path, required=True, help="HDF5 file to write (replaced atomically)")
    p.add_argument("--workers", type=int, default=2, help="parallel environment processes (default 2)")
    p.add_argument("--action-noise", type=float, default=0.1, help="std of Gaussian noise on executed actions (default 0.1)")
    p.add_argument("--jitter", type=float, default=0.01, help="per-episode waypoint jitter scale in metres (default 0.01)")
    p.add_argument(
        "--fault-rate",
        type=float,
        default=0.0,
        help="share of episodes with one executed gripper fault the expert recovers from (Square only; default 0)",
    )
    p.add_argument(
        "--turn-fault-rate",
        type=float,
        default=0.0,
        help="share of episodes whose first wrist turn goes, executed only, toward the other grasp (Square only; default 0)",
    )
    p.add_argument(
        "--grasp-yaw",
        choices=GRASP_YAW_CHOICES,
        default="home",
        help="Square: of the two grasps, the one nearer the wrist's home yaw or its current yaw (default home)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode i uses seed+i (default 0)")
    p.add_argument("--post-success-steps", type=int, default=20, help="steps recorded after the first success (default 20)")


def _add_check_expert(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-expert", help="success rate of the scripted expert over N seeded episodes")
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="task to run")
    p.add_argument("--episodes", type=int, default=50, help="episodes (default 50)")
    p.add_argument("--workers", type=int, default=2, help="parallel environment processes (default 2)")
    p.add_argument("--action-noise", type=float, default=0.0, help="std of executed-action noise (default 0: clean)")
    p.add_argument("--jitter", type=float, default=0.0, help="waypoint jitter in metres (default 0)")
    p.add_argument(
        "--grasp-yaw",
        choices=GRASP_YAW_CHOICES,
        default="home",
        help="Square: of the two grasps, the one nearer the wrist's home yaw or its current yaw (default home)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    p.add_argument("--out", type=Path, default=None, help="also write the result as JSON here")


def _add_attach_adaptor(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("attach-adaptor", help="copy a checkpoint and give it a fresh, untrained stride adaptor")
    p.add_argument("--checkpoint", type=Path, required=True, help="source checkpoint directory (its adaptor, if any, is replaced)")
    p.add_argument("--out", type=Path, required=True, help="directory of the new checkpoint")
    p.add_argument(
        "--init-stride", type=float, default=1.5, help="initial mean stride; 1.5 keeps all 10 levels (NFE 10, the paper's c = 10)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the adaptor's initial weights")


def _add_supervised(p: argparse.ArgumentParser, iterations: int, batch: int, lr: float, lr_help: str, every: tuple[int, int]) -> None:
    """The options BC and distillation share: the dataset, the run's length, AdamW, the EMA, saving."""
    p.add_argument("--dataset", type=Path, required=True, help="robomimic-layout HDF5 demonstrations")
    p.add_argument("--out", type=Path, required=True, help="checkpoint directory; rerun with the same --out to resume")
    p.add_argument("--iterations", type=int, default=iterations, help=f"gradient steps (default {iterations})")
    p.add_argument("--batch-size", type=int, default=batch, help=f"batch size (default {batch})")
    p.add_argument("--lr", type=float, default=lr, help=f"{lr_help} (default {lr:g})")
    p.add_argument("--lr-min", type=float, default=1e-5, help="final (minimum) learning rate (default 1e-5)")
    p.add_argument("--weight-decay", type=float, default=1e-6, help="AdamW weight decay (default 1e-6)")
    p.add_argument("--ema-decay", type=float, default=0.999, help="EMA decay of the shipped weights (default 0.999)")
    p.add_argument("--checkpoint-every", type=int, default=every[0], help=f"iterations between checkpoints (default {every[0]})")
    p.add_argument("--log-every", type=int, default=every[1], help=f"iterations between log.csv rows (default {every[1]})")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--device", default="auto", help="'auto' (CUDA when available), 'cpu' or 'cuda[:N]'")


def _add_bc(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bc", help="behaviour cloning of the base diffusion policy (resumable)")
    p.add_argument("--task", required=True, choices=sorted(TASKS), help="task the dataset is for")
    _add_supervised(p, 60_000, 256, 3e-4, "peak learning rate, cosine-decayed", (5000, 200))
    p.add_argument("--ema-start", type=int, default=1000, help="iteration at which the EMA starts (default 1000)")
    p.add_argument("--hidden-dim", type=int, default=512, help="width of the residual MLP (default 512)")
    p.add_argument("--num-blocks", type=int, default=1, help="residual blocks of two layers (default 1, as DPPO)")
    p.add_argument(
        "--raw-quats", action="store_true", help="keep quaternion observations as the simulator signs them (default: canonical sign)"
    )


def _add_distill(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "distill",
        help="consistency-policy distillation of a diffusion policy (the CP baseline; resumable)",
        description="Trains a student that jumps between noise levels in one evaluation (DSM + CTM under the pseudo-Huber "
        "distance), starting from the teacher's weights; sample the result with --sampler cp:K. Defaults are the paper's "
        "table but for the length (the paper: 1500 epochs).",
    )
    p.add_argument("--teacher", type=Path, required=True, help="the diffusion policy to distil (the paper: the DPPO-fine-tuned one)")
    _add_supervised(p, 3000, 512, 1e-4, "peak learning rate of each cosine cycle", (500, 50))
    p.add_argument("--warmup", type=int, default=100, help="warm-up iterations of each cycle (default 100)")
    p.add_argument("--cycle", type=int, default=0, help="iterations per cosine cycle; 0 = one cycle over the run (default)")
    p.add_argument("--w-dsm", type=float, default=1.0, help="weight of the DSM loss (default 1)")
    p.add_argument("--w-ctm", type=float, default=1.0, help="weight of the CTM loss (default 1)")
    p.add_argument("--huber-c", type=float, default=0.0, help="pseudo-Huber constant; 0 = 0.00054 * sqrt(chunk size) (default)")


def _add_criticality(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "criticality",
        help="the paper's empirical study: perturbed-return Monte Carlo, a return predictor, and D3P's NFE beside it (resumable)",
        description="Runs the expert with one Gaussian-perturbed action per episode, fits D_phi(o, a) to the return after the "
        "perturbation, and (with --d3p) plots D_phi and the D3P policy's NFE along the same episodes. Rerun to resume.",
    )
    p.add_argument("--expert", type=Path, required=True, help="the expert policy (a diffusion policy with > 90%% success)")
    p.add_argument("--out", type=Path, required=True, help="results directory (episodes.jsonl, predictor, summary.json, figure)")
    p.add_argument("--d3p", type=Path, default=None, help="a D3P checkpoint of the same task: plot its NFE beside D_phi")
    p.add_argument("--episodes", type=int, default=1000, help="Monte-Carlo episodes, one perturbed action each (default 1000)")
    p.add_argument("--sampler", default="fixed:10", help="the expert's sampler (default fixed:10)")
    p.add_argument("--noise-std", type=float, default=0.1, help="std of the action perturbation (default 0.1, the paper's)")
    p.add_argument("--gamma", type=float, default=0.99, help="discount of the perturbed return (default 0.99, the paper's)")
    p.add_argument("--epochs", type=int, default=300, help="epochs of the predictor's fit (default 300)")
    p.add_argument("--workers", type=int, default=2, help="parallel environment processes (default 2)")
    p.add_argument("--seed", type=int, default=300_000, help="seed of the first episode (default 300000)")
    p.add_argument(
        "--paired",
        action="store_true",
        help="also run every seed without its perturbation (twice the episodes): the summary then gives the return and success each slip cost",
    )


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="roll a checkpoint out in parallel environments")
    p.add_argument("--checkpoint", type=Path, required=True, help="checkpoint directory")
    p.add_argument("--out", type=Path, default=None, help="results directory (default <checkpoint>/eval)")
    p.add_argument(
        "--sampler",
        action="append",
        default=None,
        help="'fixed:K' (K in 1..10), 'd3p' (a checkpoint with an adaptor) or 'cp:K' (a consistency student); "
        "repeat for several (default fixed:10)",
    )
    p.add_argument("--episodes", type=int, default=50, help="episodes per sampler (default 50)")
    p.add_argument("--workers", type=int, default=2, help="parallel environment processes (default 2)")
    p.add_argument("--seed", type=int, default=100_000, help="seed of the first episode (default 100000)")
    p.add_argument("--horizon", type=int, default=None, help="episode length (default: the task's horizon)")
    p.add_argument("--device", default="cpu", help="device for the policy in each worker (default cpu)")


def _add_rl(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rl",
        help="DPPO fine-tuning and D3P joint training from a BC checkpoint (resumable)",
        description="Runs the paper's three stages (mode d3p) or fixed-step DPPO (mode dppo) with the task's preset. "
        "Rerunning the same command after an interruption continues from the last checkpoint.",
    )
    p.add_argument("--task", choices=sorted(TASKS), required=True)
    p.add_argument("--checkpoint", type=Path, required=True, help="the base policy (a BC checkpoint)")
    p.add_argument("--out", type=Path, required=True, help="checkpoint directory to write (and resume from)")
    p.add_argument("--mode", choices=["d3p", "dppo"], default="d3p")
    p.add_argument("--iterations", type=int, default=None, help="total iterations (default: the preset's)")
    p.add_argument("--n-envs", type=int, default=None, help="parallel environments (default 16)")
    p.add_argument("--env-workers", type=int, default=None, help="environment workers (default 2)")
    p.add_argument(
        "--env-backend",
        choices=["processes", "ray"],
        default=None,
        help="where the environment workers run: processes on this machine (default), or Ray actors (a local Ray unless --ray-address)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="a running Ray cluster (ray start --head) for the environment workers; implies --env-backend ray",
    )
    p.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    p.add_argument("--horizon", type=int, default=None, help="episode length in env steps (default: the task's)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="any RLConfig field, e.g. --set beta=0.1 --set adaptor_clip=0.02 (JSON values)",
    )


def _add_trace(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trace", help="one episode: NFE of every chunk with the task phase marked (JSON + PNG)")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="directory for trace.json and nfe_along_episode.png")
    p.add_argument("--sampler", default="d3p", help="'d3p' or 'fixed:K' (default d3p)")
    p.add_argument("--seed", type=int, default=100_000, help="episode seed (default 100000, the first evaluation episode)")
    p.add_argument("--horizon", type=int, default=None)


def rl_config_from_args(args: argparse.Namespace):
    from .rl.config import RLConfig, preset

    overrides: dict = {"mode": args.mode}
    for name in ("iterations", "n_envs", "env_workers", "seed", "horizon"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    fields = RLConfig.__dataclass_fields__
    hints = typing.get_type_hints(RLConfig)
    for item in args.set:
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in fields or key in ("task", "mode"):
            raise UsageError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(set(fields) - {'task', 'mode'}))}")
        overrides[key] = typed_value(key, raw, hints[key])
    try:
        return preset(args.task, **overrides)
    except (TypeError, ValueError) as e:
        raise UsageError(str(e)) from None


def typed_value(name: str, raw: str, hint: Any) -> Any:
    """``raw`` as RLConfig's field ``name`` of type ``hint``: JSON (``0.5``, ``true``, ``null``,
    ``[64, 64]``), or a bare word for a string field, validated by pydantic against the field's
    type in strict mode (no 1 for true, no 2.5 for an integer)."""
    from pydantic import TypeAdapter, ValidationError

    adapter: TypeAdapter[Any] = TypeAdapter(hint)
    try:
        return adapter.validate_json(raw, strict=True)
    except ValidationError as e:
        error = e
    try:
        json.loads(raw)
    except json.JSONDecodeError:  # a bare word: only a string field takes it
        try:
            return adapter.validate_python(raw, strict=True)
        except ValidationError as e:
            error = e
    first = error.errors()[0]
    where = "".join(f"[{p}]" for p in first["loc"] if not isinstance(p, str))
    raise UsageError(f"--set {name}={raw}: {name}{where}: {first['msg'].lower()}, got {raw!r}")


def check_evaluate_args(checkpoint: Path, samplers: list[str]) -> None:
    """Refuse a missing checkpoint or a sampler it cannot run before any worker starts."""
    from d3p_policy import check_sampler, read_manifest

    manifest = read_manifest(checkpoint)
    for text in samplers:
        try:
            check_sampler(text, manifest)
        except ValueError as e:
            raise UsageError(f"{e} ({checkpoint})") from None


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise UsageError(f"{what} {path} does not exist" if not path.exists() else f"{what} {path} is not a file")


def resolve_device(name: str) -> str:
    from d3p_policy import resolve_device as resolve

    try:
        return resolve(name)
    except ValueError as e:
        raise UsageError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand. A usage problem (a missing file, a checkpoint that cannot do what is
    asked, a mistyped value) is one line on stderr and exit status 2, never a traceback."""
    from d3p_policy import CheckpointError

    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv else ""
    try:
        return _run(argv)
    except (UsageError, CheckpointError) as e:
        print(f"d3p-train {command}: {e}".replace("\n", " "), file=sys.stderr)
        return 2


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="d3p-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_collect(sub)
    _add_check_expert(sub)
    _add_attach_adaptor(sub)
    _add_bc(sub)
    _add_distill(sub)
    _add_criticality(sub)
    _add_evaluate(sub)
    _add_rl(sub)
    _add_trace(sub)
    args = parser.parse_args(argv)
    command = ["d3p-train", *argv]

    if args.command == "collect":
        from .collect import CollectConfig, collect

        config = CollectConfig(
            task=args.task,
            num_demos=args.num_demos,
            out=args.out,
            workers=args.workers,
            action_noise=args.action_noise,
            jitter=args.jitter,
            fault_rate=args.fault_rate,
            grasp_yaw=args.grasp_yaw,
            turn_fault_rate=args.turn_fault_rate,
            seed=args.seed,
            post_success_steps=args.post_success_steps,
        )
        try:  # the expert's settings, checked before any worker starts
            config.expert()
        except ValueError as e:
            raise UsageError(str(e).replace("ExpertConfig.", "--").replace("_", "-")) from None
        stats = collect(config)
        stats["command"] = " ".join(command)
        text = json.dumps(stats, indent=2)
        args.out.with_suffix(".stats.json").write_text(text + "\n")
        print(text)
    elif args.command == "check-expert":
        from .collect import check_expert

        result = check_expert(args.task, args.episodes, args.workers, args.action_noise, args.jitter, args.seed, args.grasp_yaw)
        result["command"] = " ".join(command)
        text = json.dumps(result, indent=2)
        print(text)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(text + "\n")
    elif args.command == "attach-adaptor":
        import torch

        from d3p_policy import load_checkpoint, read_manifest, save_checkpoint

        from .provenance import provenance

        torch.manual_seed(args.seed)
        policy = load_checkpoint(args.checkpoint).with_adaptor(args.init_stride)
        prov = provenance(command)
        prov["note"] = (
            f"UNTRAINED adaptor (initial stride {args.init_stride}) on the base policy of {args.checkpoint}: for exercising d3p mode, not a D3P result"
        )
        prov["base"] = read_manifest(args.checkpoint)["provenance"]
        save_checkpoint(policy, args.out, provenance=prov, adaptor_trained=False)
        print(f"wrote {args.out} (adaptor untrained)")
    elif args.command == "bc":
        from .bc import BCConfig, train_bc

        _require_file(args.dataset, "dataset")
        cfg = BCConfig(
            dataset=args.dataset,
            out=args.out,
            task=args.task,
            iterations=args.iterations,
            batch_size=args.batch_size,
            lr=args.lr,
            lr_min=args.lr_min,
            weight_decay=args.weight_decay,
            ema_decay=args.ema_decay,
            ema_start=args.ema_start,
            hidden_dim=args.hidden_dim,
            num_blocks=args.num_blocks,
            checkpoint_every=args.checkpoint_every,
            log_every=args.log_every,
            seed=args.seed,
            threads=args.threads,
            canonical_quats=not args.raw_quats,
            device=resolve_device(args.device),
            command=command,
        )
        print(json.dumps(train_bc(cfg), indent=2))
    elif args.command == "distill":
        from d3p_policy import read_manifest

        from .distill import DistillConfig, distill

        _require_file(args.dataset, "dataset")
        if read_manifest(args.teacher).get("network", {}).get("consistency"):
            raise UsageError(f"--teacher {args.teacher} is a consistency student; distil a diffusion policy (BC or DPPO)")
        try:
            dcfg = DistillConfig(
                teacher=args.teacher,
                dataset=args.dataset,
                out=args.out,
                iterations=args.iterations,
                batch_size=args.batch_size,
                lr=args.lr,
                lr_min=args.lr_min,
                warmup=args.warmup,
                cycle=args.cycle,
                weight_decay=args.weight_decay,
                w_dsm=args.w_dsm,
                w_ctm=args.w_ctm,
                huber_c=args.huber_c,
                ema_decay=args.ema_decay,
                checkpoint_every=args.checkpoint_every,
                log_every=args.log_every,
                seed=args.seed,
                threads=args.threads,
                device=resolve_device(args.device),
                command=command,
            )
        except ValueError as e:
            raise UsageError(str(e)) from None
        print(json.dumps(distill(dcfg), indent=2))
    elif args.command == "criticality":
        from .criticality import CriticalityConfig, run

        check_evaluate_args(args.expert, [args.sampler])
        if args.d3p is not None:
            check_evaluate_args(args.d3p, ["d3p"])
        try:
            ccfg = CriticalityConfig(
                expert=args.expert, out=args.out, episodes=args.episodes, sampler=args.sampler, noise_std=args.noise_std,
                gamma=args.gamma, workers=args.workers, seed=args.seed, epochs=args.epochs, d3p=args.d3p, paired=args.paired,
                command=command,
            )  # fmt: skip
        except ValueError as e:
            raise UsageError(str(e)) from None
        s = run(ccfg)
        print(
            json.dumps({k: s[k] for k in ("task", "episodes", "expert_success_rate", "predictor", "perturbed_return_by_phase")}, indent=2)
        )
        if "d3p" in s:
            print(json.dumps(s["d3p"], indent=2))
        print(f"wrote {args.out / 'summary.json'}")
    elif args.command == "evaluate":
        from .evaluate import EvalConfig, OutputFolderError, evaluate

        check_evaluate_args(args.checkpoint, args.sampler or ["fixed:10"])
        resolve_device(args.device)
        cfg = EvalConfig(
            checkpoint=args.checkpoint,
            out=args.out or args.checkpoint / "eval",
            samplers=args.sampler or ["fixed:10"],
            episodes=args.episodes,
            workers=args.workers,
            seed=args.seed,
            horizon=args.horizon,
            device=args.device,
            command=command,
        )
        try:
            result = evaluate(cfg)
        except OutputFolderError as e:
            raise UsageError(str(e)) from None
        for name, s in result["samplers"].items():
            print(
                f"{name:>9}: success {s['successes']}/{s['episodes']} ({s['success_rate']:.0%})  "
                f"return {s['return_mean']:.1f}±{s['return_std']:.1f}  NFE {s['nfe_mean']:.2f}±{s['nfe_std']:.2f}"
            )
        print(f"wrote {cfg.out / 'summary.json'} and {cfg.out / 'plot.png'}")
    elif args.command == "rl":
        from d3p_policy import read_manifest

        from .rl.trainer import Trainer

        cfg = rl_config_from_args(args)
        read_manifest(args.checkpoint)  # a missing or foreign checkpoint fails here, not after the envs start
        backend = args.env_backend or ("ray" if args.ray_address else "processes")
        if backend == "processes" and args.ray_address:
            raise UsageError("--ray-address needs --env-backend ray (or leave --env-backend out)")
        result = Trainer(cfg, args.checkpoint, args.out, command=command, env_backend=backend, ray_address=args.ray_address).run()
        print(json.dumps(result))
        print(f"wrote {args.out} (log: {args.out / 'log.csv'})")
    elif args.command == "trace":
        from .trace import write_trace

        check_evaluate_args(args.checkpoint, [args.sampler])
        tr = write_trace(args.checkpoint, args.out, args.sampler, args.seed, args.horizon)
        phases = ", ".join(f"{p} {v:.2f}" for p, v in tr["nfe_by_phase"].items())
        print(f"{tr['task']} {tr['sampler']} seed {tr['seed']}: success {tr['success']}, NFE {tr['nfe_mean']:.2f} (by phase: {phases})")
        print(f"wrote {args.out / 'trace.json'} and {args.out / 'nfe_along_episode.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
