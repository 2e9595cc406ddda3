"""Device and thread selection, done inside the process that computes.

Workers fork work-horses; CUDA must never be initialised in the parent, so nothing
here runs at import time: callers ask for a device when a job starts.
"""

from __future__ import annotations

import torch


def select_device(name: str = "cpu") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but CUDA is not available on this machine")
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"unsupported device {name!r}; use 'cpu', 'cuda', 'cuda:N' or 'auto'")
    return dev


def set_threads(n: int | None) -> None:
    if n is not None:
        torch.set_num_threads(n)
