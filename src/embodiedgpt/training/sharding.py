"""Model and optimiser state under every strategy through one API (torch.distributed.checkpoint.state_dict): full
tensors on CPU whether the model is whole (one process, data parallel) or sharded with FSDP2 (`fully_shard`, for
the 7B preset, where stage 0 trains all of LLaMA). Checkpoints therefore look the same whatever wrote them.

FSDP shards each LLaMA layer and the rest at the root (the vision tower stays whole); it averages gradients over
ranks, so the trainer scales its loss by the world size to keep the sum the data-parallel path computes.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.distributed.checkpoint.state_dict import (
    StateDictOptions,
    get_model_state_dict,
    get_optimizer_state_dict,
    set_model_state_dict,
    set_optimizer_state_dict,
)

from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration

STRATEGIES = ("ddp", "fsdp")
FULL = StateDictOptions(full_state_dict=True, cpu_offload=True)


def shard(model: EmbodiedGPTForConditionalGeneration) -> list[torch.nn.Parameter]:
    """FSDP2 over each LLaMA layer, then the root (former, projection, adapter, embeddings). The vision tower stays
    whole on every rank: only ranks with images in a micro-batch run it, and sharded layers would need every rank
    to take part. Returns the parameters FSDP leaves alone (their gradients are the caller's to reduce)."""
    from torch.distributed.fsdp import fully_shard

    for layer in model.language_model.model.layers:
        fully_shard(layer)
    ignored = list(model.vision.parameters())
    fully_shard(model, ignored_params=set(ignored))
    return ignored


def full_model_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """Every tensor, whole, on CPU (a collective under FSDP: all ranks call it; rank 0 gets the tensors)."""
    return dict(get_model_state_dict(model, options=FULL))  # type: ignore[arg-type]


def full_optimizer_state(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict[str, Any]:
    """Optimiser state keyed by parameter name, whole, on CPU (a collective under FSDP)."""
    return get_optimizer_state_dict(model, optimizer, options=FULL)


def load_full_state(
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    delta: dict[str, torch.Tensor],
    optimizer_state: dict[str, Any],
) -> None:
    """The inverse of the two above, on every rank (each keeps its own shard). Not strict about the optimiser: a
    trainable parameter that has had no gradient yet (stage 1's video embedding, on images alone) has no state in
    AdamW, so none was saved, and it gets none back, as in the run that wrote the checkpoint."""
    options = StateDictOptions(full_state_dict=True, strict=False)
    set_model_state_dict(model, dict(delta), options=options)
    set_optimizer_state_dict(model, optimizer, optimizer_state, options=options)
