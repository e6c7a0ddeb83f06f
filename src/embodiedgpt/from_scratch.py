"""Fresh models with the project's own small tokenizers, for tests, the demo and `embodiedgpt init`.

No pretrained weights exist on a fresh machine, so such a model starts from random weights (and says so).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch

from embodiedgpt.configs import EmbodiedGPTConfig
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing import prompts
from embodiedgpt.processing.processor import STOP_STRINGS, SYSTEM_PROMPT, EmbodiedGPTProcessor
from embodiedgpt.processing.tokenizers import train_tokenizer


def builtin_corpus() -> list[str]:
    """Every prompt the project writes, so a tokenizer trained on it covers the template and the prompt sets."""
    texts = [SYSTEM_PROMPT, *STOP_STRINGS, prompts.EGOCOT_PROMPT, prompts.EGOVQA_PROMPT]
    for prompt_set in (
        prompts.COT_PROMPTS,
        prompts.CAPTION_PROMPTS,
        prompts.VIDEO_CAPTION_PROMPTS,
        prompts.VQA_PROMPTS,
    ):
        texts.extend(prompt_set)
    texts.extend(prompts.GROUNDING_PREFIXES.values())
    return texts


def new_processor(config: EmbodiedGPTConfig, corpus: Iterable[str] = ()) -> EmbodiedGPTProcessor:
    """A processor whose two tokenizers are trained on `corpus` plus the built-in prompts, sized to `config`."""
    texts = [*builtin_corpus(), *corpus]
    return EmbodiedGPTProcessor.for_config(
        config,
        train_tokenizer(texts, config.language.vocab_size),
        train_tokenizer(texts, config.former.vocab_size),
    )


def new_model(
    config: EmbodiedGPTConfig, *, seed: int = 0, corpus: Iterable[str] = ()
) -> EmbodiedGPTForConditionalGeneration:
    """A randomly initialised model (seeded) with a freshly trained processor attached."""
    processor = new_processor(config, corpus)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = EmbodiedGPTForConditionalGeneration(config)
    model.processor = processor
    return model.eval()
