"""The training loss's pass of the LLaMA: transformers' arithmetic in our own tensor operations, with autograd,
doing only the work that the summed answer loss needs.

The matrix products of a training step already run near this CPU's peak (README, Training), so a faster step has
to do fewer of them. Three savings, each exact up to float rounding (tests/test_answer_loss.py):

- the leading tokens that every row shares (the system prompt) run once, for one row; the rows' own tokens read
  that row's keys and values expanded over the batch, so autograd sums the rows' gradients into a trained LLM;
  of a frozen one (a frozen embedding table) the system prompt is a constant, with no backward pass;
- the adapter's prompt attention reads the layer's own rotated queries and joins the attention's output before
  `o_proj` (transformers' forward hooks projected the queries a second time and ran `o_proj` on it again), and is
  left out where it adds nothing: gates at zero that nothing trains (stage 1; tanh(0) = 0);
- the last layer runs its queries, `o_proj` and MLP only at the positions that predict a labelled token, a
  quarter of a stage-1 row's own tokens: no later layer reads the others (its keys and values run everywhere);
  and no layer runs the tokens after the last such position of the batch (the final end-of-answer token).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from transformers import LlamaForCausalLM

from embodiedgpt.models.attention import attention
from embodiedgpt.models.lean_llama import (
    _rms,
    causal_mask,
    decoder_layer,
    rotary_factors,
    supports_lean_inference,
)

if TYPE_CHECKING:
    from embodiedgpt.models.language import PrefixAdapter


def supports_lean_training(model: LlamaForCausalLM) -> bool:
    """A plain LLaMA on one device (`supports_lean_inference`) without attention dropout in training (the lean
    pass has none)."""
    return supports_lean_inference(model) and not (model.training and model.config.attention_dropout)


def summed_answer_loss(
    model: LlamaForCausalLM,
    adapter: PrefixAdapter | None,
    embeds: torch.Tensor,
    attention_mask: torch.Tensor | None,
    labels: torch.Tensor,
    shared: int,
) -> torch.Tensor:
    """The next-token cross-entropy summed over the labelled tokens, in fp32, of embeddings (B, S, D) whose first
    `shared` tokens are the same in every row (and unpadded) and are `model`'s token embeddings (no visual prompt
    among them: their gradient, if any, is the embedding table's); `labels` (B, S) carry -100 where there is none.
    The position that predicts the first labelled token must come after the shared ones."""
    batch, length = embeds.shape[:2]
    predicting = labels[:, 1:] != -100  # (B, S - 1): position p predicts token p + 1
    if bool(predicting[:, :shared].any()) or shared >= length:
        raise ValueError(f"a labelled token is predicted inside the {shared} shared tokens")
    if adapter is not None and adapter.adds_nothing():
        adapter = None
    layers = model.model.layers
    positions = torch.arange(length, device=embeds.device)
    cos, sin = rotary_factors(model, embeds, positions[None])  # (1, 1, S, d)
    prefix: list[tuple[torch.Tensor, torch.Tensor]] = []
    if shared:

        def keep(index: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
            prefix.append((k, v))
            return attention(q, k, v, scale=scale, causal=True)

        hidden = embeds[:1, :shared]
        if not model.get_input_embeddings().weight.requires_grad:
            hidden = hidden.detach()  # constants: a frozen LLM's system prompt then has no backward pass
        for index, layer in enumerate(layers):
            hidden = decoder_layer(
                layer, index, adapter, hidden, (cos[..., :shared, :], sin[..., :shared, :]), keep, False
            )
    at, answered = _predicting_positions(predicting[:, shared:])  # in the rows' own coordinates
    end = shared + int(at.max()) + 1  # the tokens after the last predicting one reach no loss: left out
    valid = (
        attention_mask[:, :end].bool() if attention_mask is not None else embeds.new_ones(batch, end, dtype=torch.bool)
    )
    own = positions[shared:end]
    masks = (
        causal_mask(own[None].expand(batch, -1), valid),
        causal_mask(at + shared, valid),
    )  # every layer's, the last one's

    def attend(index: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
        if prefix:
            past_k, past_v = prefix[index]
            k = torch.cat([past_k.expand(batch, -1, -1, -1), k], dim=2)
            v = torch.cat([past_v.expand(batch, -1, -1, -1), v], dim=2)
        return attention(q, k, v, scale=scale, mask=masks[index == len(layers) - 1])

    rotary = (cos[..., shared:end, :], sin[..., shared:end, :])
    hidden = embeds[:, shared:end]
    for index, layer in enumerate(layers):
        last = index == len(layers) - 1
        hidden = decoder_layer(layer, index, adapter, hidden, rotary, attend, False, at=at if last else None)
    logits = model.lm_head(_rms(hidden[answered], model.model.norm))
    targets = labels[:, shared + 1 :].gather(1, at)[answered]
    return F.cross_entropy(logits.float(), targets, reduction="sum")


def _predicting_positions(predicting: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, Q) positions, each row's predicting ones first in order (Q the most of any row; the rest of a row
    repeats position 0), and which of them are real (B, Q)."""
    counts = predicting.sum(1)
    width = max(int(counts.max()), 1)
    order = torch.sort((~predicting).to(torch.uint8), dim=1, stable=True).indices[:, :width]
    answered = torch.arange(width, device=predicting.device) < counts[:, None]
    return order.masked_fill(~answered, 0), answered
