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

from embodiedgpt.configs import VisionConfig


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
    """Conv3D over (T, H, W) with kernel = stride = (k_t, p, p), and a learned per-slot temporal embedding."""

    def __init__(self, config: VisionConfig) -> None:
        super().__init__()
        kt, p = config.temporal_patch_size, config.patch_size
        self.proj = nn.Conv3d(3, config.hidden_size, kernel_size=(kt, p, p), stride=(kt, p, p))
        self.temporal_embedding = nn.Parameter(torch.zeros(1, config.num_temporal_slots, 1, config.hidden_size))

    @torch.no_grad()
    def inflate_from(self, conv2d: nn.Conv2d) -> None:
        """w3d[:, :, t] = w2d / k_t: a clip whose frames are equal gives the 2D patch tokens of that frame."""
        kt = self.proj.kernel_size[0]
        weight = conv2d.weight.detach().to(self.proj.weight.dtype) / kt  # (D, 3, p, p)
        self.proj.weight.copy_(weight.unsqueeze(2).expand(-1, -1, kt, -1, -1))
        if conv2d.bias is not None and self.proj.bias is not None:
            self.proj.bias.copy_(conv2d.bias.detach())

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, 3, H, W) -> (B, T', P, D) with T' = T / k_t temporal slots of P patch tokens."""
        x = self.proj(frames.transpose(1, 2))  # (B, D, T', H/p, W/p)
        x = x.flatten(3).permute(0, 2, 3, 1)  # (B, T', P, D)
        return x + self.temporal_embedding[:, : x.shape[1]]


class VisionEncoder(nn.Module):
    def __init__(self, config: VisionConfig) -> None:
        super().__init__()
        self.config = config
        self.vit = Blip2VisionModel(hf_vision_config(config))
        self.video_patch_embedding = VideoPatchEmbedding(config)
        self.video_patch_embedding.inflate_from(self.vit.embeddings.patch_embedding)

    @property
    def dtype(self) -> torch.dtype:
        return self.vit.embeddings.patch_embedding.weight.dtype

    def num_tokens(self, num_frames: int | None = None) -> int:
        """Number of visual tokens for an image (None) or a clip of `num_frames` frames."""
        per_slot = self.config.num_patches + 1
        return per_slot if num_frames is None else per_slot * (num_frames // self.config.temporal_patch_size)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) image or (B, T, 3, H, W) clip -> visual tokens (B, L, Dv)."""
        self._check_input(pixels)
        pixels = pixels.to(self.dtype)
        hidden = self._embed_video(pixels) if pixels.dim() == 5 else self.vit.embeddings(pixels)
        return self._encode(hidden)

    def _embed_video(self, frames: torch.Tensor) -> torch.Tensor:
        embeddings = self.vit.embeddings
        patches = self.video_patch_embedding(frames)  # (B, T', P, D)
        batch, slots = patches.shape[:2]
        cls = embeddings.class_embedding.expand(batch, slots, 1, -1).to(patches.dtype)
        tokens = torch.cat([cls, patches], dim=2) + embeddings.position_embedding.unsqueeze(1)  # (B, T', 1+P, D)
        return tokens.reshape(batch, slots * tokens.shape[2], -1)  # (B, T'(1+P), D)

    def _encode(self, hidden: torch.Tensor) -> torch.Tensor:
        layers = self.vit.encoder.layers
        last = len(layers) if self.config.feature_layer == -1 else self.config.feature_layer
        for layer in layers[:last]:
            hidden = layer(hidden)
        return self.vit.post_layernorm(hidden) if self.config.feature_layer == -1 else hidden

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
