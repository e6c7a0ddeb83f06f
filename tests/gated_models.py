"""Models whose adapter changes the logits: at initialisation its gates are zero, and a test of a path through the
adapter would pass with the adapter ignored."""

from __future__ import annotations

import torch

from embodiedgpt import EmbodiedGPTForConditionalGeneration


def open_gates(model: EmbodiedGPTForConditionalGeneration, seed: int = 1) -> EmbodiedGPTForConditionalGeneration:
    """`model` with its adapter's gates opened (seeded): its prompts then change the logits."""
    assert model.adapter is not None
    with torch.no_grad():
        gates = torch.randn(model.adapter.gates.shape, generator=torch.Generator().manual_seed(seed))
        model.adapter.gates.copy_(gates)
    return model
