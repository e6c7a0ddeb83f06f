"""Single-row decoding steps of fixed shape, compiled by torch.compile (inductor): opt-in, for latency at batch 1.

At the demo's sizes a lean decoding step (models/lean_llama.py) is some hundred small tensor operations, and
their dispatch costs more than their arithmetic. Here a step reads the layer's key / value buffers whole (their
capacity is a power of two, masked past the tokens they hold) and writes the new token's keys and values at its
position, so that every step of a generation has the same shapes and one compiled graph serves them all: inductor
fuses the small operations into a few C++ kernels. The arithmetic is the lean step's (the same helpers), so the
logits agree up to float rounding and `generate` gives the same tokens (tests/test_static_decoding.py).

The price is compilation: about 20 s on a 2-core CPU for each new (capacity, dtype, model) the first time it is met,
so this is off by default (`EmbodiedGPTForConditionalGeneration.compiled_decoding = True`, or `lean_inference(...,
compiled_steps=True)`). Only single-row steps take this path: at batch 8 the compiled step was no faster than the
lean one (benchmarks/bench_generate.py, README: Performance), and every batch size would compile anew. Past
torch._dynamo's recompile limit (8 graphs of the step a process, by default: models, dtypes, capacities), further
ones run the same step uncompiled, with dynamo's warning: slower, not wrong.
"""

from __future__ import annotations

import weakref
from typing import TYPE_CHECKING, Any

import torch
from transformers import DynamicCache, LlamaForCausalLM
from transformers.cache_utils import DynamicLayer

from embodiedgpt.models.attention import attention
from embodiedgpt.models.lean_llama import (
    _few_rows,
    _growable,
    _linear,
    _rms,
    buffers_with_room,
    decoder_layer,
    hold,
    rotary_factors,
)

if TYPE_CHECKING:
    from embodiedgpt.models.language import PrefixAdapter

# model -> its compiled step, made at first use. The model and adapter are the step's closure, not its arguments:
# as arguments, every call paid for lifting and checking each weight (1.98 against 1.15 ms a step, demo preset)
_COMPILED_STEPS: weakref.WeakKeyDictionary[LlamaForCausalLM, Any] = weakref.WeakKeyDictionary()


def _compiled_step(model: LlamaForCausalLM, adapter: PrefixAdapter | None) -> Any:
    compiled = _COMPILED_STEPS.get(model)
    if compiled is None:

        def step(*tensors: Any) -> torch.Tensor:
            return _step(model, adapter, *tensors)

        # cpp_wrapper: the compiled graph's calls come from C++, not Python (1.15 against 2.04 ms a step)
        compiled = torch.compile(step, dynamic=False, fullgraph=True, options={"cpp_wrapper": True})
        _COMPILED_STEPS[model] = compiled
    return compiled


def _step(
    model: LlamaForCausalLM,
    adapter: PrefixAdapter | None,
    hidden: torch.Tensor,
    positions: torch.Tensor,
    write_at: torch.Tensor,
    key_mask: torch.Tensor,
    buffers: list[tuple[torch.Tensor, torch.Tensor]],
    prompt_keys_values: list[tuple[torch.Tensor, torch.Tensor]] | None,
    few_rows: bool,
) -> torch.Tensor:
    """One token per row (B, 1, D) at `positions` (B, 1) -> logits (B, 1, V); each layer's keys and values are
    written into its buffers at `write_at` (1,), and attention reads the buffers whole where `key_mask` (B, 1, 1,
    capacity) is True; `few_rows` as in `decoder_layer` (decided outside: the compiled graph cannot ask the CPU)."""
    cos, sin = rotary_factors(model, hidden, positions)

    def attend(index: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
        keys, values = buffers[index]
        keys.index_copy_(2, write_at, k)
        values.index_copy_(2, write_at, v)
        return attention(q, keys, values, scale=scale, mask=key_mask)

    for index, layer in enumerate(model.model.layers):
        hidden = decoder_layer(layer, index, adapter, hidden, (cos, sin), attend, few_rows, prompt_keys_values)
    return _linear(_rms(hidden, model.model.norm), model.lm_head, few_rows)


def static_step(
    model: LlamaForCausalLM,
    adapter: PrefixAdapter | None,
    hidden: torch.Tensor,
    cache: DynamicCache,
    position_ids: torch.Tensor | None,
    attention_mask: torch.Tensor | None,
) -> torch.Tensor | None:
    """The logits (1, 1, V) of a one-row decoding step `hidden` (1, 1, D) through the compiled step, the cache
    extended by it; None (nothing done) where the step is not a single row or a layer of the cache is not one of
    transformers' plain DynamicLayers."""
    layers = cache.layers
    if hidden.shape[:2] != (1, 1) or len(layers) != len(model.model.layers) or not all(map(_growable, layers)):
        return None
    past = cache.get_seq_length()
    if past == 0:
        return None
    end = past + 1
    plain: list[DynamicLayer] = layers  # type: ignore[assignment]  # checked by _growable above
    buffers = [buffers_with_room(layer, layer.keys, end) for layer in plain]  # type: ignore[arg-type]  # past > 0: keys are set
    capacity = buffers[0][0].shape[-2]
    if any(b[0].shape[-2] != capacity for b in buffers):
        return None
    key_mask = torch.zeros(1, 1, 1, capacity, dtype=torch.bool, device=hidden.device)
    if attention_mask is None:
        key_mask[..., :end] = True
    else:
        key_mask[..., :end] = attention_mask.bool().view(1, 1, 1, end)
    if position_ids is None:
        position_ids = torch.full((1, 1), past, device=hidden.device)
    write_at = torch.tensor([past], device=hidden.device)
    prompt_keys_values = None
    if adapter is not None and adapter.enabled:
        attentions = [model.model.layers[adapter.first_layer + i].self_attn for i in range(adapter.num_layers)]
        heads = model.config.num_attention_heads
        prompt_keys_values = [adapter.prompt_keys_values(a, i, hidden.dtype, heads) for i, a in enumerate(attentions)]
    step = _compiled_step(model, adapter)
    logits = step(hidden, position_ids, write_at, key_mask, buffers, prompt_keys_values, _few_rows(hidden))
    for layer, pair in zip(plain, buffers, strict=True):
        hold(layer, pair, end)
    return logits
