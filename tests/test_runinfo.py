"""The machine facts a run records beside its outputs."""

import platform
import re
from pathlib import Path

import pytest
import torch

from embodiedgpt.models.fp32_products import onednn_preferred
from embodiedgpt.runinfo import bf16_in_hardware, cpu_name, cpu_vendor, run_environment


@pytest.mark.parametrize(
    ("amx", "avx512_bf16", "cuda", "expected"),
    [(False, False, False, False), (True, False, False, True), (False, True, False, True), (False, False, True, True)],
)
def test_bf16_units_are_amx_avx512_bf16_or_a_gpu(monkeypatch, amx, avx512_bf16, cuda, expected):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    assert bf16_in_hardware() is expected
    assert run_environment()["bf16_in_hardware"] is expected


def test_the_run_environment_names_the_machine():
    environment = run_environment()
    assert environment["processor"] == cpu_name() and environment["processor"]
    assert environment["torch"] == torch.__version__
    assert environment["fp32_products"] == ("onednn" if onednn_preferred() else "pytorch")


def test_the_cpu_vendor_is_the_first_vendor_id_of_cpuinfo():
    cpuinfo = Path("/proc/cpuinfo")
    if not cpuinfo.is_file():
        pytest.skip("no /proc/cpuinfo here")
    found = re.search(r"^vendor_id\s*:\s*(.+)$", cpuinfo.read_text(), re.MULTILINE)
    assert cpu_vendor() == (found.group(1).strip() if found else platform.processor())
