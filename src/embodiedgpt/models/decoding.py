"""A lean one-token decoding step for the LLaMA and its prefix adapter, used by `generate`.

At the demo's sizes a decoding step of transformers' LlamaForCausalLM spends most of its time outside the matrix
products: module calls and their decorators, mask building, and the adapter's forward hooks (which project the
queries a second time). Inside `lean_decoding(model, adapter)` the model's forward takes one kind of call, a
one-token step on a DynamicCache without gradients, with the same arithmetic in a few tensor operations per layer,
reading the model's own weights (nothing is copied: loading, training and saving see the model as it is); every
other call, the prompt's forward included, goes to transformers. `generate()` around it is unchanged, so sampling,
stop strings, streamers and end tokens behave as before; the logits equal transformers' up to float rounding (the
adapter's output joins the attention's before `o_proj` instead of after it) and the tokens are the same
(tests/test_decoding.py, greedy and seeded sampling, padded batches).

The forward is replaced only while a `generate` runs (counted per model, so concurrent generations on one model
share it), so a model copied, pickled or traced at any other time is transformers' own.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn
from transformers import DynamicCache, LlamaForCausalLM
from transformers.modeling_outputs import CausalLMOutputWithPast
from transformers.models.llama.modeling_llama import LlamaRMSNorm, rotate_half

if TYPE_CHECKING:
    from embodiedgpt.models.language import PrefixAdapter

# what generate() passes at a decoding step; a call with anything else goes to transformers
_STEP_ARGUMENTS = frozenset(
    {"input_ids", "cache", "past_key_values", "position_ids", "attention_mask", "logits_to_keep", "use_cache",
     "return_dict", "cache_position", "inputs_embeds", "labels", "output_attentions", "output_hidden_states"}
)  # fmt: skip
_LOCK = threading.Lock()
_ACTIVE: dict[int, int] = {}  # id(model) -> generations running with the lean step installed


def supports_lean_decoding(model: nn.Module) -> bool:
    """A plain LLaMA on one device: its projections are torch Linears (not LoRA, quantised or offloaded ones) and its
    attention is transformers' sdpa or eager."""
    if not isinstance(model, LlamaForCausalLM) or hasattr(model, "hf_device_map"):
        return False
    if model.config._attn_implementation not in ("sdpa", "eager") or type(model.lm_head) is not nn.Linear:
        return False
    for layer in model.model.layers:
        attention, mlp = layer.self_attn, layer.mlp
        projections = (attention.q_proj, attention.k_proj, attention.v_proj, attention.o_proj)
        if any(type(p) is not nn.Linear for p in (*projections, mlp.gate_proj, mlp.up_proj, mlp.down_proj)):
            return False
        if type(layer.input_layernorm) is not LlamaRMSNorm or type(layer.post_attention_layernorm) is not LlamaRMSNorm:
            return False
    return type(model.model.norm) is LlamaRMSNorm


@contextmanager
def lean_decoding(model: LlamaForCausalLM, adapter: PrefixAdapter | None, enabled: bool = True) -> Iterator[None]:
    """Within: `model`'s one-token decoding steps run through `decode_step` (a no-op when not `enabled` or when
    the model is not a plain LLaMA)."""
    if not enabled or not supports_lean_decoding(model):
        yield
        return
    key = id(model)
    with _LOCK:
        if _ACTIVE.get(key, 0) == 0:
            original = model.forward

            @functools.wraps(original)  # generate() reads the signature of forward
            def forward(*args: Any, **kwargs: Any) -> Any:
                if not args and _is_decoding_step(kwargs):
                    return decode_step(model, adapter, **kwargs)
                return original(*args, **kwargs)

            model.forward = forward
        _ACTIVE[key] = _ACTIVE.get(key, 0) + 1
    try:
        yield
    finally:
        with _LOCK:
            _ACTIVE[key] -= 1
            if _ACTIVE[key] == 0:
                del _ACTIVE[key]
                del model.forward  # the class's own again


def _is_decoding_step(kwargs: dict[str, Any]) -> bool:
    ids = kwargs.get("input_ids")
    cache = kwargs.get("cache", kwargs.get("past_key_values"))
    return (
        set(kwargs) <= _STEP_ARGUMENTS
        and ids is not None
        and ids.dim() == 2
        and ids.shape[1] == 1
        and kwargs.get("inputs_embeds") is None
        and kwargs.get("labels") is None
        and not kwargs.get("output_attentions")
        and not kwargs.get("output_hidden_states")
        and type(cache) is DynamicCache
        and cache.get_seq_length() > 0
        and not torch.is_grad_enabled()
    )


def _rms(hidden: torch.Tensor, norm: LlamaRMSNorm) -> torch.Tensor:
    """LlamaRMSNorm.forward, without the module call."""
    x = hidden.float()
    x = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + norm.variance_epsilon)
    return norm.weight * x.to(hidden.dtype)


# A CPU without bf16 units (no AMX, no AVX512-BF16) multiplies one bf16 row by a large matrix 1.4-1.9x faster
# through torch.mv than through F.linear, and small ones 0.4-0.8x as fast (benchmarks/bench_paper_decode.py,
# README): from about a million weights on, a single row goes through mv there.
MV_MIN_WEIGHTS = 1 << 20


@functools.cache
def _cpu_without_bf16_units() -> bool:
    return not (torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def _single_row_mv(hidden: torch.Tensor) -> bool:
    """Whether this step's one row of bf16 activations goes through torch.mv for large matrices."""
    single = hidden.shape[0] * hidden.shape[1] == 1
    return single and hidden.dtype == torch.bfloat16 and hidden.device.type == "cpu" and _cpu_without_bf16_units()


def _linear(x: torch.Tensor, layer: nn.Linear, mv: bool = False) -> torch.Tensor:
    if mv and layer.weight.numel() >= MV_MIN_WEIGHTS:
        out = torch.mv(layer.weight, x.reshape(-1)).view(*x.shape[:-1], -1)
        return out if layer.bias is None else out + layer.bias
    return F.linear(x, layer.weight, layer.bias)


def decode_step(
    model: LlamaForCausalLM,
    adapter: PrefixAdapter | None,
    *,
    input_ids: torch.Tensor,
    cache: DynamicCache | None = None,
    past_key_values: DynamicCache | None = None,
    position_ids: torch.Tensor | None = None,
    attention_mask: torch.Tensor | None = None,
    **_: Any,
) -> CausalLMOutputWithPast:
    """One new token per row (B, 1) on a filled `cache` -> logits (B, 1, V), the cache extended by it."""
    cache = cache if cache is not None else past_key_values
    assert cache is not None
    batch = input_ids.shape[0]
    if position_ids is None:
        position_ids = torch.full((batch, 1), cache.get_seq_length(), device=input_ids.device)
    hidden = model.model.embed_tokens(input_ids)
    cos, sin = (t.unsqueeze(1) for t in model.model.rotary_emb(hidden, position_ids))  # (B, 1, 1, d)
    mask = None
    if attention_mask is not None and not bool(attention_mask.all()):
        mask = attention_mask[:, None, None, :].bool()  # (B, 1, 1, T): left padding
    adapted = adapter is not None and adapter.enabled
    mv = _single_row_mv(hidden)
    for index, layer in enumerate(model.model.layers):
        attention = layer.self_attn
        d = attention.head_dim
        normed = _rms(hidden, layer.input_layernorm)
        q = _linear(normed, attention.q_proj, mv).view(batch, 1, -1, d).transpose(1, 2)  # (B, H, 1, d)
        k = _linear(normed, attention.k_proj, mv).view(batch, 1, -1, d).transpose(1, 2)  # (B, Hkv, 1, d)
        v = _linear(normed, attention.v_proj, mv).view(batch, 1, -1, d).transpose(1, 2)
        q, k = q * cos + rotate_half(q) * sin, k * cos + rotate_half(k) * sin
        k, v = cache.update(k, v, index)
        out = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, scale=attention.scaling, enable_gqa=q.shape[1] != k.shape[1]
        )
        if adapted and index >= adapter.first_layer:  # type: ignore[union-attr]
            out = out + adapter.prompt_attention(attention, index - adapter.first_layer, q)  # type: ignore[union-attr]
        hidden = hidden + _linear(out.transpose(1, 2).reshape(batch, 1, -1), attention.o_proj, mv)
        normed = _rms(hidden, layer.post_attention_layernorm)
        mlp = layer.mlp
        hidden = hidden + _linear(
            mlp.act_fn(_linear(normed, mlp.gate_proj, mv)) * _linear(normed, mlp.up_proj, mv), mlp.down_proj, mv
        )
    logits = _linear(_rms(hidden, model.model.norm), model.lm_head, mv)
    return CausalLMOutputWithPast(logits=logits, cache=cache)
