"""The Embodied-former: learnable queries that read the visual tokens through cross-attention and share
self-attention with text tokens (an instruction for language output, the generated plan for control).

The layers are transformers' `InstructBlipQFormerModel`, the instruction-aware Q-Former whose layout matches the
paper's description (cross-attention every k-th layer, for the query positions only), so InstructBLIP / BLIP-2
Q-Former weights map onto it. Only the query positions are returned: z (B, N, D).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn
from transformers import InstructBlipQFormerConfig, InstructBlipQFormerModel

from embodiedgpt.configs import FormerConfig
from embodiedgpt.models.attention import IMPLEMENTATION


def hf_former_config(config: FormerConfig, encoder_hidden_size: int) -> InstructBlipQFormerConfig:
    return InstructBlipQFormerConfig(
        vocab_size=config.vocab_size,
        hidden_size=config.hidden_size,
        num_hidden_layers=config.num_hidden_layers,
        num_attention_heads=config.num_attention_heads,
        intermediate_size=config.intermediate_size,
        hidden_dropout_prob=config.dropout,
        attention_probs_dropout_prob=config.dropout,
        max_position_embeddings=config.max_position_embeddings,
        layer_norm_eps=config.layer_norm_eps,
        pad_token_id=config.pad_token_id,
        cross_attention_frequency=config.cross_attention_frequency,
        encoder_hidden_size=encoder_hidden_size,
    )


class EmbodiedFormer(nn.Module):
    def __init__(self, config: FormerConfig, visual_hidden_size: int) -> None:
        super().__init__()
        self.config = config
        self.query_tokens = nn.Parameter(torch.randn(1, config.num_query_tokens, config.hidden_size) * 0.02)
        self.qformer = InstructBlipQFormerModel(hf_former_config(config, visual_hidden_size))
        self.qformer.set_attn_implementation(IMPLEMENTATION)  # SDPA but where half-precision training pays

    def forward(
        self,
        visual_tokens: torch.Tensor,
        text_ids: torch.Tensor | None = None,
        text_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """visual (B, L, Dv), text ids (B, S) or None -> z (B, N, D) at the query positions. A former without
        text input (`text_input=False`, the BLIP-2 layout) reads the pixels alone, as it was trained to."""
        if not self.config.text_input:
            text_ids = text_mask = None
        batch = visual_tokens.shape[0]
        queries = self.query_tokens.expand(batch, -1, -1)
        mask = None
        if text_ids is not None:
            if text_ids.shape[0] != batch:
                raise ValueError(f"former text batch {text_ids.shape[0]} does not match visual batch {batch}")
            if int(text_ids.max()) >= self.config.vocab_size or int(text_ids.min()) < 0:
                raise ValueError(f"former text ids must lie in [0, {self.config.vocab_size}); check the tokenizer")
            text_mask = torch.ones_like(text_ids) if text_mask is None else text_mask
            query_mask = torch.ones(batch, queries.shape[1], dtype=text_mask.dtype, device=text_mask.device)
            mask = torch.cat([query_mask, text_mask], dim=1)  # (B, N + S)
        dtype = self.query_tokens.dtype
        with _last_text_feed_forward_skipped(self.qformer):
            output = self.qformer(
                input_ids=text_ids,
                attention_mask=mask,
                query_embeds=queries,
                encoder_hidden_states=visual_tokens.to(dtype),
            )
        return output.last_hidden_state[:, : queries.shape[1]]  # (B, N, D)


@contextmanager
def _last_text_feed_forward_skipped(qformer: InstructBlipQFormerModel) -> Iterator[None]:
    """Only the queries leave the former, so the text tokens' feed-forward in its last layer reaches nothing (a
    third of that layer's work at the demo's sizes): transformers' layer runs it as `self.feed_forward_chunk`,
    which passes its input through for the duration. Every output the former returns is unchanged; the override
    is dropped afterwards, by whichever call ends first where calls overlap (the rest then run it in full)."""
    last = qformer.encoder.layer[-1]
    vars(last)["feed_forward_chunk"] = _passed_through
    try:
        yield
    finally:
        vars(last).pop("feed_forward_chunk", None)


def _passed_through(attention_output: torch.Tensor) -> torch.Tensor:
    return attention_output
