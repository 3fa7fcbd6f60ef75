"""Where a checkpoint or result came from: command, git revision, wall time, machine."""

from __future__ import annotations

import datetime as dt
import os
import platform
import subprocess
import sys
from typing import Any


def git_revision() -> str:
    """The checkout's commit (with '-dirty' when it has uncommitted changes), or 'unknown'."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True, text=True, timeout=5
        )
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def provenance(command: list[str] | None, wall_time_s: float | None = None, revision: str | None = None) -> dict[str, Any]:
    """``revision``: the checkout's commit when the run started (a long run read at save time would
    name a commit made while it ran, not the code it ran); read now when None."""
    import torch

    return {
        "command": " ".join(command) if command else " ".join(sys.argv),
        "git_revision": revision or git_revision(),
        "wall_time_s": None if wall_time_s is None else round(wall_time_s, 1),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
        },
    }
