"""Which device to run on: ``--device cpu|cuda|cuda:N|auto`` resolved once, with one clear line
when the choice cannot work."""
from __future__ import annotations

import functools

import torch

from .errors import StomaxError

__all__ = ["DeviceError", "resolve_device", "cuda_works"]


class DeviceError(StomaxError, ValueError):
    """A ``--device`` that this machine or this torch build cannot run."""


@functools.lru_cache(maxsize=8)
def cuda_works(index: int = 0) -> str | None:
    """``None`` if CUDA device ``index`` runs a kernel here, else why not (one phrase)."""
    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        return f"torch {torch.__version__} ({build}) sees no CUDA device"
    if index >= torch.cuda.device_count():
        return f"there are {torch.cuda.device_count()} CUDA devices (cuda:0 .. cuda:{torch.cuda.device_count() - 1})"
    try:
        x = torch.ones(2, device=f"cuda:{index}")
        (x + x).sum().item()
    except Exception as exc:  # noqa: BLE001 - a broken driver / arch mismatch: reported, not raised
        return f"a first CUDA kernel failed ({type(exc).__name__}: {str(exc).splitlines()[0][:160]})"
    return None


def resolve_device(spec) -> torch.device:
    """``auto``: the first CUDA device when one runs a kernel here, else the CPU; ``cpu``,
    ``cuda``, ``cuda:N`` as given, refused in one line when they cannot run."""
    text = str(spec if spec is not None else "auto").strip().lower()
    if text == "auto":
        return torch.device("cuda:0") if cuda_works(0) is None else torch.device("cpu")
    try:
        dev = torch.device(text)
    except (RuntimeError, TypeError, ValueError):
        raise DeviceError(f"--device {spec!r} is not a device; use cpu, cuda, cuda:N or auto") from None
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise DeviceError(f"--device {spec!r}: stomax runs on cpu or cuda; use cpu, cuda, cuda:N or auto")
    why = cuda_works(dev.index or 0)
    if why is not None:
        raise DeviceError(f"--device {spec}: {why}; use --device cpu, or install a CUDA build of torch "
                          "(README, \"GPU\")")
    return dev
