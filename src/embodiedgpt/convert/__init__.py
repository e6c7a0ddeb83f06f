"""Checkpoint converters: public BLIP-2 / InstructBLIP / LLaMA folders and the paper's released weights into this
project's layout (config.json + model.safetensors + processor files + conversion.json).

Every converter maps source tensor names onto ours, fills the tensors the source cannot have by a stated rule
(inflated video embedding, zero-gated adapter, mean rows for added tokens ...), and refuses a load that would leave
any tensor silently random, or any source tensor unused, unless `allow_partial` is given.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from embodiedgpt.convert.blip2 import Converted, convert_blip_family
from embodiedgpt.convert.report import ConversionError, ConversionReport

# converter name -> the config.json model types it reads
SOURCES: dict[str, tuple[str, ...]] = {
    "instructblip": ("instructblip",),
    "blip2": ("blip-2",),
    "release": ("husky",),
}
REPORT_NAME = "conversion.json"

__all__ = ["SOURCES", "ConversionError", "ConversionReport", "Converted", "convert", "write"]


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
