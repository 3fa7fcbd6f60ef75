"""The sampler modes, in one table that every package reads: the server's frontend and engine, the
policy package's samplers (``d3p_policy``), the SDK and the codec. Plain Python: no torch, no
protobuf, so a frontend or a robot's control computer can import it.

A mode is how a request's denoising chain picks its levels:

=========  ====  =====================================================================  ==========
name       enum  the chain                                                               fits
=========  ====  =====================================================================  ==========
d3p        1     the adaptor picks each stride                                          an adaptor
fixed      2     K evenly spaced levels (the fixed-K DDIM baseline)                     any policy
cp         3     K jumps of a consistency student along the same grid                   a student
falcon     4     continues from a partly denoised chunk of the stream's earlier chains  a stream
=========  ====  =====================================================================  ==========

The enum numbers are ``d3p.v1.Mode``'s (0, ``MODE_UNSPECIFIED``, is "the policy's default").
Adding a mode: a row here, its enum in ``policy.proto``, its sampler in ``d3p_policy`` and, if it
keeps state between steps, its hooks in the server's ``engine/modes.py``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Mode:
    name: str
    enum: int  # d3p.v1.Mode
    takes_steps: bool  # K is the request's: 'fixed' and 'cp'
    default_steps: str  # what steps = 0 means: "all" levels, or "one" jump
    needs_stream: bool  # continues from the stream's earlier chains: StreamAct and the openpi websocket only
    bounded: bool  # min_nfe / max_nfe apply
    summary: str


MODES: dict[str, Mode] = {
    m.name: m
    for m in (
        Mode("d3p", 1, False, "all", False, True, "the adaptor picks each stride"),
        Mode("fixed", 2, True, "all", False, True, "K evenly spaced levels"),
        Mode("cp", 3, True, "one", False, True, "K jumps of a consistency student"),
        Mode("falcon", 4, False, "all", True, False, "continues from the stream's earlier chains"),
    )
}
NAMES = tuple(MODES)  # ("d3p", "fixed", "cp", "falcon")
BY_ENUM: dict[int, str] = {0: "", **{m.enum: m.name for m in MODES.values()}}  # 0 = the policy's default
ENUMS: dict[str, int] = {name: enum for enum, name in BY_ENUM.items()}


def listed() -> str:
    """The mode names as an error message lists them: 'd3p', 'fixed', 'cp' or 'falcon'."""
    quoted = [repr(n) for n in NAMES]
    return ", ".join(quoted[:-1]) + f" or {quoted[-1]}"


def default_mode(has_adaptor: bool, consistency: bool) -> str:
    """The mode a request that names none gets: d3p with an adaptor, cp for a student, else fixed."""
    return "d3p" if has_adaptor else "cp" if consistency else "fixed"


def default_steps(mode: str, num_levels: int) -> int:
    """K when a request leaves steps at 0: every level, or one jump for 'cp'."""
    return 1 if MODES[mode].default_steps == "one" else num_levels


def misfit(mode: str, has_adaptor: bool, consistency: bool) -> str:
    """Why a policy cannot run ``mode`` ("" if it can). The one rule of which mode fits which
    checkpoint: 'd3p' needs an adaptor, 'cp' a consistency student, and a student runs only 'cp'
    (its network reads the level it jumps to, so a one-level chain or Falcon's reuse means nothing)."""
    if mode not in MODES:
        return f"unknown mode {mode!r}; the modes are {listed()}"
    if consistency and mode != "cp":
        return "this policy is a consistency student: it runs only mode 'cp' (sampler 'cp:K')"
    if mode == "cp" and not consistency:
        return "mode 'cp' needs a consistency student (d3p-train distill); use mode 'fixed' or 'd3p'"
    if mode == "d3p" and not has_adaptor:
        return "mode 'd3p' needs a checkpoint with an adaptor; this one has none (use mode 'fixed')"
    return ""
