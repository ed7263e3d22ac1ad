"""The compute device, chosen in one place: ``auto`` (a GPU when torch sees one), ``cpu`` or ``cuda[:N]``."""
from __future__ import annotations

from .errors import InputError

__all__ = ["resolve_device", "torch_device", "frames_per_batch"]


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


# Stage-1 memory per frame and pixel of a batch (rasteriser buffers, their gradients and the loss maps), measured
# with torch.cuda.max_memory_allocated on CesiumMan at 256 and 512 px (benchmarks/scaling.py), with headroom.
BATCH_BYTES_PER_PIXEL = 160
BATCH_GPU_BUDGET = 8 * 2 ** 30
CPU_BATCH_FRAMES = 16


def frames_per_batch(requested: int, n_frames: int, device, pixels: int) -> int:
    """Frames per stage-1 batch: ``requested`` when > 0; else (auto) every frame in one batch on a GPU while the
    estimate fits min(8 GiB, 40 % of free memory), and 16 on the CPU.

    On a GPU a stage-1 iteration costs about the same time per batch whatever its size (it is launch-bound), so
    one batch of all frames is the fast choice; gradients of batches add up to the one-batch gradient either way.
    """
    n_frames = max(1, int(n_frames))
    if int(requested) > 0:
        return min(int(requested), n_frames)
    dev = torch_device(device)
    if dev.type != "cuda":
        return min(CPU_BATCH_FRAMES, n_frames)
    import torch

    return frames_that_fit(torch.cuda.mem_get_info(dev)[0], int(pixels), n_frames)


def frames_that_fit(free_bytes: float, pixels: int, n_frames: int) -> int:
    """Frames of ``pixels`` each whose stage-1 batch fits min(8 GiB, 40 % of ``free_bytes``) (at least 1)."""
    budget = min(BATCH_GPU_BUDGET, 0.4 * float(free_bytes))
    fit = int(budget // max(1, BATCH_BYTES_PER_PIXEL * int(pixels)))
    return max(1, min(int(n_frames), fit))
