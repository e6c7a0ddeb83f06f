"""The machine facts a run records, and the precision `auto` picks from them."""

import pytest
import torch

from embodiedgpt.demo.pipeline import DemoConfig
from embodiedgpt.runinfo import bf16_in_hardware, cpu_name, fastest_precision, run_environment


@pytest.mark.parametrize(
    ("amx", "avx512_bf16", "cuda", "expected"),
    [(False, False, False, "fp32"), (True, False, False, "bf16"), (False, True, False, "bf16"),
     (False, False, True, "bf16")],
)  # fmt: skip
def test_auto_picks_bf16_only_where_it_runs_in_hardware(monkeypatch, amx, avx512_bf16, cuda, expected):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    assert bf16_in_hardware() is (expected == "bf16")
    assert fastest_precision("auto") == expected
    assert fastest_precision("fp32") == "fp32" and fastest_precision("bf16") == "bf16"  # a choice stays


def test_the_run_environment_names_the_machine():
    environment = run_environment()
    assert environment["processor"] == cpu_name() and environment["processor"]
    assert environment["bf16_in_hardware"] is bf16_in_hardware()
    assert environment["torch"] == torch.__version__


def test_the_demo_takes_auto_and_refuses_other_precisions():
    assert DemoConfig().precision == "auto"
    with pytest.raises(ValueError, match="precision"):
        DemoConfig(precision="fp16")
