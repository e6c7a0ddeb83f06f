"""The visual encoder: EVA-CLIP ViT in transformers' BLIP-2 layout, for images and for 8-frame video clips.

Built on `Blip2VisionModel` so that BLIP-2 / InstructBLIP vision weights load unchanged and give the same features.
Its 39 layers are EVA-CLIP ViT-g/14 without the last one, so its post-layernormed output is the "second last
layer" of the paper; no further layer is dropped. Videos go through a Conv3D patch embedding (temporal kernel and
stride 2) inflated from the 2D one, a zero-initialised temporal position embedding, and one CLS token per temporal
slot; all slots then share the same self-attention. A static clip therefore yields, at every slot, exactly the
tokens of its image: every key of the image appears once per slot, which leaves each softmax average unchanged.
"""

from __future__ import annotations

import torch
from torch import nn
from transformers import Blip2VisionConfig, Blip2VisionModel
from transformers.models.blip_2.modeling_blip_2 import Blip2VisionEmbeddings

from embodiedgpt.configs import VisionConfig
from embodiedgpt.models.attention import IMPLEMENTATION


def hf_vision_config(config: VisionConfig) -> Blip2VisionConfig:
    return Blip2VisionConfig(
        hidden_size=config.hidden_size,
        intermediate_size=config.intermediate_size,
        num_hidden_layers=config.num_hidden_layers,
        num_attention_heads=config.num_attention_heads,
        image_size=config.image_size,
        patch_size=config.patch_size,
        layer_norm_eps=config.layer_norm_eps,
        qkv_bias=config.qkv_bias,
        initializer_range=0.02,  # transformers' 1e-10 default assumes pretrained weights follow
    )


class VideoPatchEmbedding(nn.Module):
    """Conv3D over (T, H, W) with kernel = stride = (k_t, p, p), and a learned per-slot temporal embedding; each
    slot gets its own CLS token and the image's 2D positions ("factorised")."""

    def __init__(self, config: VisionConfig) -> None:
        super().__init__()
        kt, p = config.temporal_patch_size, config.patch_size
        self.proj = nn.Conv3d(3, config.hidden_size, kernel_size=(kt, p, p), stride=(kt, p, p))
        self.temporal_embedding = nn.Parameter(torch.zeros(1, config.num_temporal_slots, 1, config.hidden_size))

    @torch.no_grad()
    def inflate_from(self, image: Blip2VisionEmbeddings) -> None:
        """w3d[:, :, t] = w2d / k_t: a clip whose frames are equal gives the 2D patch tokens of that frame."""
        conv2d = image.patch_embedding
        kt = self.proj.kernel_size[0]
        weight = conv2d.weight.detach().to(self.proj.weight.dtype) / kt  # (D, 3, p, p)
        self.proj.weight.copy_(weight.unsqueeze(2).expand(-1, -1, kt, -1, -1))
        if conv2d.bias is not None and self.proj.bias is not None:
            self.proj.bias.copy_(conv2d.bias.detach())

    def patches(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) -> (B, T', P, D)."""
        x = self.proj(frames.transpose(1, 2))  # (B, D, T', H/p, W/p)
        return x.flatten(3).permute(0, 2, 3, 1)

    def forward(self, frames: torch.Tensor, image: Blip2VisionEmbeddings) -> torch.Tensor:
        """(B, T, 3, H, W) -> tokens (B, T'(1+P), D), `image` being the ViT's 2D embeddings (CLS, positions)."""
        patches = self.patches(frames) + self.temporal_embedding[:, : frames.shape[1] // self.proj.kernel_size[0]]
        batch, slots = patches.shape[:2]
        cls = image.class_embedding.expand(batch, slots, 1, -1).to(patches.dtype)
        tokens = torch.cat([cls, patches], dim=2) + image.position_embedding.unsqueeze(1)  # (B, T', 1+P, D)
        return tokens.reshape(batch, slots * tokens.shape[2], -1)


class JointVideoEmbedding(VideoPatchEmbedding):
    """One CLS token for the whole clip and 1 + T'P learned positions ("joint"): the released weights' layout."""

    def __init__(self, config: VisionConfig) -> None:
        super().__init__(config)
        del self.temporal_embedding
        length = 1 + config.num_temporal_slots * config.num_patches
        self.class_embedding = nn.Parameter(torch.zeros(1, 1, config.hidden_size))
        self.position_embedding = nn.Parameter(torch.zeros(1, length, config.hidden_size))

    @torch.no_grad()
    def inflate_from(self, image: Blip2VisionEmbeddings) -> None:
        """Besides the Conv3D: the image's CLS, and its 2D positions repeated for every temporal slot."""
        super().inflate_from(image)
        self.class_embedding.copy_(image.class_embedding.detach())
        positions = image.position_embedding.detach()  # (1, 1+P, D)
        slots = (self.position_embedding.shape[1] - 1) // (positions.shape[1] - 1)
        self.position_embedding.copy_(torch.cat([positions[:, :1], positions[:, 1:].repeat(1, slots, 1)], dim=1))

    def forward(self, frames: torch.Tensor, image: Blip2VisionEmbeddings) -> torch.Tensor:
        patches = self.patches(frames).flatten(1, 2)  # (B, T'P, D), time-major
        cls = self.class_embedding.expand(patches.shape[0], 1, -1).to(patches.dtype)
        tokens = torch.cat([cls, patches], dim=1)
        return tokens + self.position_embedding[:, : tokens.shape[1]].to(patches.dtype)


VIDEO_EMBEDDINGS: dict[str, type[VideoPatchEmbedding]] = {
    "factorised": VideoPatchEmbedding,
    "joint": JointVideoEmbedding,
}


class VisionEncoder(nn.Module):
    def __init__(self, config: VisionConfig) -> None:
        super().__init__()
        self.config = config
        self.vit = Blip2VisionModel._from_config(hf_vision_config(config), dtype=getattr(torch, config.dtype))
        self.vit.set_attn_implementation(IMPLEMENTATION)  # SDPA but where half-precision training pays for products
        self.video_patch_embedding = VIDEO_EMBEDDINGS[config.video_embedding](config)
        self.video_patch_embedding.inflate_from(self.vit.embeddings)

    @property
    def dtype(self) -> torch.dtype:
        return self.vit.embeddings.patch_embedding.weight.dtype

    def num_tokens(self, num_frames: int | None = None) -> int:
        """Number of visual tokens for an image (None) or a clip of `num_frames` frames."""
        if num_frames is None:
            return self.config.num_patches + 1
        slots = num_frames // self.config.temporal_patch_size
        if self.config.video_embedding == "joint":
            return 1 + slots * self.config.num_patches
        return slots * (self.config.num_patches + 1)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) image or (B, T, 3, H, W) clip -> visual tokens (B, L, Dv)."""
        return self.encode(pixels)[0]

    def encode(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Visual tokens (B, L, Dv), and the CLS token (B, K, Dv) of each of `config.cls_layers` (None when
        there are none)."""
        self._check_input(pixels)
        pixels = pixels.to(self.dtype)
        if pixels.dim() == 5:
            hidden = self.video_patch_embedding(pixels, self.vit.embeddings)
        else:
            hidden = self.vit.embeddings(pixels)
        return self._encode(hidden)

    def _encode(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        layers = self.vit.encoder.layers
        last = len(layers) if self.config.feature_layer == -1 else self.config.feature_layer
        depth = max([last, *self.config.cls_layers])
        levels = {0: hidden[:, 0]} if 0 in self.config.cls_layers else {}
        tokens = hidden
        for index, layer in enumerate(layers[:depth], start=1):
            hidden = layer(hidden)
            if index in self.config.cls_layers:
                levels[index] = hidden[:, 0]
            if index == last:
                tokens = hidden
        tokens = self.vit.post_layernorm(tokens) if self.config.feature_layer == -1 else tokens
        cls = torch.stack([levels[k] for k in self.config.cls_layers], dim=1) if levels else None
        return tokens, cls

    def _check_input(self, pixels: torch.Tensor) -> None:
        size = self.config.image_size
        if pixels.dim() == 4:
            expected = f"(B, 3, {size}, {size})"
            ok = pixels.shape[1:] == (3, size, size)
        elif pixels.dim() == 5:
            frames, kt = pixels.shape[1], self.config.temporal_patch_size
            expected = f"(B, T, 3, {size}, {size}) with T a multiple of {kt} and at most {self.config.num_frames}"
            ok = pixels.shape[2:] == (3, size, size) and frames % kt == 0 and 0 < frames <= self.config.num_frames
        else:
            expected, ok = f"(B, 3, {size}, {size}) or (B, T, 3, {size}, {size})", False
        if not ok:
            raise ValueError(f"pixel tensor has shape {tuple(pixels.shape)}; expected {expected}")
