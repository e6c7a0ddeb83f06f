"""The BLIP-2 family into our model: InstructBLIP and BLIP-2 in the Hugging Face layout, and the paper's released
weights (model type "husky": BLIP-2 plus a joint video embedding and four multi-level CLS prompts).

    vision_model.*                      -> vision.vit.*                  (the release's video_embeddings.* too)
    query_tokens, qformer.*             -> former.query_tokens, former.qformer.*
    qformer.layernorm (BLIP-2, husky)   -> former.qformer.embeddings.layernorm
    layer_norms.N, vision_adapter.*     -> level_tokens.layer_norms.N, level_tokens.{fc1,fc2,layernorm}
    language_projection.*               -> language_projection.*         (where its sizes fit the LLM)
    language_model.* (or --llm's *)     -> language_model.*              (rows for <image>/<video> added)

BLIP-2 and the release have no text path in their Q-Former, so their converted former reads no text
(`former.text_input=false`); its unused text FFN is copied from the query FFN so that switching text on for
training starts from the query FFN, as BLIP-2's own pre-training did.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from transformers import LlamaConfig, PreTrainedTokenizerBase

from embodiedgpt.configs import EmbodiedGPTConfig
from embodiedgpt.convert import configs as hf
from embodiedgpt.convert.assemble import Mapping, assemble, pad_rows
from embodiedgpt.convert.checkpoints import read_config, read_state
from embodiedgpt.convert.conversion_report import ConversionReport
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.processor import EmbodiedGPTProcessor
from embodiedgpt.processing.tokenizers import IMAGE, VIDEO, ensure_visual_tokens, load_tokenizer

NAMES = {"instructblip": "InstructBLIP", "blip-2": "BLIP-2", "husky": "the EmbodiedGPT release"}
TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model", "tokenizer_config.json")
ROTARY_BUFFER = re.compile(r"\.rotary_emb\.inv_freq$")
ADAPTER_RULE = {"adapter.": "prefix adapter: fresh prompts, gates at zero (the LLM's outputs are unchanged)"}
VIDEO_RULE = {
    "vision.video_patch_embedding.": "Conv3D inflated from the 2D patch embedding, temporal embedding at zero "
    "(a static clip encodes like its image)"
}
NO_TEXT_RULE = {
    f"former.qformer.embeddings.{part}.": f"fresh text {part}: the source former has no text path "
    "(former.text_input=false)"
    for part in ("word_embeddings", "position_embeddings")
}


@dataclass
class Converted:
    model: EmbodiedGPTForConditionalGeneration
    report: ConversionReport


def _has_tokenizer(directory: Path) -> bool:
    return any((directory / name).is_file() for name in TOKENIZER_FILES)


def _tokenizer(directory: Path, what: str) -> PreTrainedTokenizerBase:
    if not _has_tokenizer(directory):
        raise FileNotFoundError(f"{directory} has no tokenizer ({' / '.join(TOKENIZER_FILES)}): {what}")
    return load_tokenizer(directory)


def release_cls_layers(num_layers: int, count: int = 4) -> list[int]:
    """The hidden-state indices whose CLS the release reads: every (L+1)//4-th, ending at the last layer."""
    depth = num_layers + 1
    return list(range(depth // count - 1, depth, depth // count))[:count]


def _rename(name: str, model_type: str) -> str | None:
    """Our name for a non-LLM source tensor, or None where it has none."""
    if name == "query_tokens":
        return "former.query_tokens"
    if name.startswith("vision_model.video_embeddings."):
        rest = name.removeprefix("vision_model.video_embeddings.").replace("patch_embedding.", "proj.", 1)
        return "vision.video_patch_embedding." + rest
    if name.startswith("vision_model."):
        return "vision.vit." + name.removeprefix("vision_model.")
    if name.startswith("qformer.layernorm.") and model_type != "instructblip":
        return "former.qformer.embeddings.layernorm." + name.removeprefix("qformer.layernorm.")
    if name.startswith("qformer."):
        return "former." + name
    if name.startswith("language_projection."):
        return name
    if name.startswith("layer_norms."):
        return "level_tokens." + name
    if name.startswith("vision_adapter."):
        return "level_tokens." + name.removeprefix("vision_adapter.")
    return None


def _token_id(tokenizer: PreTrainedTokenizerBase, token: str) -> int:
    value = tokenizer.convert_tokens_to_ids(token)
    assert isinstance(value, int)
    return value


def _tensor(state: dict[str, torch.Tensor], name: str, where: Path) -> torch.Tensor:
    if name not in state:
        raise ValueError(f"the checkpoint in {where} has no tensor {name}: not the layout of this converter")
    return state[name]


def _map_visual(state: dict[str, torch.Tensor], model_type: str, mapping: Mapping) -> None:
    for name, tensor in state.items():
        if name.startswith("language_model."):
            continue
        ours = _rename(name, model_type)
        if ours is None:
            mapping.unmapped.append(name)
        else:
            mapping.add(ours, tensor, name)
    if model_type == "instructblip":
        return
    rule = "text FFN copied from the query FFN (unused while former.text_input=false)"
    for name, tensor in state.items():
        for query, text in (("intermediate_query.", "intermediate."), ("output_query.", "output.")):
            if name.startswith("qformer.encoder.") and query in name:
                mapping.derive("former." + name.replace(query, text), tensor.clone(), rule)


def _map_language(
    state: dict[str, torch.Tensor], prefix: str, vocab_size: int, mapping: Mapping, *, source: str
) -> None:
    """LLaMA tensors (under `prefix` in `state`) -> language_model.*, embedding rows padded to `vocab_size`."""
    for name, tensor in state.items():
        if not name.startswith(prefix):
            continue
        if ROTARY_BUFFER.search(name):
            mapping.ignored[name] = "rotary frequencies: a buffer the model recomputes"
            continue
        ours = "language_model." + name.removeprefix(prefix)
        if ours.endswith(("embed_tokens.weight", "lm_head.weight")) and tensor.shape[0] < vocab_size:
            rows = f"{tensor.shape[0]}..{vocab_size - 1}"
            mapping.derive(ours, pad_rows(tensor, vocab_size), f"{source} rows kept; added token rows {rows} = mean")
        else:
            mapping.add(ours, tensor, name)


def convert_blip_family(
    source: str | Path,
    *,
    model_types: tuple[str, ...],
    llm: str | Path | None = None,
    adapter: bool = True,
    allow_partial: bool = False,
) -> Converted:
    """A model (with processor) and its conversion report from a BLIP-2-family folder, optionally with the LLaMA
    of another folder (`llm`) as the frozen LLM."""
    directory = Path(source)
    raw = read_config(directory)
    model_type = raw.get("model_type")
    if model_type not in model_types:
        expected = " or ".join(repr(t) for t in model_types)
        raise ValueError(f"{directory} holds a model of type {model_type!r}; expected {expected}")
    family = hf.family_config(raw, model_type)
    state = read_state(directory)
    text_input = model_type == "instructblip"
    mapping = Mapping(rules={**ADAPTER_RULE, **({} if model_type == "husky" else VIDEO_RULE)})
    if not text_input:
        mapping.rules.update(NO_TEXT_RULE)
    report = ConversionReport(source=str(directory), source_type=NAMES[model_type])

    if llm is None:
        if family.text_config.model_type != "llama":
            raise ValueError(
                f"the language model in {directory} is {family.text_config.model_type!r}; pass llm= (--llm) with a "
                "LLaMA / Vicuna folder"
            )
        text_config, llm_dir, llm_state, prefix = family.text_config, directory, state, "language_model."
    else:
        llm_dir = Path(llm)
        text_config = LlamaConfig.from_dict(read_config(llm_dir))
        llm_state, prefix = read_state(llm_dir), ""
        for name in state:
            if name.startswith("language_model."):
                mapping.ignored[name] = f"replaced by the LLM in {llm_dir}"
        report.notes.append(f"frozen LLM and its tokenizer from {llm_dir}")
    tokenizer = _tokenizer(llm_dir, "the LLM's tokenizer is needed to add <image> / <video>")
    before = len(tokenizer)
    ensure_visual_tokens(tokenizer)
    if before < text_config.vocab_size and len(tokenizer) > before:
        report.notes.append(
            f"the tokenizer has {before} tokens for {text_config.vocab_size} embedding rows: <image> / <video> "
            "take ids of existing rows"
        )
    former_dir = directory / "qformer_tokenizer"
    if text_input:
        former_tokenizer = _tokenizer(former_dir, "InstructBLIP's former reads the instruction with its own tokenizer")
        former_vocab = family.qformer_config.vocab_size
    else:  # the former reads no text; the LLM's tokenizer stands in, so switching text on later has a vocabulary
        former_tokenizer = load_tokenizer(llm_dir)
        former_vocab = len(former_tokenizer)
        report.notes.append("the former reads no text (former.text_input=false); its tokenizer is the LLM's")

    vision_layout: dict[str, Any] = {}
    if model_type == "husky":
        vision_raw = raw.get("vision_config", {})
        vision_layout = {
            "video_embedding": "joint",
            "video_patch_trained": True,  # the release trained its Conv3D: stage 3 must not inflate over it
            "cls_layers": release_cls_layers(family.vision_config.num_hidden_layers),
            "num_frames": int(vision_raw.get("num_frames", 8)),
            "temporal_patch_size": int(vision_raw.get("frame_stride", 2)),
        }
    vision_dtype = hf.dtype_name(_tensor(state, "vision_model.embeddings.patch_embedding.weight", directory))
    language_dtype = hf.dtype_name(_tensor(llm_state, prefix + "model.embed_tokens.weight", llm_dir))
    vocab_size = max(text_config.vocab_size, len(tokenizer))
    language = hf.language_config(text_config, vocab_size=vocab_size, dtype=language_dtype)
    config = EmbodiedGPTConfig(
        vision=hf.vision_config(family.vision_config, dtype=vision_dtype, **vision_layout),
        former=hf.former_config(
            family.qformer_config, family.num_query_tokens, text_input=text_input, vocab_size=former_vocab
        ),
        language=language,
        adapter=hf.adapter_config(adapter, language.num_hidden_layers),
        image_token_id=_token_id(tokenizer, IMAGE),
        video_token_id=_token_id(tokenizer, VIDEO),
    )

    _map_visual(state, model_type, mapping)
    _map_language(llm_state, prefix, vocab_size, mapping, source=str(llm_dir))
    projection = state.get("language_projection.weight")
    if llm is not None and projection is not None and projection.shape[0] != language.hidden_size:
        for name in ("language_projection.weight", "language_projection.bias"):
            mapping.tensors.pop(name, None)
            mapping.origin.pop(name, None)
            mapping.ignored[name] = f"maps into a {projection.shape[0]}-wide LLM; {llm_dir} is {language.hidden_size}"
        mapping.rules["language_projection."] = "fresh projection: the source one fits another LLM width"

    model = EmbodiedGPTForConditionalGeneration(config, load_pretrained_llm=False)
    assemble(model, mapping, report, allow_partial=allow_partial)
    if any(k.startswith("vision.video_patch_embedding.") for k in report.initialised):
        model.vision.video_patch_embedding.inflate_from(model.vision.vit.embeddings)
    model.processor = EmbodiedGPTProcessor.for_config(config, tokenizer, former_tokenizer)
    return Converted(model.eval(), report)
