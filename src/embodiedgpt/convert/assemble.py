"""Loading converted tensors into a freshly built model: every tensor of ours is mapped, derived by a rule, left
to a stated initialisation rule, or reported missing; every source tensor is used, ignored for a reason, or
reported unexpected."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from embodiedgpt.convert.conversion_report import ConversionReport
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration


@dataclass
class Mapping:
    """Source tensors under our names, and what to say about every other name."""

    tensors: dict[str, torch.Tensor] = field(default_factory=dict)  # ours -> tensor
    origin: dict[str, str] = field(default_factory=dict)  # ours -> source name
    derived: dict[str, str] = field(default_factory=dict)  # ours -> the rule that computed it from the source
    rules: dict[str, str] = field(default_factory=dict)  # prefix of ours -> why the model's own init is right
    ignored: dict[str, str] = field(default_factory=dict)  # source name -> why it is not needed
    unmapped: list[str] = field(default_factory=list)  # source names with no counterpart

    def add(self, ours: str, tensor: torch.Tensor, source: str) -> None:
        if ours in self.tensors:
            raise ValueError(f"two source tensors map onto {ours}: {self.origin[ours]} and {source}")
        self.tensors[ours], self.origin[ours] = tensor, source

    def derive(self, ours: str, tensor: torch.Tensor, rule: str) -> None:
        self.tensors[ours], self.origin[ours], self.derived[ours] = tensor, rule, rule

    def rule_for(self, key: str) -> str | None:
        return next((why for prefix, why in self.rules.items() if key.startswith(prefix)), None)


def assemble(
    model: EmbodiedGPTForConditionalGeneration, mapping: Mapping, report: ConversionReport, *, allow_partial: bool
) -> None:
    """Fill `report`, refuse an incomplete load unless `allow_partial`, then load the tensors into `model`."""
    target = model.state_dict()
    load: dict[str, torch.Tensor] = {}
    for key, expected in target.items():
        if model._is_tied(key):
            continue
        if key in mapping.tensors:
            tensor = mapping.tensors[key]
            if tensor.shape != expected.shape:
                report.mismatched.append(
                    f"{key} <- {mapping.origin[key]}: {tuple(tensor.shape)} vs ours {tuple(expected.shape)}"
                )
                continue
            load[key] = tensor.to(expected.dtype)
            if key in mapping.derived:
                report.initialised[key] = mapping.derived[key]
            else:
                report.mapped[key] = mapping.origin[key]
        elif (rule := mapping.rule_for(key)) is not None:
            report.initialised[key] = rule
        else:
            report.missing.append(key)
    report.unexpected = sorted(
        [*mapping.unmapped, *(mapping.origin[k] for k in mapping.tensors if k not in target and not model._is_tied(k))]
    )
    report.ignored = dict(mapping.ignored)
    report.check(allow_partial)
    model.load_state_dict(load, strict=False)


def pad_rows(tensor: torch.Tensor, rows: int) -> torch.Tensor:
    """An embedding matrix grown to `rows`, the new rows set to the mean of the existing ones (which keeps the
    first logits of a new token at the average, as transformers' resize does); existing rows are untouched."""
    extra = rows - tensor.shape[0]
    if extra <= 0:
        return tensor
    mean = tensor.float().mean(dim=0, keepdim=True).to(tensor.dtype)
    return torch.cat([tensor, mean.expand(extra, -1)], dim=0)
