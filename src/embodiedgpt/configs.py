"""Dataclass configs for every part of EmbodiedGPT, and the named model presets `tiny`, `demo` and `paper`.

A config is plain data: it round-trips through JSON (`to_dict` / `from_dict`) and is checked, typed and overridden
through `embodiedgpt.configuration` like every other config of the project: with nested dicts
(`from_preset("tiny", vision={"hidden_size": 64})`) or dotted keys (`config.with_overrides({"vision.hidden_size":
64})`, the CLI's `--set`). Unknown keys and wrong types are errors that name the field, never ignored.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from embodiedgpt.configuration import Config, ConfigError, at_least, build, one_of, override, rule
from embodiedgpt.fileio import read_json

DTYPES = ("float32", "bfloat16", "float16")
VIDEO_EMBEDDINGS = ("factorised", "joint")


def _divides(config: Any, name: str, by: str) -> list[str]:
    value, divisor = getattr(config, name), getattr(config, by)
    return rule(value % divisor == 0, f"{name} ({value}) must be a multiple of {by} ({divisor})")


@dataclass
class VisionConfig(Config):
    """EVA-CLIP ViT in the BLIP-2 layout (39 of EVA's 40 layers) plus the Conv3D video patch embedding."""

    section = "vision"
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
    # True once the Conv3D holds trained weights (after a stage that trained it, or converted from the release):
    # stage 3 then keeps it instead of inflating it again from the 2D patch embedding.
    video_patch_trained: bool = False
    # Hidden-state indices (0: the embeddings, k: the output of layer k) whose CLS token, layer-normed and through
    # an MLP, is prepended to the former's queries as extra visual prompts. Empty (off) by default; the release
    # uses four (9/19/29/39 of ViT-g).
    cls_layers: list[int] = field(default_factory=list)
    frozen: bool = True
    dtype: str = "float32"

    def problems(self) -> list[str]:
        sizes = ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "image_size")
        found = at_least(self, 1, *sizes, "patch_size", "num_frames", "temporal_patch_size")
        found += rule(self.layer_norm_eps > 0, f"layer_norm_eps must be > 0, got {self.layer_norm_eps}")
        found += one_of(self, "video_embedding", VIDEO_EMBEDDINGS) + one_of(self, "dtype", DTYPES)
        if found:  # the rules below divide by these
            return found
        found += _divides(self, "hidden_size", "num_attention_heads") + _divides(self, "image_size", "patch_size")
        found += _divides(self, "num_frames", "temporal_patch_size")
        found += rule(
            all(0 <= k <= self.num_hidden_layers for k in self.cls_layers),
            f"cls_layers must lie in 0..{self.num_hidden_layers}, got {self.cls_layers}",
        )
        found += rule(
            self.feature_layer == -1 or 1 <= self.feature_layer <= self.num_hidden_layers,
            f"feature_layer must be -1 or in 1..{self.num_hidden_layers}, got {self.feature_layer}",
        )
        return found

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_temporal_slots(self) -> int:
        return self.num_frames // self.temporal_patch_size


@dataclass
class FormerConfig(Config):
    """The Embodied-former: an instruction-aware Q-Former (InstructBLIP layout)."""

    section = "former"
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

    def problems(self) -> list[str]:
        sizes = ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "vocab_size")
        found = at_least(self, 1, *sizes, "cross_attention_frequency", "num_query_tokens", "max_text_length")
        found += rule(0 <= self.dropout < 1, f"dropout must be in [0, 1), got {self.dropout}")
        found += rule(self.layer_norm_eps > 0, f"layer_norm_eps must be > 0, got {self.layer_norm_eps}")
        if found:
            return found
        found += _divides(self, "hidden_size", "num_attention_heads")
        found += rule(
            self.max_text_length <= self.max_position_embeddings,
            "max_text_length must not exceed max_position_embeddings",
        )
        return found


@dataclass
class LanguageConfig(Config):
    """A LLaMA decoder; `pretrained_path` loads any local Hugging Face LLaMA folder instead of building one."""

    section = "language"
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

    def problems(self) -> list[str]:
        sizes = ("hidden_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads", "vocab_size")
        found = at_least(self, 1, *sizes, "intermediate_size", "max_position_embeddings") + one_of(
            self, "dtype", DTYPES
        )
        found += rule(self.rms_norm_eps > 0 and self.rope_theta > 0, "rms_norm_eps and rope_theta must be > 0")
        if found:
            return found
        return _divides(self, "hidden_size", "num_attention_heads") + _divides(
            self, "num_attention_heads", "num_key_value_heads"
        )


@dataclass
class AdapterConfig(Config):
    """LLaMA-Adapter-style prefix: `num_prompt_tokens` learnable prompts on each of the top `num_layers` layers."""

    section = "adapter"
    enabled: bool = True
    num_layers: int = 30
    num_prompt_tokens: int = 10

    def problems(self) -> list[str]:
        return at_least(self, 1, "num_prompt_tokens")


MODEL_TYPE = "embodiedgpt"  # transformers' AutoConfig key (see embodiedgpt.auto)
ARCHITECTURE = "EmbodiedGPTForConditionalGeneration"
# keys of a config.json that belong to transformers (or to the file's format), not to the model's settings
TRANSFORMERS_KEYS = {
    "model_type", "architectures", "format_version", "transformers_version", "dtype", "torch_dtype", "_name_or_path",
    "output_hidden_states", "output_attentions", "return_dict", "chunk_size_feed_forward", "is_encoder_decoder",
    "id2label", "label2id", "problem_type",
}  # fmt: skip
# what transformers' Auto classes pass to `from_pretrained`; nothing is fetched, so these change nothing here
HUB_OPTIONS = {
    "adapter_kwargs", "cache_dir", "code_revision", "force_download", "local_files_only", "proxies", "revision",
    "subfolder", "token", "trust_remote_code", "use_safetensors", "_commit_hash", "_from_auto", "low_cpu_mem_usage",
}  # fmt: skip


@dataclass
class EmbodiedGPTConfig(Config):
    section = "model"
    vision: VisionConfig = field(default_factory=VisionConfig)
    former: FormerConfig = field(default_factory=FormerConfig)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    adapter: AdapterConfig = field(default_factory=AdapterConfig)
    image_token_id: int = 32000
    video_token_id: int = 32001
    max_length: int = 256

    def problems(self) -> list[str]:
        layers = self.language.num_hidden_layers
        found = rule(
            not self.adapter.enabled or 1 <= self.adapter.num_layers <= layers,
            f"adapter.num_layers must be in 1..language.num_hidden_layers ({layers}), got {self.adapter.num_layers}",
        )
        for name in ("image_token_id", "video_token_id"):
            value = getattr(self, name)
            found += rule(
                0 <= value < self.language.vocab_size,
                f"{name}={value} is outside the language vocabulary (size {self.language.vocab_size})",
            )
        found += rule(self.image_token_id != self.video_token_id, "image_token_id and video_token_id must differ")
        found += rule(
            self.max_length >= self.num_visual_prompts + 1, "max_length must leave room for the visual prompts"
        )
        return found

    def validate(self) -> None:
        """Check again after fields were changed in place (a config is checked when it is built)."""
        for part in (self.vision, self.former, self.language, self.adapter, self):
            problems = part.problems()
            if problems:
                raise ConfigError(self.section, [f"{part.section}.{p}" if part is not self else p for p in problems])

    @property
    def num_visual_prompts(self) -> int:
        """Soft prompts per image or clip: the former's queries plus one per `vision.cls_layers` entry."""
        return self.former.num_query_tokens + len(self.vision.cls_layers)

    # --- serialisation -------------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Any) -> EmbodiedGPTConfig:
        if isinstance(data, dict):
            data = {k: v for k, v in data.items() if k not in TRANSFORMERS_KEYS}
        return build(cls, data)

    def save(self, path: str | Path) -> None:
        """config.json, with the `model_type` and `architectures` that transformers' Auto classes read."""
        payload = {"model_type": MODEL_TYPE, "architectures": [ARCHITECTURE], "format_version": 1, **self.to_dict()}
        Path(path).write_text(json.dumps(payload, indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> EmbodiedGPTConfig:
        return cls.from_dict(read_json(path, "config file"))

    # --- presets -------------------------------------------------------------------------------------------------
    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> EmbodiedGPTConfig:
        """A named model preset, then `overrides`: top-level fields, or sub-config names mapped to dicts of fields."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; the model presets are {sorted(PRESETS)}")
        return override(cls.from_dict(copy.deepcopy(PRESETS[name])), overrides)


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
