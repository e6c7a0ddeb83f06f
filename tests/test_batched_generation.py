"""Greedy replies generated together, in padded batches, equal the replies generated one at a time: directly
(generate_batch) and through the server's engine under concurrent requests."""

from __future__ import annotations

import threading

import pytest
import torch

from embodiedgpt.inference import (
    GenerationOptions,
    Visual,
    _padded,
    generate_batch,
    generate_from_inputs,
    prepare_inputs,
)
from embodiedgpt.models import lean_llama
from embodiedgpt.processing.processor import Message
from embodiedgpt.serving.engine import Engine

PROMPTS = ["What is in the image?", "Plan how to open the drawer, step by step.", "Hi", "Describe the scene in words."]


def _prepared(model, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    generator = torch.Generator().manual_seed(seed)
    size = model.processor.image_size
    prepared = []
    for prompt in PROMPTS:
        pixels = torch.rand(1, 3, size, size, generator=generator)
        prepared.append(prepare_inputs(model.processor, [Message("human", prompt)], Visual(pixels, "image")))
    return prepared


def test_a_padded_batch_gives_each_request_its_one_at_a_time_reply(model, open_gates):
    open_gates(model)
    prepared = _prepared(model)
    assert len({p["input_ids"].shape[1] for p in prepared}) > 1  # the prompts need padding
    options = [GenerationOptions(max_new_tokens=n) for n in (12, 5, 20, 1)]  # each its own limit
    alone = [generate_from_inputs(model, p, o) for p, o in zip(prepared, options, strict=True)]
    together = generate_batch(model, prepared, options)
    assert together == alone
    assert [r.completion_tokens for r in together] == [r.completion_tokens for r in alone]
    stopped = [GenerationOptions(max_new_tokens=20, stop=(alone[2].text[3:5],))] * 2  # a stop inside the reply
    assert generate_batch(model, prepared[2:4], stopped) == [
        generate_from_inputs(model, p, o) for p, o in zip(prepared[2:4], stopped, strict=True)
    ]
    with pytest.raises(ValueError, match="greedy requests with the same stop strings"):
        generate_batch(model, prepared[:2], [GenerationOptions(), GenerationOptions(do_sample=True, seed=1)])
    text_only = prepare_inputs(model.processor, [Message("human", "Hi")], None)
    with pytest.raises(ValueError, match="the same inputs"):
        generate_batch(model, [prepared[0], text_only], [GenerationOptions()] * 2)


def test_a_batch_runs_its_system_prompt_once_and_pads_after_it(model, open_gates, monkeypatch):
    """Requests begin with the same system prompt: the batch is padded after it (not on the left), and the prompt
    pass runs it once, for one row; each reply is still its one-at-a-time reply, padded or not."""
    open_gates(model)
    prepared = _prepared(model)
    system = _padded(model.processor, prepared)
    first_image = int((prepared[0]["input_ids"][0] == model.processor.image_token_id).nonzero()[0])
    shared = model._shared_prefix(system["input_ids"], system["attention_mask"])
    assert shared == first_image > 8  # the whole system prompt, up to the image
    width = system["input_ids"].shape[1]
    for row, alone in zip(system["input_ids"], prepared, strict=True):
        own = alone["input_ids"][0]
        gap = width - len(own)
        assert torch.equal(row[:shared], own[:shared]) and torch.equal(row[shared + gap :], own[shared:])
        assert (row[shared : shared + gap] == model.processor.tokenizer.pad_token_id).all()
    passes = []
    lean = lean_llama.lean_forward

    def counting(*args, **kwargs):
        tokens = kwargs.get("input_ids")
        passes.append(tuple((tokens if tokens is not None else kwargs["inputs_embeds"]).shape))
        return lean(*args, **kwargs)

    monkeypatch.setattr(lean_llama, "lean_forward", counting)
    options = [GenerationOptions(max_new_tokens=6)] * 2
    for pair in (prepared[:2], [prepared[1], prepared[1]]):  # padded; of one length (no padding after a cache)
        alone = [generate_from_inputs(model, p, o) for p, o in zip(pair, options, strict=True)]
        passes.clear()
        assert generate_batch(model, pair, options) == alone
        assert passes[0][:2] == (1, shared) and passes[1][0] == 2 and passes[1][1] > 1  # the prefix for one row,
        # then the rows' own tokens in one lean pass
    without = model._shared_prefix(system["input_ids"][:1], system["attention_mask"][:1])
    assert without == 0  # one row: nothing to share


def test_concurrent_requests_share_forward_passes_and_get_their_own_replies(model, open_gates):
    open_gates(model)
    size = model.processor.image_size
    visuals = [Visual(torch.rand(1, 3, size, size, generator=torch.Generator().manual_seed(i)), "image")
               for i in range(len(PROMPTS))]  # fmt: skip
    options = GenerationOptions(max_new_tokens=16)
    sequential = Engine(model, "tiny", max_batch=1)
    expected = [sequential.reply([Message("human", p)], v, options) for p, v in zip(PROMPTS, visuals, strict=True)]
    engine = Engine(model, "tiny", max_waiting=16, max_batch=8)
    assert engine.batcher is not None
    got: dict[int, object] = {}
    start = threading.Barrier(2 * len(PROMPTS))

    def ask(i: int) -> None:
        start.wait()
        got[i] = engine.reply([Message("human", PROMPTS[i % len(PROMPTS)])], visuals[i % len(PROMPTS)], options)

    with engine.lock:  # the first arrivals wait, so the rest queue behind them and are batched
        threads = [threading.Thread(target=ask, args=(i,)) for i in range(2 * len(PROMPTS))]
        for thread in threads:
            thread.start()
        while engine.batcher.in_flight < len(threads):
            threading.Event().wait(0.01)
    for thread in threads:
        thread.join()
    assert [got[i] for i in range(len(threads))] == expected * 2
    assert max(engine.batcher.batches) > 1 and sum(engine.batcher.batches) == len(threads)
    sampled = GenerationOptions(max_new_tokens=8, do_sample=True, seed=3)  # runs alone: its random stream is its own
    assert engine.reply([Message("human", "Hi")], visuals[0], sampled) == sequential.reply(
        [Message("human", "Hi")], visuals[0], sampled
    )
    assert sum(engine.batcher.batches) == len(threads)
    engine.close()
