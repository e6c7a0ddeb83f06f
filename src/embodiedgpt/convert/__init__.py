"""Checkpoint converters: public BLIP-2 / InstructBLIP / LLaMA folders and the paper's released weights into this
project's layout (config.json + model.safetensors + processor files + conversion.json).

Every converter maps source tensor names onto ours, fills the tensors the source cannot have by a stated rule
(inflated video embedding, zero-gated adapter, mean rows for added tokens ...), and refuses a load that would leave
any tensor silently random, or any source tensor unused, unless `allow_partial` is given.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

from embodiedgpt.convert.blip2 import Converted, convert_blip_family
from embodiedgpt.convert.conversion_report import ConversionError, ConversionReport
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration

# converter name -> the config.json model types it reads
SOURCES: dict[str, tuple[str, ...]] = {
    "instructblip": ("instructblip",),
    "blip2": ("blip-2",),
    "release": ("husky",),
}
REPORT_NAME = "conversion.json"

__all__ = [
    "SOURCES",
    "ConversionError",
    "ConversionReport",
    "Converted",
    "convert",
    "from_instructblip",
    "from_release",
    "write",
]


def convert(
    kind: str,
    source: str | Path,
    *,
    llm: str | Path | None = None,
    adapter: bool = True,
    allow_partial: bool = False,
) -> Converted:
    """Our model and a report from a `kind` folder (one of SOURCES); `llm` replaces its LLM by a LLaMA folder."""
    if kind not in SOURCES:
        raise ValueError(f"unknown converter {kind!r}; choose one of {sorted(SOURCES)}")
    return convert_blip_family(source, model_types=SOURCES[kind], llm=llm, adapter=adapter, allow_partial=allow_partial)


def from_instructblip(
    source: str | Path, *, llm: str | Path | None = None, allow_partial: bool = False
) -> EmbodiedGPTForConditionalGeneration:
    """A model from a local InstructBLIP folder (Hugging Face layout), its LLM optionally replaced by the LLaMA /
    Vicuna folder `llm`. The per-tensor report is `model.conversion_report`."""
    return _converted("instructblip", source, llm=llm, allow_partial=allow_partial)


def from_release(source: str | Path, *, allow_partial: bool = False) -> EmbodiedGPTForConditionalGeneration:
    """A model from the paper's released weights (model type "husky"); the report is `model.conversion_report`."""
    return _converted("release", source, allow_partial=allow_partial)


def _converted(kind: str, source: str | Path, **options: Any) -> EmbodiedGPTForConditionalGeneration:
    converted = convert(kind, source, **options)
    converted.model.conversion_report = converted.report
    return converted.model


def write(converted: Converted, destination: str | Path, *, overwrite: bool = False) -> Path:
    """Our layout in `destination` (config, safetensors, processor) plus conversion.json; written to a partial
    folder first, so a killed conversion leaves no half-written model behind."""
    destination = Path(destination)
    if destination.exists() and not overwrite:
        raise FileExistsError(f"{destination} exists; pass overwrite (--force) to replace it")
    partial = destination.with_name(destination.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    converted.model.save_pretrained(partial)
    converted.report.save(partial / REPORT_NAME)
    if destination.exists():
        shutil.rmtree(destination)
    partial.rename(destination)
    return destination
