"""What every run writes beside its outputs: package versions, the git revision, the CPU and its bf16 units."""

from __future__ import annotations

import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGES = ("embodiedgpt", "torch", "transformers", "numpy", "mujoco", "metaworld", "gymnasium", "gymnasium-robotics")


def git_revision() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _cpuinfo(field: str) -> str | None:
    """A field of the first CPU in Linux's /proc/cpuinfo, where there is one."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith(field):
                return line.partition(":")[2].strip()
    return None


def cpu_name() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what `platform` knows."""
    return _cpuinfo("model name") or platform.processor() or platform.machine()


def cpu_is_x86() -> bool:
    """Whether this is an x86-64 CPU (the row kernels' and oneDNN routing's precondition)."""
    return platform.machine().lower() in ("x86_64", "amd64")


def cpu_vendor() -> str:
    """The CPU's vendor ("GenuineIntel", "AuthenticAMD", ...; Linux's /proc/cpuinfo), else what `platform` knows."""
    return _cpuinfo("vendor_id") or platform.processor()


def bf16_in_hardware() -> bool:
    """Whether bf16 matrix products run in hardware here (a GPU, or a CPU with AMX tiles or AVX512-BF16). Without
    either, oneDNN converts bf16 to fp32 and back around every product: measured on such a 2-core Xeon, bf16 ran at
    a quarter of fp32's speed, where AMX machines run it about 7x faster than fp32."""
    import torch

    return torch.cuda.is_available() or cpu_bf16_in_hardware()


def cpu_bf16_in_hardware() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX tiles or AVX512-BF16)."""
    import torch

    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def run_environment() -> dict[str, Any]:
    versions: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    from embodiedgpt.models.fp32_products import onednn_preferred  # what the fp32 results' rounding depends on

    fp32_products = "onednn" if onednn_preferred() else "pytorch"
    machine = {"processor": cpu_name(), "bf16_in_hardware": bf16_in_hardware(), "fp32_products": fp32_products}
    return {"python": sys.version.split()[0], "platform": platform.platform(), "git": git_revision(), **machine,
            **versions}  # fmt: skip
