"""Greedy search and sampling for `EmbodiedGPTForConditionalGeneration.generate`, in a loop of our own.

transformers' `generate` costs about as much per step as a compiled decoding step of the demo preset
(models/static_decoding.py): preparing each step's inputs, checking its signature, updating its keyword arguments,
running its logits processors and stopping criteria through their generic interfaces. This loop does what
`generate` does for the calls `EmbodiedGPT.generate` makes (prompt embeddings, no beams) with the same pieces where
they decide the tokens: transformers' own warpers (temperature, top-k, top-p, in `generate`'s order), its stop-string
and end-token criteria, one `torch.multinomial` a step when sampling (so a seed gives the same draws), padding after
a row's end and the same position ids, so that the tokens are transformers' (tests/test_decoding_loop.py: greedy,
seeded sampling, padded batches, stop strings, end tokens, streamers). A model whose generation config asks for
more (a repetition penalty, bad words ...) is left to `generate` (`plain_generation_config`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from transformers import (
    DynamicCache,
    GenerationConfig,
    LlamaForCausalLM,
    LogitsProcessor,
    LogitsProcessorList,
    StoppingCriteriaList,
    TemperatureLogitsWarper,
    TopKLogitsWarper,
    TopPLogitsWarper,
)
from transformers.generation.stopping_criteria import EosTokenCriteria, StopStringCriteria

# the fields of a generation config that this loop follows or that the calls of EmbodiedGPT.generate override;
# a model whose config sets any other away from its default (to something other than off) goes through
# transformers' generate
_FOLLOWED = frozenset(
    {"bos_token_id", "eos_token_id", "pad_token_id", "max_length", "do_sample", "temperature", "top_p", "top_k",
     "use_cache", "transformers_version", "_from_model_config"}
)  # fmt: skip


def plain_generation_config(config: GenerationConfig) -> bool:
    """Whether `generate` with this model config would do nothing beyond what `decode` does."""
    return all(name in _FOLLOWED or value in (None, False) for name, value in config.to_diff_dict().items())


def sampling_warpers(temperature: float, top_p: float, top_k: int) -> list[LogitsProcessor]:
    """transformers' warpers for these settings, in the order `generate` applies them."""
    warpers: list[LogitsProcessor] = []
    if temperature != 1.0:
        warpers.append(TemperatureLogitsWarper(temperature))
    if top_k != 0:
        warpers.append(TopKLogitsWarper(top_k=top_k, min_tokens_to_keep=1))
    if top_p < 1.0:
        warpers.append(TopPLogitsWarper(top_p=top_p, min_tokens_to_keep=1))
    return warpers


@torch.no_grad()
def decode(
    model: LlamaForCausalLM,
    inputs_embeds: torch.Tensor,
    attention_mask: torch.Tensor,
    *,
    max_new_tokens: int,
    processors: LogitsProcessorList,
    do_sample: bool = False,
    eos_token_id: int | Sequence[int] | None = None,
    pad_token_id: int = 0,
    stop_strings: Sequence[str] | None = None,
    tokenizer: Any = None,
    streamer: Any = None,
    shared: int = 0,
) -> torch.Tensor:
    """New token ids (B, <= max_new_tokens) after the prompt `inputs_embeds` (B, S, D), padded where
    `attention_mask` (B, S) is 0 (on the left, or after the shared tokens). `processors` turn each step's float32
    logits into scores (the caller's, then the sampling warpers); rows that have ended get `pad_token_id` until
    every row has. `shared`: the leading tokens are the same in every row (and not padding), so the prompt pass
    runs them once, for one row, and repeats their keys and values over the batch (a batch's system prompt)."""
    batch = inputs_embeds.shape[0]
    device = inputs_embeds.device
    criteria = StoppingCriteriaList()
    if stop_strings:
        criteria.append(StopStringCriteria(tokenizer=tokenizer, stop_strings=list(stop_strings)))
    if eos_token_id is not None:
        criteria.append(EosTokenCriteria(eos_token_id=torch.tensor(eos_token_id, device=device)))
    tokens = torch.zeros(batch, 0, dtype=torch.long, device=device)
    if streamer is not None:
        streamer.put(tokens.cpu())  # what generate hands a streamer first: the prompt's ids (none here)
    unfinished = torch.ones(batch, dtype=torch.long, device=device)
    mask = attention_mask
    position = (mask.long().cumsum(-1) - 1).masked_fill(mask == 0, 0)
    cache = DynamicCache(config=model.config)
    if shared:
        prefix = inputs_embeds[:1, :shared]
        model(inputs_embeds=prefix, position_ids=position[:1, :shared], cache=cache, use_cache=True, logits_to_keep=1)
        cache.batch_repeat_interleave(batch)
    outputs = model(
        inputs_embeds=inputs_embeds[:, shared:], attention_mask=mask, position_ids=position[:, shared:],
        cache=cache, use_cache=True, logits_to_keep=1,
    )  # fmt: skip
    position = position[:, -1:]
    for step in range(max_new_tokens):
        logits = outputs.logits[:, -1].to(dtype=torch.float32, copy=True)
        scores = processors(tokens, logits)  # type: ignore[arg-type]  # typed LongTensor / FloatTensor there
        if do_sample:
            chosen = torch.multinomial(torch.softmax(scores, dim=-1), num_samples=1).squeeze(1)
        else:
            chosen = torch.argmax(scores, dim=-1)
        if eos_token_id is not None:
            chosen = chosen * unfinished + pad_token_id * (1 - unfinished)
        tokens = torch.cat([tokens, chosen[:, None]], dim=-1)
        if streamer is not None:
            streamer.put(chosen.cpu())
        if criteria:
            unfinished = unfinished & ~criteria(tokens, scores)
        if step == max_new_tokens - 1 or not bool(unfinished.max()):
            break
        mask = torch.cat([mask, mask.new_ones(batch, 1)], dim=-1)
        position = position + 1
        outputs = model(
            input_ids=chosen[:, None], attention_mask=mask, position_ids=position, cache=cache,
            use_cache=True,
        )  # fmt: skip
    if streamer is not None:
        streamer.end()
    return tokens
