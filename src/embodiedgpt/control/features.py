"""Observation features for the policy, per variant (section 4.3 and its ablations), by one code path:

    variant          Embodied-former text                 model
    embodiedgpt      the plan the model generates          EmbodiedGPT
    no-closed-loop   none (queries read the image alone)   EmbodiedGPT
    no-cot           the plan the model generates          a model trained on captions only
    blip2            the task instruction                  a model trained on captions only (BLIP-2 [Ego4D]-style)
    r3m              - (no former: ResNet and proprio)     -

features = [z_instance (N x D flattened, or the mean over queries), z_global (ResNet, pooled)]; the policy head
adds proprioception. The plan is generated once per episode with the chain-of-thought prompt (Listing 1 plus the
task) on the demonstration's keyframes or on the first observation, and cached.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from embodiedgpt.inference import plan_prompt
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.models.policy import GlobalEncoder
from embodiedgpt.processing.processor import Message

TextSource = Literal["plan", "task"] | None
Pooling = Literal["flatten", "mean"]


@dataclass(frozen=True)
class Variant:
    name: str
    uses_former: bool
    text: TextSource
    caption_model: bool  # the model is the captions-only one


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("embodiedgpt", True, "plan", False),
        Variant("no-closed-loop", True, None, False),
        Variant("no-cot", True, "plan", True),
        Variant("blip2", True, "task", True),
        Variant("r3m", False, None, False),
    )
}


def variant(name: str) -> Variant:
    if name not in VARIANTS:
        raise ValueError(f"variant {name!r}: expected one of {', '.join(VARIANTS)}")
    return VARIANTS[name]


class FeatureExtractor:
    """Images (B, H, W, 3) uint8 and one text per row -> features (B, F) float32, under one precision."""

    def __init__(
        self,
        variant_name: str,
        global_encoder: GlobalEncoder,
        model: EmbodiedGPTForConditionalGeneration | None = None,
        *,
        pooling: Pooling = "flatten",
        dtype: torch.dtype = torch.float32,
        plan_tokens: int = 96,
    ) -> None:
        self.variant = variant(variant_name)
        if self.variant.uses_former and (model is None or model.processor is None):
            raise ValueError(f"variant {variant_name!r} needs an EmbodiedGPT model folder with its processor")
        if pooling not in ("flatten", "mean"):
            raise ValueError(f"pooling {pooling!r}: expected 'flatten' or 'mean'")
        self.model = model.eval().to(dtype) if model is not None and self.variant.uses_former else None
        self.global_encoder = global_encoder.eval().to(dtype)
        self.pooling = pooling
        self.dtype = dtype
        self.plan_tokens = plan_tokens

    @property
    def dim(self) -> int:
        if self.model is None:
            return self.global_encoder.dim
        former = self.model.config.former
        queries = former.num_query_tokens if self.pooling == "flatten" else 1
        return queries * former.hidden_size + self.global_encoder.dim

    @torch.no_grad()
    def plan(self, frames: np.ndarray, task: str) -> str:
        """The model's chain-of-thought plan for `task` from an image (H, W, 3) or keyframes (T, H, W, 3)."""
        assert self.model is not None and self.model.processor is not None
        processor = self.model.processor
        visual = {"images": frames} if frames.ndim == 3 else {"videos": [list(frames)]}
        inputs = processor([[Message("human", plan_prompt(task))]], **visual)
        ids = self.model.generate(
            inputs["input_ids"],
            inputs["attention_mask"],
            inputs["pixel_values"].to(self.dtype),
            inputs.get("former_input_ids"),
            inputs.get("former_attention_mask"),
            max_new_tokens=self.plan_tokens,
        )
        return processor.decode(ids[0]) or task  # an empty generation falls back to the task itself

    def text_for(self, frames: np.ndarray, task: str) -> str | None:
        """What the former reads for an episode of `task` (frames: keyframes or the first observation)."""
        if self.variant.text == "plan":
            return self.plan(frames, task)
        return task if self.variant.text == "task" else None

    @torch.no_grad()
    def __call__(self, images: np.ndarray | torch.Tensor, texts: Sequence[str | None]) -> torch.Tensor:
        batch = torch.as_tensor(np.asarray(images)).permute(0, 3, 1, 2)  # (B, 3, H, W) uint8
        parts = []
        if self.model is not None:
            processor = self.model.processor
            assert processor is not None
            pixels = processor.preprocess_images(list(batch)).to(self.dtype)
            text = None if self.variant.text is None else [t or "" for t in texts]
            z = self.model.instance_features(pixels, text).float()  # (B, N, D)
            parts.append(z.flatten(1) if self.pooling == "flatten" else z.mean(1))
        parts.append(self.global_encoder(batch))
        return torch.cat(parts, dim=1)
