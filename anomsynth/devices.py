"""Devices by name: ``auto`` (every config's and command's default) is the first CUDA GPU when
there is one, else the CPU; ``cpu``, ``cuda``, ``cuda:1`` as torch names them."""

from __future__ import annotations

import torch

from anomsynth.errors import AnomsynthError

AUTO = "auto"
DEVICE_HELP = "auto: the first CUDA GPU when there is one, else the CPU (the default); or cpu, cuda, cuda:1"


def resolve_device(name: str | torch.device | None = AUTO) -> torch.device:
    """``auto`` (or None) -> cuda if available else cpu; a torch name -> that device, or a one-line
    AnomsynthError for an unknown name or CUDA asked for without a GPU."""
    if isinstance(name, torch.device):
        return name
    if name is None or str(name) == AUTO:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(str(name))
    except RuntimeError:
        raise AnomsynthError(f"unknown device {name!r}; use auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise AnomsynthError("CUDA was asked for but no GPU is available; use --device cpu (or auto)")
    return device
