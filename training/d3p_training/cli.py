"""``d3p-train``: demonstrations, behaviour cloning, RL, baselines and evaluation from one command.

d3p-train collect  --task lift --num-demos 100 --out data/lift.hdf5
d3p-train bc       --task lift --dataset data/lift.hdf5 --out checkpoints/lift-bc
d3p-train evaluate --checkpoint checkpoints/lift-bc --sampler fixed:10 --sampler fixed:1
d3p-train rl       --task lift --checkpoint checkpoints/lift-bc --out checkpoints/lift-d3p
d3p-train rl       --task lift --checkpoint checkpoints/lift-bc --out checkpoints/lift-dppo --mode dppo

Each command's flags are its configuration dataclass (``configs.py``; RL's is ``rl.config.RLConfig``),
read by tyro: ``d3p-train COMMAND --help`` lists them with their docstrings and defaults.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import re
import sys
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import tyro

from .configs import (
    AttachAdaptorConfig,
    BCConfig,
    CheckExpertConfig,
    CollectConfig,
    CriticalityConfig,
    DistillConfig,
    EvalConfig,
    RLCommand,
    TraceConfig,
)
from .rl.config import RLConfig


class UsageError(Exception):
    """A command that cannot run as given: ``main`` prints it as one line and exits 2."""


# --- the commands: each takes its parsed configuration ---------------------------------------------
def _collect(cfg: CollectConfig) -> None:
    from .collect import collect, expert_settings

    try:  # the expert's settings, checked before any worker starts
        expert_settings(cfg)
    except ValueError as e:
        raise UsageError(str(e).replace("ExpertConfig.", "--").replace("_", "-")) from None
    stats = collect(cfg)
    stats["command"] = " ".join(_command(cfg))
    text = json.dumps(stats, indent=2)
    cfg.out.with_suffix(".stats.json").write_text(text + "\n")
    print(text)


def _check_expert(cfg: CheckExpertConfig) -> None:
    from .collect import check_expert

    result = check_expert(cfg)
    result["command"] = " ".join(_command(cfg))
    text = json.dumps(result, indent=2)
    print(text)
    if cfg.out:
        cfg.out.parent.mkdir(parents=True, exist_ok=True)
        cfg.out.write_text(text + "\n")


def _attach_adaptor(cfg: AttachAdaptorConfig) -> None:
    import torch

    from d3p_policy import load_checkpoint, read_manifest, save_checkpoint

    from .provenance import provenance

    torch.manual_seed(cfg.seed)
    policy = load_checkpoint(cfg.checkpoint).with_adaptor(cfg.init_stride)
    prov = provenance(_command(cfg))
    prov["note"] = (
        f"UNTRAINED adaptor (initial stride {cfg.init_stride}) on the base policy of {cfg.checkpoint}: for exercising d3p mode, not a D3P result"
    )
    prov["base"] = read_manifest(cfg.checkpoint)["provenance"]
    save_checkpoint(policy, cfg.out, provenance=prov, adaptor_trained=False)
    print(f"wrote {cfg.out} (adaptor untrained)")


def _bc(cfg: BCConfig) -> None:
    from .bc import train_bc

    _require_file(cfg.dataset, "dataset")
    _check_device(cfg.device)
    print(json.dumps(train_bc(cfg), indent=2))


def _distill(cfg: DistillConfig) -> None:
    from d3p_policy import read_manifest

    from .distill import distill

    _require_file(cfg.dataset, "dataset")
    if read_manifest(cfg.teacher).get("network", {}).get("consistency"):
        raise UsageError(f"--teacher {cfg.teacher} is a consistency student; distil a diffusion policy (BC or DPPO)")
    _check_device(cfg.device)
    print(json.dumps(distill(cfg), indent=2))


def _criticality(cfg: CriticalityConfig) -> None:
    from .criticality import EpisodeSourceError, run

    _check_samplers(cfg.expert, [cfg.sampler])
    if cfg.d3p is not None:
        _check_samplers(cfg.d3p, ["d3p"])
    try:
        s = run(cfg)  # an unusable --episodes-from is refused before anything runs
    except EpisodeSourceError as e:
        raise UsageError(str(e)) from None
    print(json.dumps({k: s[k] for k in ("task", "episodes", "expert_success_rate", "predictor", "perturbed_return_by_phase")}, indent=2))
    if "d3p" in s:
        print(json.dumps(s["d3p"], indent=2))
    print(f"wrote {cfg.out / 'summary.json'}")


def _evaluate(cfg: EvalConfig) -> None:
    from .evaluate import OutputFolderError, evaluate

    _check_samplers(cfg.checkpoint, cfg.samplers)
    _check_device(cfg.device)
    try:
        result = evaluate(cfg)
    except OutputFolderError as e:
        raise UsageError(str(e)) from None
    for name, s in result["samplers"].items():
        print(
            f"{name:>9}: success {s['successes']}/{s['episodes']} ({s['success_rate']:.0%})  "
            f"return {s['return_mean']:.1f}±{s['return_std']:.1f}  NFE {s['nfe_mean']:.2f}±{s['nfe_std']:.2f}"
        )
    print(f"wrote {cfg.results / 'summary.json'} and {cfg.results / 'plot.png'}")


def _rl(cmd: RLCommand) -> None:
    from d3p_policy import read_manifest

    from .rl.trainer import STOPPED_BY_SIGNAL, Trainer

    read_manifest(cmd.checkpoint)  # a missing or foreign checkpoint fails here, not after the envs start
    backend = _value(cmd.backend)
    trainer = Trainer(cmd.config, cmd.checkpoint, cmd.out, command=_command(cmd), env_backend=backend, ray_address=cmd.ray_address)
    result = trainer.run()
    print(json.dumps(result))
    print(f"wrote {cmd.out} (log: {cmd.out / 'log.csv'})")
    if result.get("interrupted"):
        # not 0, so that a pipeline (set -e) stops here instead of going on to its next step
        print(f"stopped by SIGTERM after iteration {result['iterations']}, saved; rerun the same command to go on", file=sys.stderr)
        raise SystemExit(STOPPED_BY_SIGNAL)


def _trace(cfg: TraceConfig) -> None:
    from .trace import write_trace

    _check_samplers(cfg.checkpoint, [cfg.sampler])
    tr = write_trace(cfg.checkpoint, cfg.out, cfg.sampler, cfg.seed, cfg.horizon)
    phases = ", ".join(f"{p} {v:.2f}" for p, v in tr["nfe_by_phase"].items())
    print(f"{tr['task']} {tr['sampler']} seed {tr['seed']}: success {tr['success']}, NFE {tr['nfe_mean']:.2f} (by phase: {phases})")
    print(f"wrote {cfg.out / 'trace.json'} and {cfg.out / 'nfe_along_episode.png'}")


COMMANDS: dict[str, tuple[type, Callable[[Any], None]]] = {
    "collect": (CollectConfig, _collect),
    "check-expert": (CheckExpertConfig, _check_expert),
    "attach-adaptor": (AttachAdaptorConfig, _attach_adaptor),
    "bc": (BCConfig, _bc),
    "distill": (DistillConfig, _distill),
    "criticality": (CriticalityConfig, _criticality),
    "evaluate": (EvalConfig, _evaluate),
    "rl": (RLCommand, _rl),
    "trace": (TraceConfig, _trace),
}


# --- checks that need more than the configuration --------------------------------------------------
def _check_samplers(checkpoint: Path, samplers: list[str]) -> None:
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


def _check_device(name: str) -> None:
    from d3p_policy import resolve_device

    _value(lambda: resolve_device(name))


def _value(f: Callable[[], Any]) -> Any:
    try:
        return f()
    except ValueError as e:
        raise UsageError(str(e)) from None


def _command(cfg: Any) -> list[str]:
    return list(getattr(cfg, "command", []))


# --- parsing ----------------------------------------------------------------------------------------
def parse(argv: list[str]) -> Any:
    """The configuration of ``d3p-train ARGV``: a ``configs`` dataclass, its ``command`` the argv."""
    name, args = argv[0], argv[1:]
    cls = COMMANDS[name][0]
    default = None
    if cls is RLCommand:
        args = legacy_set_flags(args)
        task = _flag_value(args, "--task")
        if task is None and not {"-h", "--help"} & set(args):
            raise UsageError("--task is required (the preset's defaults depend on it)")
        rl = _value(lambda: _preset(task)) if task is not None else _bare_rl_config()
        default = RLCommand(checkpoint=tyro.MISSING, out=tyro.MISSING, config=rl)
    cfg = _tyro(cls, args, f"d3p-train {name}", default)
    return dataclasses.replace(cfg, command=["d3p-train", *argv])


def _preset(task: str) -> RLConfig:
    from .rl.config import preset

    return preset(task)


def _bare_rl_config() -> RLConfig:
    """RLConfig's own defaults, for ``--help`` without ``--task`` (no preset to show)."""
    cfg = RLConfig(task="lift")
    cfg.task = tyro.MISSING
    return cfg


def _flag_value(args: list[str], flag: str) -> str | None:
    for i, a in enumerate(args):
        if a == flag and i + 1 < len(args):
            return args[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def legacy_set_flags(args: list[str]) -> list[str]:
    """``--set FIELD=VALUE`` (JSON values, as earlier versions took and the committed runs'
    provenance records) as RLConfig's own flags: ``--set critic_hidden=[64, 64]`` is
    ``--critic-hidden 64 64``, ``--set stage1_max_iterations=null`` is ``--stage1-max-iterations
    None``, ``--set bootstrap_at_horizon=true`` is ``--bootstrap-at-horizon``. tyro then checks
    the value against the field's type."""
    fields = {f.name for f in dataclasses.fields(RLConfig)} - {"task", "mode"}
    hints = typing.get_type_hints(RLConfig)
    out: list[str] = []
    it = iter(args)
    for a in it:
        if a != "--set" and not a.startswith("--set="):
            out.append(a)
            continue
        item = a[len("--set=") :] if a.startswith("--set=") else next(it, "")
        key, sep, raw = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in fields:
            raise UsageError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
        flag = "--" + key.replace("_", "-")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw  # a bare word, for a string field
        if hints[key] is bool:
            if not isinstance(value, bool):
                raise UsageError(f"--set {item}: {key} takes true or false, got {raw!r}")
            out.append(flag if value else f"--no-{key.replace('_', '-')}")
        elif isinstance(value, list):
            out += [flag, *(json.dumps(v) if not isinstance(v, str) else v for v in value)]
        else:
            out += [flag, "None" if value is None else raw]
    return out


def _tyro(cls: type, args: list[str], prog: str, default: Any) -> Any:
    """tyro's parse, its errors as one line: tyro prints an error as a boxed panel on stderr and
    exits 2; a usage error here is one line, so the panel's message is taken out of the box."""
    err = io.StringIO()
    old = os.environ.get("COLUMNS")
    if not {"-h", "--help"} & set(args):
        os.environ["COLUMNS"] = "400"  # an error's panel: one line per line of its message
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(cls, args=args, prog=prog, default=default, config=(tyro.conf.OmitArgPrefixes,))
    except SystemExit as e:
        if e.code not in (0, None):
            raise UsageError(_panel_message(err.getvalue())) from None
        sys.stderr.write(err.getvalue())
        raise
    except ValueError as e:  # a configuration's own check (__post_init__)
        raise UsageError(str(e)) from None
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def _panel_message(text: str) -> str:
    """The message of a tyro error panel, without its title, frame and help: tyro draws the panel
    as a box ('╭─ Value error ─╮', '│ Error parsing --x: ... │', '│ ─── │') when stdout takes
    UTF-8, else as a title line over a rule of '-'; the message runs to the next rule."""
    lines = re.sub(r"\x1b\[[0-9;]*m", "", text).strip("\n").splitlines()

    def rule(line: str) -> bool:
        return bool(line) and set(line) <= set("─-")

    if lines and lines[0].lstrip().startswith("╭"):
        body = [line.strip().strip("│╰╯").strip() for line in lines[1:]]
    else:
        body = [line.strip() for line in lines]
        first_rule = next((i for i, line in enumerate(body) if rule(line)), -1)
        body = body[first_rule + 1 :]
    message = []
    for line in body:
        if rule(line):
            break
        if line:
            message.append(line)
    return " ".join(message) or " ".join(text.split())


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = [f"  {name:<{width}}  {(cls.__doc__ or '').splitlines()[0]}" for name, (cls, _) in COMMANDS.items()]
    return "\n".join(["usage: d3p-train COMMAND [FLAGS]   (d3p-train COMMAND --help for its flags)", "", *rows, "", __doc__.strip()])


def main(argv: list[str] | None = None) -> int:
    """Run one command. A usage problem (a missing file, a checkpoint that cannot do what is
    asked, a mistyped value) is one line on stderr and exit status 2, never a traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    name = argv[0] if argv else ""
    if name in ("-h", "--help"):
        print(_usage())
        return 0
    try:
        if name not in COMMANDS:
            raise UsageError(f"{'unknown command ' + repr(name) if name else 'no command'}: expected one of {', '.join(COMMANDS)}")
        cfg = parse(argv)
        COMMANDS[name][1](cfg)
        return 0
    except Exception as e:
        from d3p_policy import CheckpointError  # (not before: --help answers without torch)

        from .resume import ResumeMismatchError

        if not isinstance(e, UsageError | CheckpointError | ResumeMismatchError):
            raise
        print(f"d3p-train {name}: {e}".replace("\n", " ").rstrip(), file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
