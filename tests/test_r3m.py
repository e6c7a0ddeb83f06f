"""R3M's released ResNet-50 loads into the global encoder: a state dict fabricated in R3M's layout (torchvision
names under `module.convnet.`) gives the features of an independent torchvision-style forward pass."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from embodiedgpt.models.policy_networks import GlobalEncoder, NetworkConfig
from embodiedgpt.models.r3m import R3M_PREFIX, load_r3m_state, torchvision_to_transformers

BLOCKS = (3, 4, 6, 3)
WIDTHS = (64, 128, 256, 512)  # bottleneck widths; outputs are 4x


def _bn(state: dict, name: str, channels: int, generator: torch.Generator) -> None:
    state[f"{name}.weight"] = 1 + 0.1 * torch.randn(channels, generator=generator)
    state[f"{name}.bias"] = 0.1 * torch.randn(channels, generator=generator)
    state[f"{name}.running_mean"] = 0.1 * torch.randn(channels, generator=generator)
    state[f"{name}.running_var"] = 1 + torch.rand(channels, generator=generator)
    state[f"{name}.num_batches_tracked"] = torch.tensor(7)


def _conv(state: dict, name: str, out: int, inp: int, k: int, generator: torch.Generator) -> None:
    state[f"{name}.weight"] = torch.randn(out, inp, k, k, generator=generator) * (2 / (inp * k * k)) ** 0.5


def torchvision_resnet50_state(seed: int = 0) -> dict[str, torch.Tensor]:
    """A torchvision ResNet-50 state dict (names and shapes of torchvision.models.resnet50), random values."""
    g = torch.Generator().manual_seed(seed)
    state: dict[str, torch.Tensor] = {}
    _conv(state, "conv1", 64, 3, 7, g)
    _bn(state, "bn1", 64, g)
    inp = 64
    for s, (blocks, width) in enumerate(zip(BLOCKS, WIDTHS, strict=True), start=1):
        for b in range(blocks):
            prefix = f"layer{s}.{b}"
            _conv(state, f"{prefix}.conv1", width, inp, 1, g)
            _bn(state, f"{prefix}.bn1", width, g)
            _conv(state, f"{prefix}.conv2", width, width, 3, g)
            _bn(state, f"{prefix}.bn2", width, g)
            _conv(state, f"{prefix}.conv3", 4 * width, width, 1, g)
            _bn(state, f"{prefix}.bn3", 4 * width, g)
            if b == 0:
                _conv(state, f"{prefix}.downsample.0", 4 * width, inp, 1, g)
                _bn(state, f"{prefix}.downsample.1", 4 * width, g)
            inp = 4 * width
    return state


def torchvision_forward(state: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """torchvision's ResNet-50 forward (v1.5: the stride on the 3 x 3 conv), written from its definition."""

    def bn(t: torch.Tensor, name: str) -> torch.Tensor:
        return F.batch_norm(t, state[f"{name}.running_mean"], state[f"{name}.running_var"], state[f"{name}.weight"],
                            state[f"{name}.bias"], training=False, eps=1e-5)  # fmt: skip

    x = F.relu(bn(F.conv2d(x, state["conv1.weight"], stride=2, padding=3), "bn1"))
    x = F.max_pool2d(x, 3, stride=2, padding=1)
    for s, blocks in enumerate(BLOCKS, start=1):
        for b in range(blocks):
            p, stride = f"layer{s}.{b}", (2 if s > 1 and b == 0 else 1)
            out = F.relu(bn(F.conv2d(x, state[f"{p}.conv1.weight"]), f"{p}.bn1"))
            out = F.relu(bn(F.conv2d(out, state[f"{p}.conv2.weight"], stride=stride, padding=1), f"{p}.bn2"))
            out = bn(F.conv2d(out, state[f"{p}.conv3.weight"]), f"{p}.bn3")
            if b == 0:
                x = bn(F.conv2d(x, state[f"{p}.downsample.0.weight"], stride=stride), f"{p}.downsample.1")
            x = F.relu(out + x)
    return x.mean(dim=(2, 3))


def test_an_r3m_checkpoint_loads_into_the_global_encoder_with_r3ms_features(tmp_path):
    state = torchvision_resnet50_state()
    checkpoint = {"r3m": {R3M_PREFIX + k: v for k, v in state.items()}}
    checkpoint["r3m"]["module.lang_enc.weight"] = torch.zeros(2)  # R3M's other heads are left out
    torch.save(checkpoint, tmp_path / "model.pt")
    encoder = GlobalEncoder(NetworkConfig(r3m_path=str(tmp_path / "model.pt"), resnet_image_size=64)).eval()
    assert encoder.pretrained and encoder.dim == 2048
    images = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
    std = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)
    expected = torchvision_forward(state, (images.float() / 255 - mean) / std)
    with torch.no_grad():
        torch.testing.assert_close(encoder(images), expected, rtol=1e-4, atol=1e-4)


def test_bad_r3m_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="R3M checkpoint not found"):
        load_r3m_state(tmp_path / "missing.pt")
    torch.save({"r3m": {"module.lang_enc.weight": torch.zeros(2)}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match=r"holds no tensors under 'module\.convnet\.'"):
        load_r3m_state(tmp_path / "other.pt")
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a readable R3M checkpoint"):
        load_r3m_state(tmp_path / "broken.pt")
    with pytest.raises(ValueError, match=r"'layer9\.0\.oops\.weight' is not a torchvision ResNet tensor name"):
        torchvision_to_transformers({"layer9.0.oops.weight": torch.zeros(1)})
    with pytest.raises(ValueError, match="give resnet_path or r3m_path, not both"):
        NetworkConfig(resnet_path="a", r3m_path="b")
