"""The paper's recipe (appendix A): AdamW with betas (0.9, 0.98) and weight decay 0.05, a linear warm-up over 5 %
of the steps to a peak learning rate of 2e-5, then cosine decay. No weight decay on norms, biases and the
adapter's gates (decaying a zero-initialised gate would only pull the adapter back to "off")."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from embodiedgpt.configuration import Config, at_least, greater_than, rule


@dataclass(frozen=True)
class OptimConfig(Config):
    section = "optimiser"
    lr: float = 2e-5
    betas: tuple[float, float] = (0.9, 0.98)
    weight_decay: float = 0.05
    warmup_fraction: float = 0.05

    def problems(self) -> list[str]:
        problems = greater_than(self, 0, "lr") + at_least(self, 0, "weight_decay")
        problems += rule(
            0 <= self.warmup_fraction < 1, f"warmup_fraction must be in [0, 1), got {self.warmup_fraction}"
        )
        return problems + rule(all(0 <= b < 1 for b in self.betas), f"betas must each be in [0, 1), got {self.betas}")


def decays(name: str, parameter: torch.Tensor) -> bool:
    """Weight decay applies to weight matrices, not to norms, biases, gates or other vectors."""
    lowered = name.lower()
    return parameter.ndim >= 2 and "norm" not in lowered and not lowered.endswith("bias") and "gates" not in lowered


def parameter_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if not trainable:
        raise ValueError("the model has no trainable parameters (apply a stage first)")
    decay = [p for n, p in trainable if decays(n, p)]
    rest = [p for n, p in trainable if not decays(n, p)]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def build_optimizer(model: torch.nn.Module, config: OptimConfig) -> torch.optim.AdamW:
    """AdamW over the parameter groups; `foreach`: one multi-tensor kernel per update, which torch enables by
    default only on GPUs (on CPU the per-tensor loop cost the demo's steps ~75 ms each; the same arithmetic)."""
    groups = parameter_groups(model, config.weight_decay)
    return torch.optim.AdamW(groups, lr=config.lr, betas=config.betas, foreach=True)


def warmup_steps(total_steps: int, warmup_fraction: float) -> int:
    return math.ceil(warmup_fraction * total_steps)


def build_schedule(optimizer: torch.optim.Optimizer, total_steps: int, config: OptimConfig) -> Any:
    """transformers' cosine schedule with linear warm-up (to 0 at `total_steps`)."""
    from transformers import get_cosine_schedule_with_warmup

    if total_steps < 1:
        raise ValueError(f"total_steps {total_steps}: expected at least 1")
    return get_cosine_schedule_with_warmup(optimizer, warmup_steps(total_steps, config.warmup_fraction), total_steps)
