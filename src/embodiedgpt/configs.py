"""Dataclass configs for every part of EmbodiedGPT, and the named presets `tiny`, `demo` and `paper`.

A config is plain data: it round-trips through JSON (`to_dict` / `from_dict`) and is overridden field by field,
either with nested dicts (`from_preset("tiny", vision={"hidden_size": 64})`) or with dotted keys
(`config.with_overrides({"vision.hidden_size": 64})`, used by the CLI). Unknown keys are errors, never ignored.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from embodiedgpt.fileio import read_json

DTYPES = ("float32", "bfloat16", "float16")
VIDEO_EMBEDDINGS = ("factorised", "joint")

T = TypeVar("T")


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


@dataclass
class VisionConfig:
    """EVA-CLIP ViT in the BLIP-2 layout (39 of EVA's 40 layers) plus the Conv3D video patch embedding."""

    hidden_size: int = 1408
    num_hidden_layers: int = 39
    num_attention_heads: int = 16
    intermediate_size: int = 6144
    image_size: int = 224
    patch_size: int = 14
    layer_norm_eps: float = 1e-6
    qkv_bias: bool = True
    # -1: the post-layernormed output of the last layer, i.e. BLIP-2's features (the second-last layer of the
    # original 40-layer EVA-CLIP). k >= 1: the raw output of layer k, for encoders laid out otherwise.
    feature_layer: int = -1
    num_frames: int = 8
    temporal_patch_size: int = 2
    # "factorised": one CLS per temporal slot, the image's 2D positions plus a zero-initialised temporal embedding
    # (a static clip encodes like its image). "joint": one CLS for the clip and 1 + T'P learned positions, the
    # layout of the paper's released weights.
    video_embedding: str = "factorised"
    # Hidden-state indices (0: the embeddings, k: the output of layer k) whose CLS token, layer-normed and through
    # an MLP, is prepended to the former's queries as extra visual prompts. Empty (off) by default; the release
    # uses four (9/19/29/39 of ViT-g).
    cls_layers: list[int] = field(default_factory=list)
    frozen: bool = True
    dtype: str = "float32"

    def validate(self) -> None:
        _check(
            self.hidden_size % self.num_attention_heads == 0, "vision.hidden_size must divide by num_attention_heads"
        )
        _check(
            self.video_embedding in VIDEO_EMBEDDINGS,
            f"vision.video_embedding must be one of {VIDEO_EMBEDDINGS}, got {self.video_embedding!r}",
        )
        _check(
            all(0 <= k <= self.num_hidden_layers for k in self.cls_layers),
            f"vision.cls_layers must lie in 0..{self.num_hidden_layers}, got {self.cls_layers}",
        )
        _check(self.image_size % self.patch_size == 0, "vision.image_size must be a multiple of vision.patch_size")
        _check(
            self.num_frames % self.temporal_patch_size == 0,
            f"vision.num_frames ({self.num_frames}) must be a multiple of temporal_patch_size "
            f"({self.temporal_patch_size})",
        )
        _check(
            self.feature_layer == -1 or 1 <= self.feature_layer <= self.num_hidden_layers,
            f"vision.feature_layer must be -1 or in 1..{self.num_hidden_layers}, got {self.feature_layer}",
        )
        _check(self.dtype in DTYPES, f"vision.dtype must be one of {DTYPES}, got {self.dtype!r}")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_temporal_slots(self) -> int:
        return self.num_frames // self.temporal_patch_size


@dataclass
class FormerConfig:
    """The Embodied-former: an instruction-aware Q-Former (InstructBLIP layout)."""

    hidden_size: int = 768
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    intermediate_size: int = 3072
    cross_attention_frequency: int = 2
    num_query_tokens: int = 32
    vocab_size: int = 30523
    max_position_embeddings: int = 512
    dropout: float = 0.1
    layer_norm_eps: float = 1e-12
    pad_token_id: int = 0
    max_text_length: int = 128
    # False: the former reads the pixels alone and any text given to it is not used (BLIP-2 and the paper's
    # release have no text path); the closed loop then cannot condition on a plan.
    text_input: bool = True

    def validate(self) -> None:
        _check(
            self.hidden_size % self.num_attention_heads == 0, "former.hidden_size must divide by num_attention_heads"
        )
        _check(self.cross_attention_frequency >= 1, "former.cross_attention_frequency must be >= 1")
        _check(self.num_query_tokens >= 1, "former.num_query_tokens must be >= 1")
        _check(
            self.max_text_length <= self.max_position_embeddings,
            "former.max_text_length must not exceed former.max_position_embeddings",
        )


@dataclass
class LanguageConfig:
    """A LLaMA decoder; `pretrained_path` loads any local Hugging Face LLaMA folder instead of building one."""

    hidden_size: int = 4096
    num_hidden_layers: int = 32
    num_attention_heads: int = 32
    num_key_value_heads: int = 32
    intermediate_size: int = 11008
    vocab_size: int = 32002
    max_position_embeddings: int = 2048
    rms_norm_eps: float = 1e-6
    rope_theta: float = 10000.0
    tie_word_embeddings: bool = False
    pretrained_path: str | None = None
    frozen: bool = True
    dtype: str = "float32"

    def validate(self) -> None:
        _check(
            self.hidden_size % self.num_attention_heads == 0, "language.hidden_size must divide by num_attention_heads"
        )
        _check(
            self.num_attention_heads % self.num_key_value_heads == 0,
            "language.num_attention_heads must divide by num_key_value_heads",
        )
        _check(self.dtype in DTYPES, f"language.dtype must be one of {DTYPES}, got {self.dtype!r}")


@dataclass
class AdapterConfig:
    """LLaMA-Adapter-style prefix: `num_prompt_tokens` learnable prompts on each of the top `num_layers` layers."""

    enabled: bool = True
    num_layers: int = 30
    num_prompt_tokens: int = 10


@dataclass
class EmbodiedGPTConfig:
    vision: VisionConfig = field(default_factory=VisionConfig)
    former: FormerConfig = field(default_factory=FormerConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    image_token_id: int = 32000
    video_token_id: int = 32001
    max_length: int = 256

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        self.vision.validate()
        self.former.validate()
        self.language.validate()
        _check(
            not self.adapter.enabled or 1 <= self.adapter.num_layers <= self.language.num_hidden_layers,
            f"adapter.num_layers must be in 1..language.num_hidden_layers ({self.language.num_hidden_layers}), "
            f"got {self.adapter.num_layers}",
        )
        for name in ("image_token_id", "video_token_id"):
            value = getattr(self, name)
            _check(
                0 <= value < self.language.vocab_size,
                f"{name}={value} is outside the language vocabulary (size {self.language.vocab_size})",
            )
        _check(self.image_token_id != self.video_token_id, "image_token_id and video_token_id must differ")
        _check(self.max_length >= self.num_visual_prompts + 1, "max_length must leave room for the visual prompts")

    @property
    def num_visual_prompts(self) -> int:
        """Soft prompts per image or clip: the former's queries plus one per `vision.cls_layers` entry."""
        return self.former.num_query_tokens + len(self.vision.cls_layers)

    # --- serialisation -------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EmbodiedGPTConfig:
        data = dict(data)
        data.pop("format_version", None)
        kwargs: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name in data:
                value = data.pop(f.name)
                sub = _SUBCONFIGS.get(f.name)
                kwargs[f.name] = _build(sub, value, f.name) if sub else value
        if data:
            raise ValueError(f"unknown config keys {sorted(data)}; expected some of {_field_names(cls)}")
        return cls(**kwargs)

    def save(self, path: str | Path) -> None:
        payload = {"format_version": 1, **self.to_dict()}
        Path(path).write_text(json.dumps(payload, indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> EmbodiedGPTConfig:
        return cls.from_dict(read_json(path, "config file"))

    # --- presets and overrides -----------------------------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> EmbodiedGPTConfig:
        """A named preset, then `overrides`: top-level fields, or sub-config names mapped to dicts of fields."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        data = copy.deepcopy(PRESETS[name])
        for key, value in overrides.items():
            if key in _SUBCONFIGS and isinstance(value, dict):
                unknown = set(value) - set(_field_names(_SUBCONFIGS[key]))
                if unknown:
                    raise ValueError(f"unknown {key} config keys {sorted(unknown)}")
                data.setdefault(key, {}).update(value)
            elif key in _field_names(cls):
                data[key] = value
            else:
                raise ValueError(f"unknown config key {key!r}; expected some of {_field_names(cls)}")
        return cls.from_dict(data)

    def with_overrides(self, overrides: dict[str, Any]) -> EmbodiedGPTConfig:
        """A copy with dotted-key overrides applied, e.g. {"vision.hidden_size": 64, "max_length": 128}."""
        data = self.to_dict()
        for dotted, value in overrides.items():
            target = data
            *parents, leaf = dotted.split(".")
            for part in parents:
                if not isinstance(target.get(part), dict):
                    raise ValueError(f"unknown config section {part!r} in override {dotted!r}")
                target = target[part]
            if leaf not in target:
                raise ValueError(f"unknown config key {dotted!r}")
            target[leaf] = value
        return EmbodiedGPTConfig.from_dict(data)


_SUBCONFIGS: dict[str, type] = {
    "vision": VisionConfig,
    "former": FormerConfig,
    "language": LanguageConfig,
    "adapter": AdapterConfig,
}


def _field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _build(cls: type[T], value: Any, name: str) -> T:
    if isinstance(value, cls):
        return value
    if not isinstance(value, dict):
        raise ValueError(f"config section {name!r} must be a mapping, got {type(value).__name__}")
    unknown = set(value) - set(_field_names(cls))
    if unknown:
        raise ValueError(f"unknown {name} config keys {sorted(unknown)}; expected some of {_field_names(cls)}")
    return cls(**value)


# Special-token ids: the project's own trained tokenizers reserve 0-5 for <pad> <s> </s> <unk> <image> <video>;
# a LLaMA tokenizer gets <image> and <video> appended after its 32 000 entries.
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "vision": {
            "hidden_size": 32,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "intermediate_size": 64,
            "image_size": 32,
            "patch_size": 8,
            "frozen": True,
        },
        "former": {
            "hidden_size": 32,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "intermediate_size": 64,
            "num_query_tokens": 4,
            "vocab_size": 512,
            "max_position_embeddings": 128,
            "max_text_length": 64,
            "dropout": 0.0,
        },
        "language": {
            "hidden_size": 32,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "num_key_value_heads": 1,
            "intermediate_size": 64,
            "vocab_size": 512,
            "max_position_embeddings": 512,
        },
        "adapter": {"num_layers": 2, "num_prompt_tokens": 4},
        "image_token_id": 4,
        "video_token_id": 5,
        "max_length": 256,
    },
    "demo": {
        "vision": {
            "hidden_size": 192,
            "num_hidden_layers": 4,
            "num_attention_heads": 3,
            "intermediate_size": 768,
            "image_size": 112,
            "patch_size": 14,
        },
        "former": {
            "hidden_size": 192,
            "num_hidden_layers": 2,
            "num_attention_heads": 3,
            "intermediate_size": 768,
            "cross_attention_frequency": 1,
            "num_query_tokens": 16,
            "vocab_size": 2048,
            "max_position_embeddings": 256,
            "dropout": 0.0,
        },
        "language": {
            "hidden_size": 256,
            "num_hidden_layers": 4,
            "num_attention_heads": 4,
            "num_key_value_heads": 4,
            "intermediate_size": 688,
            "vocab_size": 2048,
            "max_position_embeddings": 512,
        },
        "adapter": {"num_layers": 3, "num_prompt_tokens": 10},
        "image_token_id": 4,
        "video_token_id": 5,
        "max_length": 256,
    },
    "paper": {
        # EVA-CLIP ViT-g/14 as in BLIP-2 (39 layers); InstructBLIP Q-Former sizes; LLaMA-7B; LLaMA-Adapter v1
        # prefix (10 prompts on the top 30 of 32 layers). The paper runs the frozen ViT and LLM in half precision.
        "vision": {"dtype": "float16"},
        "former": {},
        "language": {"dtype": "float16"},
        "adapter": {},
        "image_token_id": 32000,
        "video_token_id": 32001,
        "max_length": 256,
    },
}
