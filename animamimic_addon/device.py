"""The compute device, chosen in one place: ``auto`` (a GPU when torch sees one), ``cpu`` or ``cuda[:N]``."""
from __future__ import annotations

from .errors import InputError

__all__ = ["resolve_device", "torch_device"]


def resolve_device(name: str) -> str:
    """'auto' (or '') -> 'cuda' when torch sees a GPU, else 'cpu'; explicit names are checked."""
    import torch

    name = str(name)
    if name in ("", "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"device {name!r}", "CUDA is not available to torch on this machine; use cpu")
    if name != "cpu" and not name.startswith("cuda"):
        raise InputError(f"device {name!r}", "unknown device; use auto, cpu or cuda")
    return name


def torch_device(name):
    """:func:`resolve_device` as a ``torch.device`` (a torch.device passes through)."""
    import torch

    if isinstance(name, torch.device):
        return name
    return torch.device(resolve_device(name))
