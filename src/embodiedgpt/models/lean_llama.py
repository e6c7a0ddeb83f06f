"""Lean inference passes of the LLaMA and its prefix adapter: prompts and decoding steps without gradients.

At the demo's sizes a pass of transformers' LlamaForCausalLM spends much of its time outside the matrix products:
module calls and their decorators, mask building, and the adapter's forward hooks (which project the queries a
second time). Inside `lean_inference(model, adapter)` the model's forward takes two kinds of call without
gradients, a prompt on an empty DynamicCache (or none) and a one-token decoding step on a filled one, padded or not,
with the same arithmetic in a few tensor operations per layer, reading the model's own weights (nothing is copied:
loading, training and saving see the model as it is); every other call (labels, gradients, attention outputs,
chunked prompts) goes to transformers. The decoding loop around it (transformers' `generate()` or
models/decoding_loop.py) does not change, so sampling, stop strings, streamers and end tokens behave as before; the
logits equal transformers' up to float rounding at every position that is not padding (the adapter's output joins
the attention's before `o_proj` instead of after it) and the tokens are the same (tests/test_lean_llama.py: greedy
and seeded sampling, padded batches). On a CPU without bf16 units a bf16 prompt's products go through fp32
kernels (models/bf16_products.py); with `compiled_steps`, single-row steps run compiled
(models/static_decoding.py).

The forward is replaced only while a pass or a generation runs (counted per model, so concurrent ones share it),
so a model copied, pickled or traced at any other time is transformers' own.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import torch
from torch import nn
from transformers import DynamicCache, LlamaForCausalLM
from transformers.cache_utils import DynamicLayer
from transformers.modeling_outputs import CausalLMOutputWithPast
from transformers.models.llama.modeling_llama import LlamaDecoderLayer, LlamaRMSNorm

from embodiedgpt.models import bf16_products, fp32_products, row_kernels
from embodiedgpt.models.attention import attention
from embodiedgpt.models.bf16_products import MIN_ROWS, bf16_on_cpu, bf16_products_in_fp32
from embodiedgpt.models.fp32_products import PLAIN_LINEARS

if TYPE_CHECKING:
    from embodiedgpt.models.language import PrefixAdapter

# the arguments of generate() and of a plain forward pass; a call with any other goes to transformers. generate()
# with stop strings hands its `tokenizer` on to every pass, where LLaMA ignores it (without it here, every reply the
# CLI, the server and the control loop generate, all of which stop at "###", went through transformers' passes)
_LEAN_ARGUMENTS = frozenset(
    {"input_ids", "cache", "past_key_values", "position_ids", "attention_mask", "logits_to_keep", "use_cache",
     "return_dict", "cache_position", "inputs_embeds", "labels", "output_attentions", "output_hidden_states",
     "tokenizer"}
)  # fmt: skip
_LOCK = threading.Lock()
_ACTIVE: dict[int, int] = {}  # id(model) -> calls running with the lean forward installed
_COMPILED: dict[int, int] = {}  # id(model) -> those of them that asked for compiled decoding steps


def supports_lean_inference(model: nn.Module) -> bool:
    """A plain LLaMA on one device: its layers are transformers' own (FSDP2 swaps their class for one that gathers
    the shards around its forward, which a lean pass would bypass), its projections torch Linears or Fp32Linears
    (not LoRA, quantised or offloaded ones) and its attention transformers' sdpa or eager."""
    if not isinstance(model, LlamaForCausalLM) or hasattr(model, "hf_device_map"):
        return False
    if model.config._attn_implementation not in ("sdpa", "eager") or type(model.lm_head) not in PLAIN_LINEARS:
        return False
    for layer in model.model.layers:
        if type(layer) is not LlamaDecoderLayer:
            return False
        attention, mlp = layer.self_attn, layer.mlp
        projections = (attention.q_proj, attention.k_proj, attention.v_proj, attention.o_proj)
        if any(type(p) not in PLAIN_LINEARS for p in (*projections, mlp.gate_proj, mlp.up_proj, mlp.down_proj)):
            return False
        if type(layer.input_layernorm) is not LlamaRMSNorm or type(layer.post_attention_layernorm) is not LlamaRMSNorm:
            return False
    return type(model.model.norm) is LlamaRMSNorm


@contextmanager
def lean_inference(
    model: LlamaForCausalLM, adapter: PrefixAdapter | None, enabled: bool = True, compiled_steps: bool = False
) -> Iterator[None]:
    """Within: `model`'s prompts and decoding steps without gradients run through `lean_forward` (a no-op
    when not `enabled` or when the model is not a plain LLaMA); with `compiled_steps`, single-row decoding steps
    run compiled (models/static_decoding.py), for every call on the model while one such call is within."""
    if not enabled or not supports_lean_inference(model):
        yield
        return
    key = id(model)
    with _LOCK:
        if _ACTIVE.get(key, 0) == 0:
            original = model.forward

            @functools.wraps(original)  # generate() reads the signature of forward
            def forward(*args: Any, **kwargs: Any) -> Any:
                dropout = model.training and bool(model.config.attention_dropout)  # the lean pass has none
                if not args and not dropout and _lean_applies(kwargs):
                    return lean_forward(model, adapter, compiled_steps=_COMPILED.get(key, 0) > 0, **kwargs)
                return original(*args, **kwargs)

            model.forward = forward
        _ACTIVE[key] = _ACTIVE.get(key, 0) + 1
        _COMPILED[key] = _COMPILED.get(key, 0) + int(compiled_steps)
    try:
        yield
    finally:
        with _LOCK:
            _ACTIVE[key] -= 1
            _COMPILED[key] -= int(compiled_steps)
            if _ACTIVE[key] == 0:
                del _ACTIVE[key], _COMPILED[key]
                del model.forward  # the class's own again


def _lean_applies(kwargs: dict[str, Any]) -> bool:
    """Tokens on a DynamicCache, empty or not (a prompt, a decoding step, a batch's own tokens after its shared
    prefix), or on none, without gradients, labels or extra outputs."""
    ids, embeds = kwargs.get("input_ids"), kwargs.get("inputs_embeds")
    cache = kwargs.get("cache", kwargs.get("past_key_values"))
    mask, keep = kwargs.get("attention_mask"), kwargs.get("logits_to_keep", 0)
    if torch.is_grad_enabled() or not set(kwargs) <= _LEAN_ARGUMENTS or kwargs.get("labels") is not None:
        return False
    if kwargs.get("output_attentions") or kwargs.get("output_hidden_states") or not isinstance(keep, int):
        return False
    if (
        (ids is None) == (embeds is None)
        or (ids is not None and ids.dim() != 2)
        or (embeds is not None and embeds.dim() != 3)
    ):
        return False
    if cache is not None and type(cache) is not DynamicCache:
        return False
    length = (ids if ids is not None else embeds).shape[1]  # type: ignore[union-attr]
    past = cache.get_seq_length() if cache is not None else 0
    if mask is not None and (mask.dim() != 2 or mask.shape[1] != past + length):
        return False
    return kwargs.get("cache_position") is None and length >= 1


def _rms(hidden: torch.Tensor, norm: LlamaRMSNorm, few_rows: bool = False) -> torch.Tensor:
    """LlamaRMSNorm.forward, without the module call; a few rows (`_few_rows`) in one kernel call where the kernels
    build (eager: a compiled step fuses these operations itself)."""
    if few_rows and hidden.dtype == norm.weight.dtype and row_kernels.available() and not torch.compiler.is_compiling():
        return row_kernels.rms_norm_rows(hidden, norm.weight, norm.variance_epsilon)
    x = hidden.float()
    x = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + norm.variance_epsilon)
    return norm.weight * x.to(hidden.dtype)


# A CPU without bf16 units (no AMX, no AVX512-BF16) multiplies one bf16 row by a large matrix 1.4-1.9x faster
# through torch.mv than through F.linear, and small ones 0.4-0.8x as fast (benchmarks/bench_paper_decode.py,
# README): without our AVX2 kernels (models/row_kernels.py), a single row goes through mv there from about a
# million weights on. Where they build, a pass of up to FEW_ROWS rows (a decoding step of a batch of that many, a
# short prompt) goes through them, bf16 or fp32: every product, norm and prompt attention in one call each. With
# AVX512-BF16 F.linear still reads one or two bf16 rows' weights at 4-26 GB/s against the kernels' 18-46 (2-5x
# slower for one row, from 256 x 256 to 32000 x 4096) and wins from about four rows: there up to FEW_BF16_ROWS.
MV_MIN_WEIGHTS = 1 << 20
FEW_ROWS = 8
FEW_BF16_ROWS = 2


def _few_rows(hidden: torch.Tensor) -> bool:
    """Whether this pass's rows of activations (B, S, D) go through the row kernels: up to FEW_ROWS of them, fp32,
    or bf16 where the CPU has no bf16 units (up to FEW_BF16_ROWS where it has), without autograd (the kernels have
    no backward); without the kernels, a single bf16 row through torch.mv on a CPU without bf16 units."""
    rows = hidden.shape[0] * hidden.shape[1]
    if rows > FEW_ROWS or hidden.device.type != "cpu" or torch.is_grad_enabled():
        return False
    if hidden.dtype == torch.float32:
        return row_kernels.available()
    if hidden.dtype != torch.bfloat16:
        return False
    if not bf16_products.cpu_without_bf16_units():
        return rows <= FEW_BF16_ROWS and row_kernels.available()
    return row_kernels.available() or rows == 1


def _linear(x: torch.Tensor, layer: nn.Linear, few_rows: bool = False) -> torch.Tensor:
    few_rows = few_rows and x.dtype == layer.weight.dtype  # mixed dtypes: F.linear (and its error), as before
    if few_rows and row_kernels.available():
        return row_kernels.linear_rows(x, layer.weight, layer.bias)
    if few_rows and x.numel() == x.shape[-1] and layer.weight.numel() >= MV_MIN_WEIGHTS:  # one bf16 row, no kernels
        out = torch.mv(layer.weight, x.reshape(-1)).view(*x.shape[:-1], -1)
        return out if layer.bias is None else out + layer.bias
    return fp32_products.linear(x, layer.weight, layer.bias)  # oneDNN where MKL is slow (fp32, many rows)


KV_ROOM = 64  # tokens: the least room a layer's key / value buffers gain when they grow (they at least double)


def _append(cache: DynamicCache, index: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`cache.update(k, v, index)` without copying the past at every step. DynamicLayer.update concatenates, so a
    step copied the whole cache (a cost that grows with batch x length: 1.23x a batch-8 step after a 400-token
    prompt, 1.05x after 74, README); here the layer's keys and values are views of buffers with room to grow, and
    a step writes its own tokens alone."""
    layer = cache.layers[index] if index < len(cache.layers) else None
    if not _growable(layer):  # a sliding window keeps its own
        return cache.update(k, v, index)
    assert isinstance(layer, DynamicLayer)
    length = layer.get_seq_length()
    end = length + k.shape[-2]
    buffers = buffers_with_room(layer, k, end)
    buffers[0][..., length:end, :].copy_(k)
    buffers[1][..., length:end, :].copy_(v)
    return hold(layer, buffers, end)


def _growable(layer: object) -> bool:
    return type(layer) is DynamicLayer


def buffers_with_room(layer: DynamicLayer, like: torch.Tensor, end: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The layer's key / value buffers (B, Hkv, capacity, d), with the layer's tokens at their start and room for
    `end` tokens. Whatever replaced the layer's views (a crop, a reorder, another cache's tensors) or a buffer
    too short makes new ones from what the layer holds: zeros past it, so that a masked position never reads NaN,
    and a capacity that is a power of two, so that static-shape decoding steps (models/static_decoding.py) see
    few shapes."""
    buffers: tuple[torch.Tensor, torch.Tensor] | None = getattr(layer, "lean_buffers", None)
    if buffers is not None and _prefix_views(layer, buffers, like) and end <= buffers[0].shape[-2]:
        return buffers
    length = layer.get_seq_length()
    capacity = 1 << (max(2 * end, end + KV_ROOM) - 1).bit_length()
    shape = (*like.shape[:2], capacity, like.shape[-1])
    buffers = (like.new_zeros(shape), like.new_zeros(shape))
    if length:
        assert layer.keys is not None and layer.values is not None
        buffers[0][..., :length, :].copy_(layer.keys)
        buffers[1][..., :length, :].copy_(layer.values)
    setattr(layer, "lean_buffers", buffers)  # noqa: B010  # not an attribute transformers declares
    return buffers


def hold(
    layer: DynamicLayer, buffers: tuple[torch.Tensor, torch.Tensor], end: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Make the layer's keys and values the first `end` tokens of `buffers`."""
    keys, values = buffers[0][..., :end, :], buffers[1][..., :end, :]
    layer.keys, layer.values = keys, values
    layer.device, layer.is_initialized = keys.device, True  # what DynamicLayer.lazy_initialization sets
    return keys, values


def _prefix_views(layer: DynamicLayer, buffers: tuple[torch.Tensor, torch.Tensor], k: torch.Tensor) -> bool:
    """Whether the layer's keys and values are still the leading views of `buffers`, and `k` fits them."""
    fits = buffers[0].shape[:2] == k.shape[:2] and buffers[0].shape[-1] == k.shape[-1] and buffers[0].dtype == k.dtype
    if not fits or layer.get_seq_length() == 0:
        return fits
    held = (layer.keys, layer.values)
    return all(
        t is not None and t.data_ptr() == b.data_ptr() and t.stride() == b.stride()
        for t, b in zip(held, buffers, strict=True)
    )


def _attention_mask(
    attention_mask: torch.Tensor | None, length: int, past: int, device: torch.device
) -> tuple[torch.Tensor | None, bool]:
    """(SDPA's boolean mask or None, is_causal) for `length` new tokens after `past` cached ones (SDPA's is_causal
    aligns the queries with the first keys, so several new tokens after a cache get a mask of their own)."""
    padded = attention_mask is not None and not bool(attention_mask.all())
    if not padded and (length == 1 or past == 0):
        return None, length > 1
    if attention_mask is None:
        attention_mask = torch.ones(1, past + length, dtype=torch.bool, device=device)
    valid = attention_mask.bool()
    if length == 1:
        return valid[:, None, None, :], False  # a decoding step's padding
    queries = torch.arange(past, past + length, device=device).expand(len(valid), -1)
    return causal_mask(queries, valid), False


def causal_mask(queries: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """SDPA's boolean mask (B, 1, Q, S) for queries at positions (B, Q) over a sequence's S keys, `valid` (B, S)
    where they are not padding: the causal keys that are not padding, and each query itself, so that no padded
    query sees no key (NaN where transformers gives finite values; a padded position is masked for every other
    query, so its values reach no other token)."""
    keys = torch.arange(valid.shape[1], device=valid.device)
    causal = keys[None, None, :] <= queries[:, :, None]
    return ((causal & valid[:, None, :]) | (keys[None, None, :] == queries[:, :, None])).unsqueeze(1)


def lean_forward(
    model: LlamaForCausalLM,
    adapter: PrefixAdapter | None,
    *,
    input_ids: torch.Tensor | None = None,
    inputs_embeds: torch.Tensor | None = None,
    cache: DynamicCache | None = None,
    past_key_values: DynamicCache | None = None,
    position_ids: torch.Tensor | None = None,
    attention_mask: torch.Tensor | None = None,
    use_cache: bool | None = None,
    logits_to_keep: int = 0,
    compiled_steps: bool = False,
    **_: Any,
) -> CausalLMOutputWithPast:
    """LlamaForCausalLM.forward for what `_lean_applies` admits: tokens (B, S) or embeddings (B, S, D) -> logits
    (B, S or logits_to_keep, V), and the cache extended by them (made, as transformers does, when none is given and
    the model uses one); with `compiled_steps`, a single-row decoding step runs compiled."""
    cache = cache if cache is not None else past_key_values
    if cache is None and (use_cache if use_cache is not None else model.config.use_cache):
        cache = DynamicCache(config=model.config)
    hidden = model.model.embed_tokens(input_ids) if inputs_embeds is None else inputs_embeds
    batch, length = hidden.shape[:2]
    past = cache.get_seq_length() if cache is not None else 0
    if compiled_steps and cache is not None and length == 1 and past > 0:
        from embodiedgpt.models.static_decoding import static_step  # it imports this module

        logits = static_step(model, adapter, hidden, cache, position_ids, attention_mask)
        if logits is not None:
            return CausalLMOutputWithPast(logits=logits, cache=cache)
    if adapter is not None and adapter.adds_nothing():
        adapter = None  # gates at zero (a fresh model's): 15 % of a demo decoding step for exactly nothing
    if position_ids is None:
        position_ids = torch.arange(past, past + length, device=hidden.device).expand(batch, -1)
    cos, sin = rotary_factors(model, hidden, position_ids)
    mask, causal = _attention_mask(attention_mask, length, past, hidden.device)
    few_rows = _few_rows(hidden)

    def attend(index: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
        if cache is not None:
            k, v = _append(cache, index, k, v)
        return attention(q, k, v, scale=scale, mask=mask, causal=causal)

    with bf16_products_in_fp32(bf16_on_cpu(hidden) and batch * length >= MIN_ROWS):  # acts only without bf16 units
        for index, layer in enumerate(model.model.layers):
            hidden = decoder_layer(layer, index, adapter, hidden, (cos, sin), attend, few_rows)
        hidden = _rms(hidden[:, -logits_to_keep:] if logits_to_keep else hidden, model.model.norm, few_rows)
        logits = _linear(hidden, model.lm_head, few_rows)
    return CausalLMOutputWithPast(logits=logits, cache=cache)


Attend = Callable[[int, torch.Tensor, torch.Tensor, torch.Tensor, float], torch.Tensor]


def decoder_layer(
    layer: LlamaDecoderLayer,
    index: int,
    adapter: PrefixAdapter | None,
    hidden: torch.Tensor,
    rotary: tuple[torch.Tensor, torch.Tensor],
    attend: Attend,
    few_rows: bool,
    prompt_keys_values: Sequence[tuple[torch.Tensor, torch.Tensor]] | None = None,
    at: torch.Tensor | None = None,
) -> torch.Tensor:
    """Decoder layer `index` over `hidden` (B, S, D) with the adapter's prompt attention joined before `o_proj`;
    `attend(layer index, q, k, v, scale)` (rotated (B, H, Q, d) queries, (B, Hkv, S, d) keys and values) gives the
    attention's output and keeps the keys and values where the caller's cache wants them; `few_rows`: the rows
    through the row kernels (`_few_rows`). `prompt_keys_values`, one pair per adapted layer, saves the adapter's
    cache lookup (a compiled step cannot trace it). With `at` (B, Q) positions, the queries, `o_proj` and the MLP
    run there alone (the keys and values everywhere) and the layer gives (B, Q, D): the last layer of a loss that
    reads a few positions."""
    attention, mlp = layer.self_attn, layer.mlp
    d = attention.head_dim
    cos, sin = rotary  # (B or 1, 1, S, d)
    normed = _rms(hidden, layer.input_layernorm, few_rows)
    k = _heads(_linear(normed, attention.k_proj, few_rows), d)  # (B, Hkv, S, d)
    v = _heads(_linear(normed, attention.v_proj, few_rows), d)
    k = _rotated(k, cos, sin)
    if at is not None:
        hidden, normed = (_take(t, at, dim=1) for t in (hidden, normed))
        cos, sin = (_take(t.expand(len(at), -1, -1, -1), at, dim=2) for t in (cos, sin))
    q = _heads(_linear(normed, attention.q_proj, few_rows), d)  # (B, H, Q, d)
    q = _rotated(q, cos, sin)
    out = attend(index, q, k, v, attention.scaling)
    if adapter is not None and adapter.enabled and index >= adapter.first_layer:
        prompt = index - adapter.first_layer
        given = prompt_keys_values[prompt] if prompt_keys_values is not None else None
        out = out + adapter.prompt_attention(attention, prompt, q, given, few_rows=few_rows)
    hidden = hidden + _linear(out.transpose(1, 2).flatten(2), attention.o_proj, few_rows)
    normed = _rms(hidden, layer.post_attention_layernorm, few_rows)
    gated = mlp.act_fn(_linear(normed, mlp.gate_proj, few_rows)) * _linear(normed, mlp.up_proj, few_rows)
    return hidden + _linear(gated, mlp.down_proj, few_rows)


def rotary_factors(
    model: LlamaForCausalLM, hidden: torch.Tensor, positions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rotary factors (B or 1, 1, S, d) of `positions` (B or 1, S) for `decoder_layer`: cos, and sin with its
    first half negated, so that a rotation is `x * cos + x.roll(d // 2, -1) * sin`, transformers' `x * cos +
    rotate_half(x) * sin` to the bit (-a * b is a * -b) in three operations fewer."""
    cos, sin = (t.unsqueeze(1) for t in model.model.rotary_emb(hidden, positions))
    half = sin.shape[-1] // 2
    return cos, torch.cat([-sin[..., :half], sin[..., half:]], dim=-1)


def _rotated(x: torch.Tensor, cos: torch.Tensor, signed_sin: torch.Tensor) -> torch.Tensor:
    return x * cos + x.roll(x.shape[-1] // 2, -1) * signed_sin


def _heads(x: torch.Tensor, head_dim: int) -> torch.Tensor:
    """(B, S, H * d) -> (B, H, S, d)."""
    return x.view(*x.shape[:2], -1, head_dim).transpose(1, 2)


def _take(x: torch.Tensor, at: torch.Tensor, dim: int) -> torch.Tensor:
    """x's entries at positions `at` (B, Q) along `dim` (1 or 2; the trailing dimensions kept)."""
    index = at.view(*at.shape[:1], *([1] * (dim - 1)), at.shape[1], *([1] * (x.dim() - dim - 1)))
    return x.gather(dim, index.expand(*x.shape[:dim], -1, *x.shape[dim + 1 :]))
