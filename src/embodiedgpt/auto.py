"""transformers' Auto classes open a model folder after `import embodiedgpt`:

    AutoConfig.from_pretrained(folder)                  -> EmbodiedGPTAutoConfig (`.to_embodiedgpt()`)
    AutoModel.from_pretrained(folder, dtype="bfloat16") -> EmbodiedGPTForConditionalGeneration, built on meta
    AutoProcessor.from_pretrained(folder)               -> EmbodiedGPTProcessor

The classes are this package's own, registered under the `embodiedgpt` model type that config.json carries: no
remote code is involved, and `trust_remote_code` is never needed."""

from __future__ import annotations

import dataclasses

from transformers import AutoConfig, AutoModel, AutoModelForImageTextToText, AutoProcessor, PreTrainedConfig

from embodiedgpt.configs import MODEL_TYPE, EmbodiedGPTConfig
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.processor import EmbodiedGPTProcessor

MODEL_FIELDS = tuple(field.name for field in dataclasses.fields(EmbodiedGPTConfig))


class EmbodiedGPTAutoConfig(PreTrainedConfig):
    """config.json as transformers reads it: the model's settings (sub-configs as dicts), checked when the model
    is built from it (`to_embodiedgpt`)."""

    model_type = MODEL_TYPE
    vision: dict | None = None
    former: dict | None = None
    language: dict | None = None
    adapter: dict | None = None
    image_token_id: int = 32000
    video_token_id: int = 32001
    max_length: int = 256

    def to_embodiedgpt(self) -> EmbodiedGPTConfig:
        settings = {name: getattr(self, name) for name in MODEL_FIELDS if getattr(self, name, None) is not None}
        return EmbodiedGPTConfig.from_dict(settings)


def register() -> None:
    """Registers the classes with transformers (once; registering again changes nothing)."""
    AutoConfig.register(MODEL_TYPE, EmbodiedGPTAutoConfig, exist_ok=True)
    for auto in (AutoModel, AutoModelForImageTextToText):
        auto.register(EmbodiedGPTAutoConfig, EmbodiedGPTForConditionalGeneration, exist_ok=True)
    AutoProcessor.register(EmbodiedGPTAutoConfig, EmbodiedGPTProcessor, exist_ok=True)
