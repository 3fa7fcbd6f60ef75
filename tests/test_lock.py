"""The installed environment is the locked one: ``make install`` (and CI, and the Docker image)
install with requirements.lock as a constraints file, so every third-party package has its locked
version, and no third-party package is installed that the lock does not list."""

from __future__ import annotations

import re
import sysconfig
from importlib import metadata
from pathlib import Path

LOCK = Path(__file__).resolve().parent.parent / "requirements.lock"
# Not in the lock: this repository's packages, torch (pinned by the Makefile; its CPU or CUDA build
# is the machine's) and the installers a virtual environment starts with.
UNLOCKED = {"torch", "pip", "setuptools", "wheel"}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def locked() -> dict[str, str]:
    pins = {}
    for line in LOCK.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep, f"requirements.lock: {line!r} is not NAME==VERSION"
            pins[_norm(name)] = version.split(";")[0].strip()
    return pins


def test_every_installed_package_has_its_locked_version() -> None:
    pins = locked()
    wrong, unlocked = [], []
    # What pip installed into this environment: not whatever else is on sys.path (Ray, once
    # imported, puts its bundled copies of psutil and colorama there).
    site = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
    for dist in metadata.distributions(path=site):
        name = _norm(dist.metadata["Name"])
        if name.startswith("d3p-") or name in UNLOCKED:
            continue
        if name not in pins:
            unlocked.append(f"{name}=={dist.version}")
        elif dist.version != pins[name]:
            wrong.append(f"{name}: installed {dist.version}, locked {pins[name]}")
    assert not wrong, f"installed versions differ from requirements.lock (run `make install`): {wrong}"
    assert not unlocked, f"installed but not in requirements.lock (run `make lock`): {unlocked}"


def test_lock_pins_what_the_issue_fixes() -> None:
    pins = locked()
    assert pins["mujoco"] == "3.3.7" and pins["robosuite"] == "1.5.2"
    assert pins["protobuf"].startswith("6."), "tritonclient needs protobuf < 7; the stubs are generated for 6.31+"
