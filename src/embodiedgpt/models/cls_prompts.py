"""Multi-level CLS prompts: the CLS token of several ViT depths, each through its own LayerNorm, then one MLP
(width / 4, SiLU) into the former's width and a LayerNorm. They are prepended to the former's queries, so the LLM
sees K + N visual prompts. The paper's released weights carry four (ViT-g layers 9/19/29/39); off by default.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from embodiedgpt.configs import VisionConfig


class LevelTokens(nn.Module):
    def __init__(self, vision: VisionConfig, former_hidden_size: int) -> None:
        super().__init__()
        width, eps = vision.hidden_size, vision.layer_norm_eps
        self.layer_norms = nn.ModuleList(nn.LayerNorm(width, eps=eps) for _ in vision.cls_layers)
        self.fc1 = nn.Linear(width, width // 4)
        self.fc2 = nn.Linear(width // 4, former_hidden_size)
        self.layernorm = nn.LayerNorm(former_hidden_size, eps=eps)

    def forward(self, cls: torch.Tensor) -> torch.Tensor:
        """(B, K, Dv) CLS tokens, one per level -> (B, K, D) prompts in the former's width."""
        if cls.shape[1] != len(self.layer_norms):
            raise ValueError(f"{cls.shape[1]} CLS levels given; the model has {len(self.layer_norms)}")
        cls = cls.to(self.fc1.weight.dtype)
        normed = torch.stack([norm(cls[:, k]) for k, norm in enumerate(self.layer_norms)], dim=1)
        return self.layernorm(self.fc2(F.silu(self.fc1(normed))))
