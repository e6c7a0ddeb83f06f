"""Where a policy or a served model runs: a device named in a config or on the command line, checked against the
machine before anything is moved there, so that a missing GPU is named as such and not as a CUDA traceback."""

from __future__ import annotations

import torch

from embodiedgpt.runinfo import cpu_name


def usable_device(name: str | torch.device, what: str = "device") -> torch.device:
    """`name` as a torch device that exists on this machine; `what` names the setting in the error."""
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ValueError(f"{what} {str(name)!r}: expected 'cpu', 'cuda' or 'cuda:N'")
    if device.type == "cpu":
        return device
    if not torch.cuda.is_available():
        raise ValueError(f"{what} {str(name)!r}: torch sees no CUDA device on this machine (use 'cpu')")
    count = torch.cuda.device_count()
    if device.index is not None and device.index >= count:
        raise ValueError(f"{what} {str(name)!r}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    return device


def device_name(device: torch.device) -> str:
    """What a benchmark's table names as its machine: the GPU's name, or the CPU's."""
    return torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
