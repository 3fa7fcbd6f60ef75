"""Device names as users type them ('auto', 'cpu', 'cuda', 'cuda:N'), checked against this machine."""

from __future__ import annotations

import torch


def resolve_device(name: str) -> str:
    """'auto' → 'cuda' when a GPU is visible, else 'cpu'. Any other name is checked: a CUDA device
    on a build or machine without it raises ValueError naming what is available."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"device {name!r} is not a device name ('auto', 'cpu', 'cuda' or 'cuda:N'): {e}") from None
    if dev.type == "cpu":
        return name
    if dev.type != "cuda":
        raise ValueError(f"device {name!r}: only 'auto', 'cpu', 'cuda' and 'cuda:N' are supported")
    if not torch.cuda.is_available():
        raise ValueError(f"device {name!r} is not available: this machine or torch build has no CUDA device (use 'cpu' or 'auto')")
    count = torch.cuda.device_count()
    if dev.index is not None and dev.index >= count:
        raise ValueError(f"device {name!r} is not available: {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    return name
