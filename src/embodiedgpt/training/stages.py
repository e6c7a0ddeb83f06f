"""Which parameters train in each stage (sections 3.1 and 3.3). Everything else is frozen, and only the trained
parameters are saved as the stage's delta.

    stage 0  text-only instruction tuning of the LLaMA
    stage 1  image-text alignment: the Embodied-former (queries included), the multi-level CLS prompts where the
             model has them (`vision.cls_layers`), and the language projection
    stage 2  instruction tuning: the language projection and the prefix adapter
    stage 3  embodied chain of thought on video: the Conv3D video patch embedding, the projection, the adapter
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

STAGE_MODULES: dict[int, tuple[str, ...]] = {
    0: ("language_model",),
    1: ("former", "level_tokens", "language_projection"),
    2: ("language_projection", "adapter"),
    3: ("vision.video_patch_embedding", "language_projection", "adapter"),
}


def _check_stage(stage: int) -> None:
    if stage not in STAGE_MODULES:
        raise ValueError(f"stage {stage!r}: expected one of {sorted(STAGE_MODULES)}")


def trains_in_stage(name: str, stage: int, extra: Sequence[str] = ()) -> bool:
    """Whether parameter `name` trains in `stage`; `extra` adds module prefixes (the demo, which has no pretrained
    towers to freeze, trains the vision encoder and the LLM too)."""
    _check_stage(stage)
    return any(name == prefix or name.startswith(prefix + ".") for prefix in (*STAGE_MODULES[stage], *extra))


def trainable_parameter_names(model: torch.nn.Module, stage: int, extra: Sequence[str] = ()) -> list[str]:
    names = [name for name, _ in model.named_parameters() if trains_in_stage(name, stage, extra)]
    if not names:
        raise ValueError(f"stage {stage}: the model has none of {STAGE_MODULES[stage]}")
    known = {name for name, _ in model.named_parameters()}
    unknown = [p for p in extra if not any(n == p or n.startswith(p + ".") for n in known)]
    if unknown:
        raise ValueError(f"extra trainable modules {unknown} are not in the model")
    return names


def apply_stage(model: torch.nn.Module, stage: int, extra: Sequence[str] = ()) -> list[str]:
    """Freeze everything but the stage's parameters (and `extra`); returns the trained names."""
    names = set(trainable_parameter_names(model, stage, extra))
    for name, parameter in model.named_parameters():
        parameter.requires_grad_(name in names)
    return sorted(names)


def stage_delta(state: Mapping[str, torch.Tensor], stage: int, extra: Sequence[str] = ()) -> dict[str, torch.Tensor]:
    """The stage's trained tensors of a model state: what a stage checkpoint stores."""
    return {name: tensor for name, tensor in state.items() if trains_in_stage(name, stage, extra)}


def train_mode(model: torch.nn.Module) -> None:
    """Train mode for what trains, eval mode for every frozen module (one with parameters, none of them trained):
    frozen towers keep their dropout off, as they run at inference. Parameter-free modules (dropout, activations)
    follow the module around them."""
    model.train()
    for module in model.modules():
        parameters = list(module.parameters())
        if parameters and not any(p.requires_grad for p in parameters):
            module.eval()
