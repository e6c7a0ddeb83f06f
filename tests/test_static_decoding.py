"""Compiled single-row decoding steps (models/static_decoding.py): the lean step's logits and cache at every step,
the same tokens from `generate` (greedy and seeded sampling), and the lean steps wherever a step is not one row.
One model for the whole module: each model compiles its step once (some seconds here)."""

from __future__ import annotations

import pytest
import torch
from transformers import DynamicCache

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.inference import GenerationOptions
from embodiedgpt.models import lean_llama, static_decoding
from embodiedgpt.processing.processor import Message
from embodiedgpt.serving.engine import Engine
from gated_models import open_gates


@pytest.fixture(scope="module")
def model():
    return open_gates(new_model(EmbodiedGPTConfig.from_preset("tiny"), seed=0))


@pytest.fixture
def compiled_steps(monkeypatch):
    """How many steps went through the compiled step, and how many were declined."""
    counts = {"compiled": 0, "declined": 0}
    real = static_decoding.static_step

    def counting(*args, **kwargs):
        logits = real(*args, **kwargs)
        counts["compiled" if logits is not None else "declined"] += 1
        return logits

    monkeypatch.setattr(static_decoding, "static_step", counting)
    return counts


def test_compiled_steps_give_the_lean_steps_logits_and_cache(model, compiled_steps):
    lm = model.language_model
    ids = torch.tensor([[3, 6, 7, 8, 9, 11]])
    caches = {flag: DynamicCache(config=lm.config) for flag in (False, True)}
    with torch.inference_mode():
        for cache in caches.values():
            lean_llama.lean_forward(lm, model.adapter, input_ids=ids, cache=cache)
        mask = torch.ones(1, 6, dtype=torch.long)
        for step in range(4):
            mask = torch.cat([mask, torch.ones(1, 1, dtype=torch.long)], dim=1)
            logits = {
                flag: lean_llama.lean_forward(
                    lm, model.adapter, input_ids=torch.tensor([[5 + step]]), cache=cache, compiled_steps=flag,
                    attention_mask=mask if step % 2 else None,
                ).logits
                for flag, cache in caches.items()
            }  # fmt: skip
            assert logits[True].shape == (1, 1, lm.config.vocab_size)
            torch.testing.assert_close(logits[True], logits[False], rtol=1e-5, atol=1e-5)
    assert compiled_steps == {"compiled": 4, "declined": 0}
    assert caches[True].get_seq_length() == caches[False].get_seq_length() == 10
    for mine, reference in zip(caches[True].layers, caches[False].layers, strict=True):
        torch.testing.assert_close(mine.keys, reference.keys)
        torch.testing.assert_close(mine.values, reference.values)
        assert mine.lean_buffers[0].shape[-2] == 128  # a power of two: few shapes to compile for


@pytest.mark.parametrize("options", [{}, {"do_sample": True, "temperature": 0.9, "top_p": 0.9, "seed": 3}])
def test_generate_gives_the_same_tokens_with_compiled_steps(model, compiled_steps, options):
    ids = torch.tensor([[3, 6, 7, 8, 9, 11]])
    with torch.inference_mode():
        lean = model.generate(ids, max_new_tokens=12, **options)
        model.compiled_decoding = True
        try:
            compiled = model.generate(ids, max_new_tokens=12, **options)
        finally:
            model.compiled_decoding = False
    assert torch.equal(compiled, lean)
    assert compiled_steps == {"compiled": compiled.shape[1] - 1, "declined": 0}


def test_a_batch_takes_the_lean_steps(model, compiled_steps):
    ids = torch.tensor([[0, 0, 7, 8, 9, 10], [3, 6, 7, 8, 9, 11]])
    mask = (ids != 0).long()
    with torch.inference_mode():
        lean = model.generate(ids, mask, max_new_tokens=5)
        model.compiled_decoding = True
        try:
            same = model.generate(ids, mask, max_new_tokens=5)
        finally:
            model.compiled_decoding = False
    assert torch.equal(same, lean)
    assert compiled_steps == {"compiled": 0, "declined": same.shape[1] - 1}


def test_the_server_replies_the_same_with_compiled_decoding(model, compiled_steps, tmp_path):
    """`serve --compiled-decoding` (Engine.from_folder(..., compiled_decoding=True)): the same reply, a lone one
    through compiled steps."""
    model.save_pretrained(tmp_path / "model")
    options = GenerationOptions(max_new_tokens=8)
    conversation = [Message("human", "What is on the table?")]
    replies = {}
    for compiled in (False, True):
        engine = Engine.from_folder(tmp_path / "model", max_batch=1, compiled_decoding=compiled)
        assert engine.model.compiled_decoding is compiled
        replies[compiled] = engine.reply(conversation, None, options)
        engine.close()
    assert replies[True].text == replies[False].text
    assert compiled_steps["compiled"] > 0
