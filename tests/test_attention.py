"""models/attention.py: explicit products where half-precision training on a CPU records attention, PyTorch's SDPA
(to the bit) everywhere else, and the same choice inside transformers' ViT and Q-Former modules."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from transformers.integrations.sdpa_attention import sdpa_attention_forward

from embodiedgpt.configs import FormerConfig, VisionConfig
from embodiedgpt.models import attention as attention_module
from embodiedgpt.models.attention import IMPLEMENTATION, attention, explicit_pays, transformers_attention
from embodiedgpt.models.embodied_former import EmbodiedFormer
from embodiedgpt.models.vision import VisionEncoder


def _inputs(heads: int = 4, kv_heads: int = 4, queries: int = 7, keys: int = 9, dtype=torch.bfloat16, grad=True):
    generator = torch.Generator().manual_seed(0)
    shapes = [(2, heads, queries, 16), (2, kv_heads, keys, 16), (2, kv_heads, keys, 16)]
    return [torch.randn(s, generator=generator).to(dtype).requires_grad_(grad) for s in shapes]


def _masks(queries: int = 7, keys: int = 9) -> dict[str, dict]:
    keep = torch.rand(2, 1, queries, keys, generator=torch.Generator().manual_seed(1)) > 0.3
    keep[..., 0] = True  # every query sees a key
    additive = torch.zeros(2, 1, queries, keys).masked_fill(~keep, -1e4)
    return {"none": {}, "bool": {"mask": keep}, "additive": {"mask": additive}, "causal": {"causal": True}}


def _reference(q, k, v, mask=None, causal=False, scale=None) -> torch.Tensor:
    """fp64 SDPA of the same (rounded) inputs, grouped heads expanded."""
    q, k, v = (t.detach().double().requires_grad_() for t in (q, k, v))
    gqa = q.shape[1] != k.shape[1]
    mask = mask.double() if mask is not None and mask.dtype != torch.bool else mask
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal, scale=scale, enable_gqa=gqa)
    return out, (q, k, v)


@pytest.mark.parametrize("kind", ["none", "bool", "additive", "causal"])
@pytest.mark.parametrize(("heads", "kv_heads", "queries", "keys"), [(4, 4, 7, 9), (4, 2, 7, 9), (4, 4, 9, 9)])
def test_the_explicit_path_gives_sdpas_values_and_gradients(kind, heads, kv_heads, queries, keys) -> None:
    q, k, v = _inputs(heads, kv_heads, queries, keys)
    options = _masks(queries, keys)[kind]
    assert explicit_pays(q, k, v)
    out = attention(q, k, v, scale=0.3, **options)
    expected, leaves = _reference(q, k, v, scale=0.3, **options)
    assert out.dtype == torch.bfloat16 and out.shape == expected.shape
    torch.testing.assert_close(out.double(), expected, atol=2e-2, rtol=2e-2)
    grad = torch.randn(out.shape, generator=torch.Generator().manual_seed(2))
    out.backward(grad.bfloat16())
    expected.backward(grad.double())
    for mine, theirs in zip((q, k, v), leaves, strict=True):
        torch.testing.assert_close(mine.grad.double(), theirs.grad, atol=5e-2, rtol=5e-2)


def test_the_explicit_path_under_autocast_takes_fp32_leaves_and_keeps_half_products() -> None:
    q, k, v = _inputs(dtype=torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        q16, k16, v16 = (t * 1 for t in (q, k, v))  # autocast's half-precision activations come from products
        q16, k16, v16 = (torch.matmul(t, torch.eye(16)) for t in (q16, k16, v16))
        out = attention(q16, k16, v16)
    assert out.dtype == torch.bfloat16
    expected, _ = _reference(q16, k16, v16)
    torch.testing.assert_close(out.double(), expected, atol=2e-2, rtol=2e-2)
    out.float().sum().backward()
    assert all(t.grad is not None and t.grad.dtype == torch.float32 for t in (q, k, v))


@pytest.mark.parametrize(
    ("dtype", "grad"), [(torch.float32, True), (torch.bfloat16, False), (torch.float16, False), (torch.float32, False)]
)
def test_everywhere_else_it_is_sdpa_to_the_bit(dtype, grad) -> None:
    for options in _masks().values():
        q, k, v = _inputs(dtype=dtype, grad=grad)
        assert not explicit_pays(q, k, v)
        mask = options.get("mask")
        expected = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=options.get("causal", False))
        assert torch.equal(attention(q, k, v, **options), expected)


def test_it_pays_only_where_autograd_records_half_precision() -> None:
    q, k, v = _inputs()
    assert explicit_pays(q, k, v)
    assert explicit_pays(q.detach(), k.detach(), v)  # a gradient wanted through the values alone
    assert not explicit_pays(q.detach(), k.detach(), v.detach())
    with torch.no_grad():
        assert not explicit_pays(q, k, v)
    assert explicit_pays(*_inputs(dtype=torch.float16))
    assert not explicit_pays(*_inputs(dtype=torch.float32))


def test_dropout_acts_on_the_probabilities() -> None:
    q, k, v = _inputs()
    assert torch.equal(attention(q, k, v, dropout=1.0), torch.zeros_like(q))  # every probability dropped
    torch.manual_seed(0)
    dropped = attention(q, k, v, dropout=0.5)
    assert not torch.allclose(dropped, attention(q, k, v))
    dropped.float().sum().backward()
    assert q.grad is not None and torch.isfinite(q.grad).all()


class _Module(torch.nn.Module):
    is_causal = False


@pytest.mark.parametrize("kind", ["none", "bool", "additive"])
def test_transformers_entry_matches_its_sdpa(kind) -> None:
    q, k, v = _inputs()
    mask = _masks()[kind].get("mask")
    out, weights = transformers_attention(_Module(), q, k, v, mask, scaling=0.25)
    expected, _ = sdpa_attention_forward(_Module(), q, k, v, mask, scaling=0.25)
    assert weights is None and out.shape == expected.shape == (2, 7, 4, 16)  # (B, Q, H, d), as transformers' path
    torch.testing.assert_close(out.float(), expected.float(), atol=2e-2, rtol=2e-2)
    with torch.no_grad():  # not recorded: transformers' own path, to the bit
        assert torch.equal(
            transformers_attention(_Module(), q, k, v, mask)[0], sdpa_attention_forward(_Module(), q, k, v, mask)[0]
        )


def test_the_entry_is_causal_where_transformers_sdpa_would_be() -> None:
    q, k, v = _inputs(queries=9)
    causal = _Module()
    causal.is_causal = True
    out, _ = transformers_attention(causal, q, k, v, None)
    expected, _ = sdpa_attention_forward(causal, q, k, v, None)
    torch.testing.assert_close(out.float(), expected.float(), atol=2e-2, rtol=2e-2)
    assert not torch.allclose(out.float(), transformers_attention(_Module(), q, k, v, None)[0].float(), atol=0.05)


def test_the_vit_and_the_former_train_through_it_in_bf16(monkeypatch) -> None:
    sizes = {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4}
    vision = VisionEncoder(VisionConfig(**sizes, image_size=32, patch_size=8))
    former = EmbodiedFormer(FormerConfig(**sizes, num_query_tokens=4, vocab_size=32, dropout=0.0), 64)
    chosen: list[bool] = []
    monkeypatch.setattr(attention_module, "explicit_pays", lambda *a: chosen.append(explicit_pays(*a)) or chosen[-1])
    assert vision.vit.config._attn_implementation == former.qformer.config._attn_implementation == IMPLEMENTATION
    pixels = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    text = torch.tensor([[5, 6, 7, 9, 11, 12], [8, 9, 13, 14, 15, 16]])
    mask = torch.tensor([[1] * 6, [1, 1, 0, 0, 0, 0]])
    outputs = {}
    for implementation in (IMPLEMENTATION, "sdpa"):
        for module in (vision.vit, former.qformer):
            module.set_attn_implementation(implementation)
        former.zero_grad()
        chosen.clear()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            tokens = vision.vit(pixel_values=pixels).last_hidden_state
            z = former(tokens, text, mask)
        z.float().square().mean().backward()
        outputs[implementation] = (z.float(), former.query_tokens.grad.clone())
        assert chosen == [True] * 5 * (implementation == IMPLEMENTATION)  # 2 ViT layers; the former: 2 + 1 cross
        with torch.autocast("cpu", dtype=torch.bfloat16):  # the padding is masked: the second row alone, unpadded
            alone = former(tokens[1:], text[1:, :2], mask[1:, :2]).float()
            unmasked = former(tokens[1:], text[1:], torch.ones_like(mask[1:])).float()
        torch.testing.assert_close(z[1:].float(), alone, atol=1e-3, rtol=1e-3)
        assert (z[1:].float() - unmasked).abs().max() > 1e-2  # what reading the padding would have changed
    torch.testing.assert_close(*(o[0] for o in outputs.values()), atol=3e-2, rtol=3e-2)
    torch.testing.assert_close(*(o[1] for o in outputs.values()), atol=3e-2, rtol=5e-2)
