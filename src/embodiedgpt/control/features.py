"""Observation features for the policy, per variant (section 4.3 and its ablations), by one code path:

    variant          Embodied-former text                 model
    embodiedgpt      the plan the model generates          EmbodiedGPT
    no-closed-loop   none (queries read the image alone)   EmbodiedGPT
    no-cot           the plan the model generates          a model trained on captions only
    blip2            the task instruction                  a model trained on captions only (BLIP-2 [Ego4D]-style)
    r3m              - (no former: ResNet and proprio)     -

features = [z_instance (N x D flattened, or the mean over queries), z_global (ResNet, pooled)]; the policy head
adds proprioception. With `projected`, z_instance is taken after the language mapping layer (z'). Frozen by
default; the query tokens (and the mapping layer) can be fine-tuned with the policy on a copy (`trainable_copy`).
The plan is generated once per episode from its first observation with section 3.4's planning question, in
behaviour cloning and in rollouts alike, and cached.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from embodiedgpt.devices import usable_device
from embodiedgpt.inference import GenerationOptions, Visual, generate_batch, plan_prompt, prepare_inputs
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.models.policy_networks import GlobalEncoder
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


FINETUNE = ("none", "queries", "queries+projection")
PLAN_MEMO = 4096  # plans remembered per extractor (a few hundred bytes each)
PLAN_BATCH = 8  # plans generated together: at the demo's size a step of 8 rows costs about what one row's does


def check_former_reads_text(spec: Variant, text_input: bool) -> None:
    """A variant that feeds text to the former refuses a former that ignores text: its features would silently
    equal no-closed-loop's while the plan is still generated and recorded."""
    if spec.uses_former and spec.text is not None and not text_input:
        raise ValueError(
            f"variant {spec.name} feeds the {spec.text} to the Embodied-former, but this model's former reads no text "
            "(former.text_input=false, the BLIP-2 / release layout): its features would equal no-closed-loop's; "
            "train the former with text (stage 1) or use no-closed-loop"
        )


class InstanceEncoder(nn.Module):
    """z_instance from visual tokens and the former's text: the Embodied-former, and with `projection` the
    language mapping layer after it (z' of the paper), pooled over the queries or flattened."""

    def __init__(self, former: nn.Module, projection: nn.Linear | None, pooling: Pooling) -> None:
        super().__init__()
        self.former, self.projection, self.pooling = former, projection, pooling

    def forward(
        self, tokens: torch.Tensor, text_ids: torch.Tensor | None, text_mask: torch.Tensor | None
    ) -> torch.Tensor:
        z = self.former(tokens, text_ids, text_mask)  # (B, N, D)
        if self.projection is not None:
            z = self.projection(z.to(self.projection.weight.dtype))  # (B, N, D')
        z = z.float()
        return z.flatten(1) if self.pooling == "flatten" else z.mean(1)

    def trainable_copy(self, finetune: str) -> InstanceEncoder:
        """A copy to fine-tune ("queries": the query tokens; "queries+projection": also the mapping layer), in fp32,
        leaving the shared model untouched."""
        if finetune not in FINETUNE[1:]:
            raise ValueError(f"finetune {finetune!r}: expected one of {FINETUNE[1:]}")
        copy_ = copy.deepcopy(self).float()
        copy_.requires_grad_(False)
        copy_.former.query_tokens.requires_grad_(True)
        if copy_.projection is not None and finetune == "queries+projection":
            copy_.projection.requires_grad_(True)
        return copy_


@dataclass
class Observation:
    """The parts the features are made of, for caching: the visual tokens, the former's text, z_global."""

    tokens: torch.Tensor | None  # (B, L, Dv)
    text_ids: torch.Tensor | None  # (B, S)
    text_mask: torch.Tensor | None
    global_features: torch.Tensor  # (B, G)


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
        projected: bool = False,
        device: str | torch.device = "cpu",
    ) -> None:
        """`device`: where the encoders run (the model and the global encoder are moved there); features come out
        there, numpy images and text ids go in from the CPU."""
        self.variant = variant(variant_name)
        self.device = usable_device(device, "policy device")
        if self.variant.uses_former and (model is None or model.processor is None):
            raise ValueError(f"variant {variant_name!r} needs an EmbodiedGPT model folder with its processor")
        if pooling not in ("flatten", "mean"):
            raise ValueError(f"pooling {pooling!r}: expected 'flatten' or 'mean'")
        if model is not None:
            check_former_reads_text(self.variant, model.config.former.text_input)
        self.model = model.eval().to(self.device, dtype) if model is not None and self.variant.uses_former else None
        self.instance = None
        if self.model is not None:
            projection = self.model.language_projection if projected else None
            self.instance = InstanceEncoder(self.model.former, projection, pooling).eval()
        self.global_encoder = global_encoder.eval().to(self.device, dtype)
        self.pooling = pooling
        self.projected = projected
        self.dtype = dtype
        self.plan_tokens = plan_tokens
        self._plans: dict[tuple[str, str], str] = {}  # (first frame's digest, task) -> plan: greedy, so exact

    @property
    def dim(self) -> int:
        if self.model is None:
            return self.global_encoder.dim
        config = self.model.config
        width = config.language.hidden_size if self.projected else config.former.hidden_size
        return (config.former.num_query_tokens if self.pooling == "flatten" else 1) * width + self.global_encoder.dim

    @property
    def blocks(self) -> tuple[int, ...]:
        """The widths of the features' parts, in order: (z_instance, z_global), or (z_global,) without a former."""
        return (self.dim - self.global_encoder.dim, self.global_encoder.dim) if self.model is not None else (self.dim,)

    def plan(self, observation: np.ndarray, task: str) -> str:
        """The model's chain-of-thought plan for `task` from the episode's first observation (H, W, 3): behaviour
        cloning and rollouts plan from the same view, with the same prompt and the same length, so the policy meets
        at test time the z_instance it learned on. The prompt is Listing 1 with the task appended (`plan_prompt`, as
        `embodiedgpt plan --task` asks about an image): stage 3 trains Listing 1 on every other clip, and a first
        frame does not show the task the way a clip does. Section 3.4's "How to do the task that ...?", which stage 3
        trains on the others with the clip's grounded caption, made the demo's model name the wrong task on two of
        three Meta-World tasks (README, the cpu protocol)."""
        return self.plans([observation], [task])[0]

    @torch.no_grad()
    def plans(self, observations: Sequence[np.ndarray], tasks: Sequence[str]) -> list[str]:
        """`plan` of each (observation, task), those not remembered generated PLAN_BATCH at a time in shared
        forward passes (greedy, so each equals its own generation: inference.generate_batch). A reset is planned
        again at every evaluation of a benchmark cell: its plan is remembered by the pixels and the task."""
        assert self.model is not None and self.model.processor is not None
        if len(observations) != len(tasks):
            raise ValueError(f"{len(observations)} observations for {len(tasks)} tasks: one task per observation")
        for observation in observations:
            if observation.ndim != 3:
                raise ValueError(f"a plan is made from one observation (H, W, 3), got shape {observation.shape}")
        digests = [hashlib.sha256(np.ascontiguousarray(o).tobytes()).hexdigest() for o in observations]
        keys = list(zip(digests, tasks, strict=True))
        if len(self._plans) + len(keys) > PLAN_MEMO:
            self._plans.clear()
        seen = dict(zip(keys, observations, strict=True))
        missing = [key for key in seen if key not in self._plans]
        for start in range(0, len(missing), PLAN_BATCH):
            chunk = missing[start : start + PLAN_BATCH]
            plans = self._generate_plans([seen[key] for key in chunk], [task for _, task in chunk])
            self._plans.update(zip(chunk, plans, strict=True))
        return [self._plans[key] for key in keys]

    def _generate_plans(self, observations: list[np.ndarray], tasks: list[str]) -> list[str]:
        assert self.model is not None and self.model.processor is not None
        processor = self.model.processor
        prepared = [
            prepare_inputs(processor, [Message("human", plan_prompt(task))],
                           Visual(processor.preprocess_images(observation), "image"))
            for observation, task in zip(observations, tasks, strict=True)
        ]  # fmt: skip
        options = [GenerationOptions(max_new_tokens=self.plan_tokens)] * len(prepared)
        replies = generate_batch(self.model, prepared, options)
        return [reply.text or task for reply, task in zip(replies, tasks, strict=True)]  # empty: the task itself

    def text_for(self, observation: np.ndarray, task: str) -> str | None:
        """What the former reads for an episode of `task` (observation: its first frame, H x W x 3)."""
        return self.texts_for([observation], [task])[0]

    def texts_for(self, observations: Sequence[np.ndarray], tasks: Sequence[str]) -> list[str | None]:
        """`text_for` of each (observation, task); plans are generated together."""
        if self.variant.text == "plan":
            return list(self.plans(observations, tasks))
        return [task if self.variant.text == "task" else None for task in tasks]

    def encode_texts(self, texts: Sequence[str | None]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The former's text ids and mask for `texts` (None, None when the variant reads no text)."""
        if self.model is None or self.variant.text is None:
            return None, None
        assert self.model.processor is not None
        encoded = self.model.processor.encode_former_text([t or "" for t in texts])
        return encoded["former_input_ids"].to(self.device), encoded["former_attention_mask"].to(self.device)

    @torch.no_grad()
    def visual_tokens(self, images: np.ndarray | torch.Tensor) -> torch.Tensor | None:
        """The frozen ViT's tokens (B, L, Dv) of images (B, H, W, 3) uint8; None without a former."""
        if self.model is None:
            return None
        assert self.model.processor is not None
        batch = torch.as_tensor(np.asarray(images)).permute(0, 3, 1, 2)  # (B, 3, H, W) uint8
        pixels = self.model.processor.preprocess_images(list(batch))
        return self.model.encode_visual(pixels.to(self.device, self.dtype))

    @torch.no_grad()
    def global_features(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """z_global (B, G) of images (B, H, W, 3) uint8."""
        return self.global_encoder(torch.as_tensor(np.asarray(images)).permute(0, 3, 1, 2).to(self.device))

    def observe(self, images: np.ndarray | torch.Tensor, texts: Sequence[str | None]) -> Observation:
        text_ids, text_mask = self.encode_texts(texts)
        return Observation(self.visual_tokens(images), text_ids, text_mask, self.global_features(images))

    def features(self, observation: Observation, instance: InstanceEncoder | None = None) -> torch.Tensor:
        """[z_instance, z_global] on the extractor's device (the parts may be anywhere, cached ones on the CPU);
        `instance` replaces the frozen encoder with a fine-tuned copy."""
        encoder = instance if instance is not None else self.instance
        global_features = observation.global_features.to(self.device)
        if encoder is None or observation.tokens is None:
            return global_features
        text = [t if t is None else t.to(self.device) for t in (observation.text_ids, observation.text_mask)]
        z = encoder(observation.tokens.to(self.device), *text)
        return torch.cat([z, global_features], dim=1)

    @torch.no_grad()
    def __call__(self, images: np.ndarray | torch.Tensor, texts: Sequence[str | None]) -> torch.Tensor:
        return self.features(self.observe(images, texts))
