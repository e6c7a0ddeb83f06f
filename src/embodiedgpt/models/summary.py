"""Parameter counts per module of a config, as a Markdown table, built on the meta device (no memory, any size)."""

from __future__ import annotations

import torch

from embodiedgpt.configs import EmbodiedGPTConfig
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration


def parameter_table(config: EmbodiedGPTConfig) -> str:
    with torch.device("meta"):
        model = EmbodiedGPTForConditionalGeneration(config, load_pretrained_llm=False)
    counts = model.parameter_counts()
    rows = ["| module | parameters | trainable |", "|---|---:|---:|"]
    for name, c in counts.items():
        rows.append(f"| {name} | {c['total']:,} | {c['trainable']:,} |")
    total = sum(c["total"] for c in counts.values())
    trainable = sum(c["trainable"] for c in counts.values())
    rows.append(f"| **total** | {total:,} | {trainable:,} |")
    return "\n".join(rows)
