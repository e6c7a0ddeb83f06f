"""Our config from a BLIP-2-family config.json (InstructBLIP, BLIP-2, the release's "husky"), read through
transformers' own config classes so that every field a folder leaves at its default gets that default."""

from __future__ import annotations

import copy
from typing import Any

import torch
from transformers import Blip2Config, InstructBlipConfig, PretrainedConfig

from embodiedgpt.configs import AdapterConfig, FormerConfig, LanguageConfig, VisionConfig

HUSKY_VISION_EPS = 1e-5  # the release's vision default, where BLIP-2's is 1e-6


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def family_config(raw: dict[str, Any], model_type: str) -> PretrainedConfig:
    """The folder's config as a transformers composite config (husky read as BLIP-2 with its own defaults)."""
    if model_type == "instructblip":
        return InstructBlipConfig.from_dict(raw)
    data = copy.deepcopy(raw)
    if model_type == "husky":  # read with BLIP-2's classes; the sub-configs' own type names would not resolve
        data["model_type"] = "blip-2"
        for section in ("vision_config", "qformer_config"):
            data[section] = {k: v for k, v in data.get(section, {}).items() if k != "model_type"}
        data["vision_config"].setdefault("layer_norm_eps", HUSKY_VISION_EPS)
    return Blip2Config.from_dict(data)


def dtype_name(tensor: torch.Tensor) -> str:
    name = str(tensor.dtype).removeprefix("torch.")
    _require(name in ("float32", "bfloat16", "float16"), f"unsupported checkpoint dtype {name}")
    return name


def vision_config(hf: PretrainedConfig, *, dtype: str, **layout: Any) -> VisionConfig:
    _require(hf.hidden_act == "gelu", f"vision hidden_act {hf.hidden_act!r}: only 'gelu' (EVA / BLIP-2) is supported")
    return VisionConfig(
        hidden_size=hf.hidden_size,
        num_hidden_layers=hf.num_hidden_layers,
        num_attention_heads=hf.num_attention_heads,
        intermediate_size=hf.intermediate_size,
        image_size=hf.image_size,
        patch_size=hf.patch_size,
        layer_norm_eps=hf.layer_norm_eps,
        qkv_bias=hf.qkv_bias,
        dtype=dtype,
        **layout,
    )


def former_config(hf: PretrainedConfig, num_query_tokens: int, *, text_input: bool, vocab_size: int) -> FormerConfig:
    _require(hf.hidden_act == "gelu", f"Q-Former hidden_act {hf.hidden_act!r}: only 'gelu' is supported")
    position = getattr(hf, "position_embedding_type", "absolute")
    _require(position == "absolute", f"Q-Former position_embedding_type {position!r}: only 'absolute' is supported")
    return FormerConfig(
        hidden_size=hf.hidden_size,
        num_hidden_layers=hf.num_hidden_layers,
        num_attention_heads=hf.num_attention_heads,
        intermediate_size=hf.intermediate_size,
        cross_attention_frequency=hf.cross_attention_frequency,
        num_query_tokens=num_query_tokens,
        vocab_size=vocab_size,
        max_position_embeddings=hf.max_position_embeddings,
        dropout=hf.hidden_dropout_prob,
        layer_norm_eps=hf.layer_norm_eps,
        pad_token_id=hf.pad_token_id if hf.pad_token_id is not None else 0,
        max_text_length=min(128, hf.max_position_embeddings - num_query_tokens),
        text_input=text_input,
    )


def language_config(hf: PretrainedConfig, *, vocab_size: int, dtype: str) -> LanguageConfig:
    _require(hf.model_type == "llama", f"the language model is {hf.model_type!r}; only LLaMA / Vicuna are supported")
    _require(hf.hidden_act == "silu", f"LLaMA hidden_act {hf.hidden_act!r}: only 'silu' is supported")
    rope = dict(getattr(hf, "rope_parameters", None) or {})
    _require(
        rope.get("rope_type", "default") == "default",
        f"LLaMA rope scaling {rope}: only the default rotary embedding is supported",
    )
    return LanguageConfig(
        hidden_size=hf.hidden_size,
        num_hidden_layers=hf.num_hidden_layers,
        num_attention_heads=hf.num_attention_heads,
        num_key_value_heads=hf.num_key_value_heads or hf.num_attention_heads,
        intermediate_size=hf.intermediate_size,
        vocab_size=vocab_size,
        max_position_embeddings=hf.max_position_embeddings,
        rms_norm_eps=hf.rms_norm_eps,
        rope_theta=float(rope.get("rope_theta", 10000.0)),
        tie_word_embeddings=bool(hf.tie_word_embeddings),
        dtype=dtype,
    )


def adapter_config(enabled: bool, num_llm_layers: int) -> AdapterConfig:
    """The paper's prefix (10 prompts on the top 30 layers), on fewer layers where the LLM has fewer."""
    default = AdapterConfig()
    return AdapterConfig(enabled=enabled, num_layers=min(default.num_layers, num_llm_layers))
