"""fp32 linear layers through oneDNN (models/fp32_products.py): fp32 values and gradients, where it applies, and the
switch."""

from __future__ import annotations

import os

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from embodiedgpt.models import fp32_products
from embodiedgpt.models.fp32_products import Fp32Linear, linear, route_linear_layers, through_onednn

ONEDNN = torch.backends.mkldnn.is_available()
needs_onednn = pytest.mark.skipif(not ONEDNN, reason="PyTorch built without oneDNN")


@pytest.fixture
def onednn(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, ...]]:
    """oneDNN preferred whatever the CPU; the shapes of the inputs of the products it ran."""
    monkeypatch.setattr(fp32_products, "onednn_preferred", lambda: True)
    shapes: list[tuple[int, ...]] = []
    product = fp32_products._product

    def counted(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        shapes.append(tuple(x.shape))
        return product(x, weight, bias)

    monkeypatch.setattr(fp32_products, "_product", counted)
    return shapes


def _error(got: torch.Tensor, exact: torch.Tensor) -> float:
    return float((got.detach().double() - exact.detach()).abs().max() / exact.detach().abs().max())


@needs_onednn
@pytest.mark.parametrize("shape", [(37, 256), (4, 37, 256), (2, 3, 5, 256)])
@pytest.mark.parametrize("with_bias", [True, False])
def test_values_and_gradients_are_fp32_products(onednn, shape, with_bias) -> None:
    """Against fp64: errors of fp32 rounding (F.linear's own are of the same size), forward and every gradient."""
    generator = torch.Generator().manual_seed(len(shape))
    x64 = torch.randn(shape, generator=generator, dtype=torch.float64)
    w64 = torch.randn(96, 256, generator=generator, dtype=torch.float64)
    b64 = torch.randn(96, generator=generator, dtype=torch.float64) if with_bias else None
    grad = torch.randn(*shape[:-1], 96, generator=generator, dtype=torch.float64)
    exact = [t.clone().requires_grad_() for t in (x64, w64, *([b64] if with_bias else []))]
    F.linear(*exact).backward(grad)
    ours = [t.float().requires_grad_() for t in (x64, w64, *([b64] if with_bias else []))]
    out = linear(*ours)
    out.backward(grad.float())
    assert out.dtype == torch.float32 and out.shape == (*shape[:-1], 96)
    assert _error(out, F.linear(x64, w64, b64)) < 5e-6
    for mine, reference in zip(ours, exact, strict=True):
        assert mine.grad is not None and _error(mine.grad, reference.grad) < 5e-6
    assert len(onednn) == 3  # the forward, the input's gradient and the weight's: all through oneDNN


@needs_onednn
def test_only_the_gradients_asked_for_are_computed(onednn) -> None:
    x = torch.randn(32, 64, requires_grad=True)
    weight = torch.randn(16, 64)  # frozen
    linear(x, weight).sum().backward()
    assert x.grad is not None and weight.grad is None
    assert len(onednn) == 2  # no weight gradient product
    torch.testing.assert_close(x.grad, torch.ones(32, 16) @ weight)


@needs_onednn
def test_a_strided_input_gives_the_contiguous_inputs_result(onednn) -> None:
    x = torch.randn(8, 64, 40).transpose(1, 2)  # (8, 40, 64), not contiguous
    weight = torch.randn(24, 64)
    torch.testing.assert_close(linear(x, weight), F.linear(x.contiguous(), weight), rtol=1e-5, atol=1e-5)
    assert onednn == [(8, 40, 64)]


@needs_onednn
def test_what_stays_with_f_linear(onednn) -> None:
    """A few rows, a vector, bf16, autocast's bf16 and a compiled graph's products are F.linear's, to the bit."""
    weight = torch.randn(32, 64)
    few = torch.randn(fp32_products.MIN_ROWS - 1, 64)
    assert torch.equal(linear(few, weight), F.linear(few, weight))
    vector = torch.randn(64)
    assert torch.equal(linear(vector, weight), F.linear(vector, weight))
    many = torch.randn(64, 64)
    assert torch.equal(linear(many.bfloat16(), weight.bfloat16()), F.linear(many.bfloat16(), weight.bfloat16()))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert linear(many, weight).dtype == torch.bfloat16  # autocast cast it, as it casts F.linear
    assert not through_onednn(many, weight.double())
    assert onednn == []
    compiled = torch.compile(lambda a, b: linear(a, b), backend="eager", fullgraph=True)
    torch.testing.assert_close(compiled(many, weight), F.linear(many, weight))
    assert onednn == []
    assert through_onednn(many, weight)


def test_elsewhere_everything_is_f_linear(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fp32_products, "onednn_preferred", lambda: False)
    x, weight, bias = torch.randn(64, 32), torch.randn(16, 32), torch.randn(16)
    assert not through_onednn(x, weight, bias)
    assert torch.equal(linear(x, weight, bias), F.linear(x, weight, bias))


@pytest.mark.parametrize(
    "setting, vendor, capability, expected",
    [
        (None, "AuthenticAMD", "AVX512", True),  # measured: oneDNN 2.2x MKL there
        (None, "GenuineIntel", "AVX512", False),  # MKL's own CPUs
        (None, "AuthenticAMD", "AVX2", False),  # not measured: PyTorch's path
        ("mkl", "AuthenticAMD", "AVX512", False),
        ("onednn", "GenuineIntel", "AVX2", True),
        (" OneDNN ", "GenuineIntel", "AVX2", True),
    ],
)
def test_which_cpus_take_onednn(monkeypatch: pytest.MonkeyPatch, setting, vendor, capability, expected) -> None:
    if setting is None:
        monkeypatch.delenv("EMBODIEDGPT_FP32_PRODUCTS", raising=False)
    else:
        monkeypatch.setenv("EMBODIEDGPT_FP32_PRODUCTS", setting)
    monkeypatch.setattr(fp32_products.runinfo, "cpu_vendor", lambda: vendor)
    monkeypatch.setattr(fp32_products.runinfo, "cpu_is_x86", lambda: True)
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
    monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: True)
    fp32_products.onednn_preferred.cache_clear()
    try:
        assert fp32_products.onednn_preferred() is expected
    finally:
        fp32_products.onednn_preferred.cache_clear()


def test_an_unknown_setting_is_refused_by_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EMBODIEDGPT_FP32_PRODUCTS", "blas")
    fp32_products.onednn_preferred.cache_clear()
    try:
        with pytest.raises(ValueError, match=r"EMBODIEDGPT_FP32_PRODUCTS='blas': expected one of auto, mkl, onednn"):
            fp32_products.onednn_preferred()
    finally:
        fp32_products.onednn_preferred.cache_clear()


@needs_onednn
def test_routed_layers_keep_their_parameters_and_state_dict(onednn) -> None:
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(64, 48), nn.GELU(), nn.Sequential(nn.Linear(48, 8)), nn.LayerNorm(8))
    before = {name: tensor.clone() for name, tensor in model.state_dict().items()}
    x = torch.randn(20, 64)
    expected = model(x)
    assert route_linear_layers(model) == 2 and route_linear_layers(model) == 0  # twice: nothing more to route
    assert all(type(layer) is Fp32Linear for layer in (model[0], model[2][0]))
    assert isinstance(model[0], nn.Linear)  # what peft and transformers look for
    assert model.state_dict().keys() == before.keys()
    assert all(torch.equal(model.state_dict()[name], tensor) for name, tensor in before.items())
    torch.testing.assert_close(model(x), expected, rtol=1e-5, atol=1e-5)
    assert onednn == [(20, 64), (20, 48)]


def test_the_model_routes_its_linear_layers() -> None:
    """Every plain linear layer of the composed model, the LLM's included, which its lean passes still take."""
    from embodiedgpt import EmbodiedGPTConfig
    from embodiedgpt.from_scratch import new_model
    from embodiedgpt.models.lean_llama import supports_lean_inference

    model = new_model(EmbodiedGPTConfig.from_preset("tiny"), seed=0)
    layers = [m for m in model.modules() if isinstance(m, nn.Linear)]
    assert layers and all(type(m) is Fp32Linear for m in layers)
    assert supports_lean_inference(model.language_model)


@needs_onednn
@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two cores to tell one thread from two")
def test_a_worker_thread_runs_onednn_with_torchs_thread_count(onednn) -> None:
    """torch.set_num_threads sets the calling thread's OpenMP setting only, and oneDNN reads the calling thread's:
    a worker thread's products still keep to torch's one thread (its CPU time no more than its wall time; two
    threads gave 1.96x, measured)."""
    import threading
    import time

    x, weight = torch.randn(1024, 1024), torch.randn(1024, 1024)
    busy: list[float] = []

    def work() -> None:
        linear(x, weight)  # warm
        cpu, wall = time.process_time(), time.perf_counter()
        for _ in range(4):
            linear(x, weight)
        busy.append((time.process_time() - cpu) / (time.perf_counter() - wall))

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        worker = threading.Thread(target=work)
        worker.start()
        worker.join()
    finally:
        torch.set_num_threads(before)
    assert len(busy) == 1 and busy[0] < 1.4, f"{busy[0]:.2f} cores busy"
    assert len(onednn) == 5
