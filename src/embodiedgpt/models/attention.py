"""Scaled dot-product attention that keeps half-precision training on a CPU at its matrix units' rate.

PyTorch's fused CPU attention (its flash kernel) runs the backward pass of bf16 attention far below the rate of
the same arithmetic done as two batched products: at the demo's stage-1 shapes (the LLM's 32 x 4 x 47 queries
over 84 keys, masked) forward and backward took 12.7 ms through the kernel against 3.0 ms as explicit products with
an fp32 softmax, on a CPU with AVX512-BF16. So where autograd records a half-precision attention on a CPU, it is
computed explicitly; everywhere else (fp32, inference, GPUs) the fused kernel is the faster or the equal and is
kept, with its values to the bit. `IMPLEMENTATION` is the same choice as an entry of transformers' attention
interface (with SDPA's masks), for the ViT and the Embodied-former, which are transformers' modules.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import sdpa_attention_forward
from transformers.masking_utils import AttentionMaskInterface, sdpa_mask

IMPLEMENTATION = "embodiedgpt"  # the name under which transformers' modules find `transformers_attention`
HALF = (torch.bfloat16, torch.float16)


def explicit_pays(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> bool:
    """Whether attention over these inputs goes through explicit products: half precision on a CPU, recorded by
    autograd (the fused kernel's forward alone is as fast or faster)."""
    recorded = torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad)
    return recorded and q.dtype in HALF and q.device.type == "cpu"


def attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    scale: float | None = None,
    mask: torch.Tensor | None = None,
    causal: bool = False,
    dropout: float = 0.0,
) -> torch.Tensor:
    """SDPA's softmax(q k^T * scale + mask) v for queries (B, H, Q, d) over keys and values (B, Hkv, S, d),
    grouped-query where Hkv < H; `mask` boolean (True attends) or additive, `causal` aligned as SDPA's (the first
    query with the first key), `dropout` on the probabilities (give 0 outside training)."""
    if not explicit_pays(q, k, v):
        gqa = q.shape[1] != k.shape[1]
        return F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=dropout, is_causal=causal, scale=scale, enable_gqa=gqa
        )
    return _explicit(q, k, v, scale, mask, causal, dropout)


def _explicit(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    scale: float | None,
    mask: torch.Tensor | None,
    causal: bool,
    dropout: float,
) -> torch.Tensor:
    """`attention` as two batched products around an fp32 softmax."""
    if k.shape[1] != q.shape[1]:
        k, v = (t.repeat_interleave(q.shape[1] // t.shape[1], dim=1) for t in (k, v))
    scores = torch.matmul(q, k.transpose(-1, -2)).float() * (q.shape[-1] ** -0.5 if scale is None else scale)
    if causal:
        mask = torch.ones(q.shape[-2], k.shape[-2], dtype=torch.bool, device=q.device).tril()
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf")) if mask.dtype == torch.bool else scores + mask
    probs = torch.softmax(scores, dim=-1)
    if dropout > 0:
        probs = F.dropout(probs, dropout)
    return torch.matmul(probs.to(v.dtype), v)


def transformers_attention(
    module: torch.nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    dropout: float = 0.0,
    scaling: float | None = None,
    is_causal: bool | None = None,
    **kwargs: Any,
) -> tuple[torch.Tensor, None]:
    """transformers' attention-interface entry: its own SDPA path unless `explicit_pays`, then the explicit
    products with the causality that path would give (the module's, for several queries and no mask)."""
    if not explicit_pays(query, key, value) or kwargs.get("position_bias") is not None:
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, is_causal=is_causal, **kwargs
        )
    causal = is_causal if is_causal is not None else getattr(module, "is_causal", True)
    causal = bool(causal) and attention_mask is None and query.shape[2] > 1
    out = _explicit(query, key, value, scaling, attention_mask, causal, dropout)
    return out.transpose(1, 2).contiguous(), None


AttentionInterface.register(IMPLEMENTATION, transformers_attention)
AttentionMaskInterface.register(IMPLEMENTATION, sdpa_mask)  # the masks of SDPA, which both paths take
