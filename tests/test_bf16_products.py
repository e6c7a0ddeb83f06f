"""bf16 products of many rows through fp32 kernels on CPUs without bf16 units (models/bf16_products.py): the fp32
kernel's values rounded to bf16, only where asked for and where it pays, and the model's outputs unchanged up to
bf16 rounding."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.models import bf16_products

GENERATOR = torch.Generator().manual_seed(0)


def _bf16(*shape: int) -> torch.Tensor:
    return torch.randn(*shape, generator=GENERATOR).bfloat16()


@pytest.fixture
def without_bf16_units(monkeypatch):
    monkeypatch.setattr(bf16_products, "cpu_without_bf16_units", lambda: True)


def test_many_rows_go_through_fp32_and_few_stay_bf16(without_bf16_units):
    weight, bias = _bf16(48, 40), _bf16(48)
    many, few = _bf16(2, 16, 40), _bf16(3, 40)
    image, kernel = _bf16(1, 3, 12, 12), _bf16(8, 3, 4, 4)
    with torch.no_grad():
        plain_few = F.linear(few, weight, bias)
        with bf16_products.bf16_products_in_fp32():
            got = F.linear(many, weight, bias)
            got_matmul = many @ weight.T
            got_addmm = torch.addmm(bias, many[0], weight.T)
            got_few = F.linear(few, weight, bias)
            got_conv = F.conv2d(image, kernel, stride=4)
    assert got.dtype == got_matmul.dtype == got_conv.dtype == torch.bfloat16
    assert torch.equal(got, F.linear(many.float(), weight.float(), bias.float()).bfloat16())
    assert torch.equal(got_matmul, (many.float() @ weight.float().T).bfloat16())
    assert torch.equal(got_addmm, torch.addmm(bias.float(), many[0].float(), weight.float().T).bfloat16())
    assert torch.equal(got_conv, F.conv2d(image.float(), kernel.float(), stride=4).bfloat16())
    assert torch.equal(got_few, plain_few)  # 3 rows: bf16's own kernel


def test_a_no_op_with_bf16_units_with_gradients_or_when_off(monkeypatch):
    weight, rows = _bf16(48, 40), _bf16(32, 40)
    with torch.no_grad():
        plain = F.linear(rows, weight)
    monkeypatch.setattr(bf16_products, "cpu_without_bf16_units", lambda: False)
    with torch.no_grad(), bf16_products.bf16_products_in_fp32():
        assert torch.equal(F.linear(rows, weight), plain)
    monkeypatch.setattr(bf16_products, "cpu_without_bf16_units", lambda: True)
    with torch.no_grad(), bf16_products.bf16_products_in_fp32(enabled=False):
        assert torch.equal(F.linear(rows, weight), plain)
    with bf16_products.bf16_products_in_fp32():  # gradients on: training keeps bf16's kernels
        assert torch.equal(F.linear(rows, weight.requires_grad_()).detach(), plain)


def test_the_models_bf16_outputs_agree_with_and_without(without_bf16_units, monkeypatch):
    model = new_model(EmbodiedGPTConfig.from_preset("tiny"), seed=0).to(torch.bfloat16)
    widened = []
    real = bf16_products._widened
    monkeypatch.setattr(bf16_products, "_widened", lambda value: widened.append(1) or real(value))
    size = model.config.vision.image_size
    inputs = model.processor(["Describe this image."], images=[torch.rand(3, size, size)])
    inputs["pixel_values"] = inputs["pixel_values"].bfloat16()
    with torch.inference_mode():
        model.fp32_products, model.lean_inference = False, False  # transformers' passes: bf16 kernels throughout
        plain = model(**inputs).logits.float()
        assert not widened
        model.fp32_products = True  # the visual prompts through fp32
        visual_only = model(**inputs).logits.float()
        in_vision = len(widened)
        model.lean_inference = True  # and the LLM's prompt pass
        both = model(**inputs).logits.float()
    assert 0 < in_vision < len(widened)
    scale = float(plain.abs().max())
    for logits in (visual_only, both):
        torch.testing.assert_close(logits, plain, rtol=0, atol=scale * 0.05)
