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


def _cpuinfo(key: str) -> str:
    """The first ``key : value`` line's value in /proc/cpuinfo ("" where there is none, or no such file)."""
    try:
        with open("/proc/cpuinfo") as fh:
            return next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith(key)), "")
    except OSError:
        return ""


def cpu_flags() -> list[str]:
    """The ISA flags that decide which kernels run (AMX = fast bf16; AVX-512 alone = bf16 emulated; AVX2 + FMA)."""
    flags = _cpuinfo("flags").split()
    return sorted(f for f in set(flags) if f.startswith(("amx", "avx512_bf16", "avx512f", "avx2", "fma")))


def host_info() -> dict[str, object]:
    """What decides a run's float results besides its configuration: the CPU kind and the library versions.

    The math kernels round differently on AVX2 and AVX-512 hosts, so the same seed and
    configuration give the same bits only on the same kind of host; a record that says
    which host ran it tells a real reproducibility bug from a change of machine.
    """
    import platform

    return {
        "cpu": _cpuinfo("model name") or platform.processor() or platform.machine(),
        "cpu_flags": cpu_flags(),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_initialized() else None,
    }
