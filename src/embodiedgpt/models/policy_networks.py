"""The low-level policy of section 3.2: a = g(z_instance, z_global, proprioception).

    z_global    ResNet-50 (transformers' ResNetModel, ImageNet layout) with global average pooling: (B, 2048)
    z_instance  the Embodied-former's queries read with the plan (control/features.py): (B, N x D) or (B, D)
    g           BatchNorm over the input, each input block scaled (below), an MLP (256, 256) with ReLU, the last
                layer scaled by 0.01 (R3M's head, but for the block scale); Gaussian (mean and log-std, trained by
                negative log-likelihood) or deterministic (MSE, R3M)

The input's normalisation (`input_norm`): "batchnorm" standardises every dimension (R3M's); "block", the default
for every variant, then divides each block of the input (z_instance, z_global, proprioception) by the square root
of its width, so that each block has a total variance of 1 whatever its width. Why: Adam moves every weight of a
block by about the learning rate, so a block of d nearly collinear dimensions (the former's 3072 have an effective
rank of 2-3 over a task's frames) moves the first layer's output ~d times faster than d independent ones would,
~sqrt(d) times once the block is scaled. With BatchNorm alone, behaviour cloning on z_instance often did not fit
its own demonstrations (README, Closed-loop control).

Actions live in [-1, 1] (both suites); the policy acts with the clipped mean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from embodiedgpt.configuration import Config, at_least, one_of, rule
from embodiedgpt.models.r3m import load_r3m_state

LOSSES = ("gaussian", "mse")
INPUT_NORMS = ("batchnorm", "block")
RESNET_LAYOUTS: dict[str, dict[str, Any]] = {
    "resnet50": {"layer_type": "bottleneck", "depths": [3, 4, 6, 3], "hidden_sizes": [256, 512, 1024, 2048]},
    # a small stand-in for tests and CPU smoke runs (never for reported numbers)
    "tiny": {"layer_type": "basic", "depths": [1, 1], "hidden_sizes": [16, 32], "embedding_size": 16},
}
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class NetworkConfig(Config):
    section = "policy networks"
    resnet_path: str | None = None  # a local transformers ResNet folder (e.g. microsoft/resnet-50 downloaded)
    r3m_path: str | None = None  # or R3M's released r3m_50/model.pt: R3M's own ResNet-50 (models/r3m.py)
    resnet_layout: str = "resnet50"  # built with random weights when resnet_path is None
    resnet_image_size: int = 224
    resnet_seed: int = 0  # a random ResNet's initialisation: the same in every variant, cell and process
    hidden_sizes: tuple[int, ...] = (256, 256)
    loss: str = "gaussian"
    input_norm: str = "block"  # each input block scaled to a total variance of 1, or R3M's "batchnorm" (docstring)
    log_std_bounds: tuple[float, float] = (-5.0, 1.0)

    def problems(self) -> list[str]:
        problems = (
            one_of(self, "loss", LOSSES)
            + one_of(self, "input_norm", INPUT_NORMS)
            + at_least(self, 8, "resnet_image_size")
        )
        problems += rule(self.resnet_path is None or self.r3m_path is None, "give resnet_path or r3m_path, not both")
        if self.resnet_path is None and self.r3m_path is None:
            problems += one_of(self, "resnet_layout", sorted(RESNET_LAYOUTS))
        problems += rule(all(h >= 1 for h in self.hidden_sizes), f"hidden_sizes must be >= 1, got {self.hidden_sizes}")
        low, high = self.log_std_bounds
        return problems + rule(low < high, f"log_std_bounds must be (low, high) with low < high, got {low, high}")

    def encoder_identity(self) -> dict[str, Any]:
        """The settings z_global depends on (what names its caches; the head's settings do not change it)."""
        fields = ("resnet_path", "r3m_path", "resnet_layout", "resnet_image_size", "resnet_seed")
        return {name: getattr(self, name) for name in fields}


class GlobalEncoder(nn.Module):
    """z_global: the pooled ResNet features of an image (B, 3, H, W) uint8 or float in [0, 1] -> (B, C)."""

    def __init__(self, config: NetworkConfig) -> None:
        super().__init__()
        from transformers import ResNetConfig, ResNetModel

        self.pretrained = config.resnet_path is not None or config.r3m_path is not None
        if config.resnet_path is not None:
            path = Path(config.resnet_path)
            if not (path / "config.json").is_file():
                raise FileNotFoundError(f"resnet_path {path} is not a transformers ResNet folder (no config.json)")
            self.resnet = ResNetModel.from_pretrained(path, local_files_only=True)
        elif config.r3m_path is not None:
            self.resnet = ResNetModel(ResNetConfig(**RESNET_LAYOUTS["resnet50"]))
            missing, unexpected = self.resnet.load_state_dict(load_r3m_state(config.r3m_path), strict=False)
            if missing or unexpected:
                raise ValueError(
                    f"{config.r3m_path}: not a ResNet-50 (missing {missing[:3]}, unexpected {unexpected[:3]})"
                )
        else:
            with torch.random.fork_rng(devices=[]):  # not whatever the global generator holds at this moment
                torch.manual_seed(config.resnet_seed)
                self.resnet = ResNetModel(ResNetConfig(**RESNET_LAYOUTS[config.resnet_layout]))
        self.resnet.to(memory_format=torch.channels_last)  # type: ignore[call-arg]  # oneDNN: 3-4x in bf16
        self.image_size = config.resnet_image_size
        self.mean: torch.Tensor
        self.std: torch.Tensor
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @property
    def dim(self) -> int:
        sizes = self.resnet.config.hidden_sizes
        assert sizes is not None
        return int(sizes[-1])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        pixels = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        if pixels.shape[-2:] != (self.image_size, self.image_size):
            size = (self.image_size, self.image_size)
            pixels = nn.functional.interpolate(pixels, size=size, mode="bilinear", antialias=True, align_corners=False)
        pixels = (pixels - self.mean) / self.std
        dtype = next(self.resnet.parameters()).dtype
        return self.resnet(pixels.to(dtype)).pooler_output.flatten(1).float()


class BlockScale(nn.Module):
    """Multiplies each block of the input's last dimension by 1 / sqrt(its width)."""

    def __init__(self, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.scale: torch.Tensor
        scale = torch.cat([torch.full((w,), w**-0.5) for w in widths if w > 0])
        self.register_buffer("scale", scale, persistent=False)  # from the widths, which the config holds

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        return inputs * self.scale


class PolicyHead(nn.Module):
    """g: BatchNorm over [features, proprio] (and with input_norm "block" each block scaled), the MLP, and a
    Gaussian or deterministic output. `blocks`: the input's parts, widths in order (default: one block)."""

    def __init__(
        self, input_dim: int, action_dim: int, config: NetworkConfig, blocks: tuple[int, ...] | None = None
    ) -> None:
        super().__init__()
        self.config = config
        self.input_dim, self.action_dim = input_dim, action_dim
        blocks = blocks or (input_dim,)
        if sum(blocks) != input_dim or min(blocks) < 0:
            raise ValueError(f"the input's blocks {blocks} must be widths >= 0 adding up to input_dim {input_dim}")
        layers: list[nn.Module] = [nn.BatchNorm1d(input_dim)]
        if config.input_norm == "block":
            layers.append(BlockScale(blocks))
        width = input_dim
        for hidden in config.hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        out = nn.Linear(width, action_dim * (2 if config.loss == "gaussian" else 1))
        self.net = nn.Sequential(*layers, out)
        self._scale_output()

    def _scale_output(self) -> None:
        out = self.net[-1]
        assert isinstance(out, nn.Linear)
        with torch.no_grad():  # R3M: small initial actions
            out.weight.mul_(0.01)
            out.bias.zero_()

    def initialise(self) -> None:
        """Draw the weights afresh, exactly as construction does (the same random numbers in the same order), so
        that training starts from its seed's head however the policy was built or loaded."""
        for module in self.net:
            if isinstance(module, nn.Linear | nn.BatchNorm1d):
                module.reset_parameters()
        self._scale_output()

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(mean (B, A), log_std (B, A) or None)."""
        out = self.net(inputs)
        if self.config.loss == "mse":
            return out, None
        mean, log_std = out.chunk(2, dim=-1)
        low, high = self.config.log_std_bounds
        return mean, log_std.clamp(low, high)

    def loss(self, inputs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Gaussian negative log-likelihood per action dimension (the paper's cross-entropy between the expert's
        and the policy's action distributions), or the MSE."""
        mean, log_std = self(inputs)
        if log_std is None:
            return nn.functional.mse_loss(mean, actions)
        nll = 0.5 * ((actions - mean) / log_std.exp()) ** 2 + log_std + 0.5 * math.log(2 * math.pi)
        return nll.mean()

    @torch.no_grad()
    def act(self, inputs: torch.Tensor) -> torch.Tensor:
        mean, _ = self(inputs)
        return mean.clamp(-1.0, 1.0)
