"""``d3p-train``'s command line comes from the configuration dataclasses: every command a result
was made with, and every command the README and docs show, still parses to what it meant."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from d3p_training.cli import COMMANDS, parse

ROOT = Path(__file__).resolve().parent.parent
# RL runs made before the presets took their current values (the rollout's scale and ζ1 changed
# since, docs/results-notes.md): their command now builds today's preset, and only in these fields.
OLDER_PRESETS = {
    "can-d3p",
    "can-d3p-seed1",
    "can-d3p/stage1",
    "lift-d3p",
    "lift-dppo",
    "square-d3p",
    "square-d3p-long",
    "square-d3p/stage1",
}
PRESET_FIELDS_SINCE = {"episodes_per_iteration", "batch_size", "adaptor_batch_size", "zeta1"}


def _manifests() -> list[tuple[str, dict]]:
    out = []
    for path in sorted((ROOT / "checkpoints").glob("**/manifest.json")):
        prov = json.loads(path.read_text())["provenance"]
        command = prov.get("command")
        argv = shlex.split(command) if isinstance(command, str) else list(command or [])
        if argv[:1] == ["d3p-train"]:
            out.append((str(path.parent.relative_to(ROOT / "checkpoints")), {**prov, "argv": argv[1:]}))
    return out


def test_every_committed_run_command_parses_to_its_configuration() -> None:
    runs = _manifests()
    assert len(runs) >= 30, len(runs)
    rl = 0
    for name, prov in runs:
        cfg = parse(prov["argv"])
        assert cfg.command == ["d3p-train", *prov["argv"]]
        if prov["argv"][0] != "rl":
            continue
        rl += 1
        recorded = prov["rl_config"]
        differ = {k for k, v in cfg.config.to_dict().items() if recorded.get(k, v) != v}
        assert differ <= (PRESET_FIELDS_SINCE if name in OLDER_PRESETS else set()), (name, differ)
    assert rl >= 20, rl


def _doc_commands() -> list[tuple[str, list[str]]]:
    """The ``d3p-train`` command lines of the README and docs (code blocks, fenced or indented),
    continuation lines joined; lines with shell variables or placeholders are skipped."""
    found = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for line in path.read_text().replace("\\\n", " ").splitlines():
            line = line.split(" #")[0].strip().removeprefix("nohup ")
            line = re.split(r"\s(?:>|&&|\|)\s", line)[0].rstrip("& ")
            if line.startswith("d3p-train ") and not re.search(r"[$…<>`]|\.\.\.", line):
                found.append((path.name, shlex.split(line)[1:]))
    return found


def test_every_documented_command_parses() -> None:
    commands = _doc_commands()
    assert len(commands) >= 10, commands
    for where, argv in commands:
        if argv[0] in ("-h", "--help") or "--help" in argv:
            continue
        assert argv[0] in COMMANDS, (where, argv)
        parse(argv)  # raises UsageError naming the problem


def test_help_lists_each_flag_with_its_docstring() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "d3p_training.cli", "rl", "--task", "square", "--help"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert "weight of the success term of eq. 5 (default: 0.06)" in text  # Square's preset, not RLConfig's 0.2
    assert "--checkpoint PATH" in text and "the base policy (a BC checkpoint)" in text
    r = subprocess.run([sys.executable, "-m", "d3p_training.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and all(name in r.stdout for name in COMMANDS), r.stdout
    assert "torch" not in subprocess.run(
        [sys.executable, "-c", "import sys; from d3p_training.cli import main; main(['--help']); print(*sys.modules)"],
        capture_output=True, text=True, timeout=60,
    ).stdout.split()  # fmt: skip


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["evaluate", "--checkpoint", "c", "--episodes", "x"], "Error parsing --episodes: invalid literal for int() with base 10: 'x'"),
     (["evaluate", "--episodes", "1"], "Missing from d3p-train evaluate: --checkpoint PATH checkpoint directory (required)")],
)  # fmt: skip
def test_parse_errors_are_one_line_in_both_of_tyros_formats(argv: list[str], message: str) -> None:
    """tyro draws a box when stdout takes UTF-8 and plain rules otherwise; both come out as one line."""
    for encoding in ("utf-8", "ascii"):
        r = subprocess.run(
            [sys.executable, "-m", "d3p_training.cli", *argv], capture_output=True, timeout=60, env={"PYTHONIOENCODING": encoding}
        )
        err = r.stderr.decode()
        assert r.returncode == 2 and err == f"d3p-train {argv[0]}: {message}\n", (encoding, err)
