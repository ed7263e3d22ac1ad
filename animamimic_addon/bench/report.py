"""What every benchmark records and how it hands results back: machine info, CUDA sync, JSON out."""
from __future__ import annotations

import json
import os
import platform


def machine(device, **extra) -> dict:
    """Platform, Python, CPUs (and affinity/load where known), torch and its threads, the device, the GPU."""
    import torch

    device = str(device)
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "device": device}
    try:
        info["affinity_cpus"] = len(os.sched_getaffinity(0))
        info["loadavg"] = os.getloadavg()
    except (AttributeError, OSError):
        pass
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    info.update(extra)
    return info


def sync(device) -> None:
    """Wait for queued CUDA work (timings); no-op on CPU."""
    if str(device).startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def emit(result: dict, out: str | None, indent: int = 2) -> dict:
    """Print ``result`` as JSON and, when ``out`` is given, write it there atomically; returns it."""
    text = json.dumps(result, indent=indent)
    print(text)
    if out:
        from ..io.atomic import atomic_write_text

        atomic_write_text(out, text + "\n")
    return result
