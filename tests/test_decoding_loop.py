"""Our decoding loop (models/decoding_loop.py) against transformers' generate on the same LLaMA: the same tokens,
greedy and seeded sampling, with end tokens and stop strings that really end rows, padding after a row's end, the
same calls to a streamer; a generation config that asks for more goes to transformers."""

from __future__ import annotations

import pytest
import torch
from transformers import LogitsProcessorList

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.models import decoding_loop
from embodiedgpt.models.embodiedgpt import FiniteLogits
from gated_models import open_gates


class RecordingStreamer:
    def __init__(self) -> None:
        self.calls: list[list[int] | str] = []

    def put(self, tokens: torch.Tensor) -> None:
        self.calls.append(tokens.tolist())

    def end(self) -> None:
        self.calls.append("end")


@pytest.fixture(scope="module")
def model():
    return open_gates(new_model(EmbodiedGPTConfig.from_preset("tiny"), seed=0))


def _prompt(model) -> tuple[torch.Tensor, torch.Tensor]:
    ids = torch.tensor([[0, 0, 7, 8, 9, 10], [3, 6, 7, 8, 9, 11]])
    mask = (ids != 0).long()
    return model.language_model.get_input_embeddings()(ids), mask


def _both(model, sample: dict, **options) -> tuple[torch.Tensor, torch.Tensor, list, list]:
    """(ours, transformers') tokens and streamer calls for the same request, each from the same seed."""
    embeds, mask = _prompt(model)
    lm = model.language_model
    streams = (RecordingStreamer(), RecordingStreamer())
    sample = {"temperature": 1.0, "top_p": 1.0, "top_k": 0, **sample} if sample else {}
    warpers = decoding_loop.sampling_warpers(**sample) if sample else []
    with torch.inference_mode():
        torch.manual_seed(5)
        ours = decoding_loop.decode(
            lm, embeds, mask, max_new_tokens=10, processors=LogitsProcessorList([FiniteLogits(), *warpers]),
            do_sample=bool(sample), streamer=streams[0], **options,
        )  # fmt: skip
        torch.manual_seed(5)
        theirs = lm.generate(
            inputs_embeds=embeds, attention_mask=mask, max_new_tokens=10, do_sample=bool(sample),
            logits_processor=LogitsProcessorList([FiniteLogits()]), streamer=streams[1], **sample, **options,
        )  # fmt: skip
    return ours, theirs, streams[0].calls, streams[1].calls


SAMPLING = [{}, {"temperature": 0.8, "top_p": 0.9}, {"temperature": 1.4, "top_k": 15}]


@pytest.mark.parametrize("sample", SAMPLING)
def test_the_loop_gives_transformers_tokens_and_stream(model, sample):
    ours, theirs, ours_stream, their_stream = _both(model, sample, eos_token_id=None, pad_token_id=0)
    assert ours.shape == theirs.shape == (2, 10)
    assert torch.equal(ours, theirs)
    assert ours_stream == their_stream and ours_stream[-1] == "end" and len(ours_stream) == 12  # prompt, 10, end


@pytest.mark.parametrize("sample", SAMPLING)
def test_an_end_token_ends_its_row_as_in_transformers(model, sample):
    free, *_ = _both(model, sample, eos_token_id=None, pad_token_id=0)
    end = int(free[0, 3])  # a token the first row makes at its fourth step: with it as the end, that row ends there
    ours, theirs, ours_stream, their_stream = _both(model, sample, eos_token_id=end, pad_token_id=1)
    assert torch.equal(ours, theirs) and ours_stream == their_stream
    first_end = int((ours[0] == end).nonzero()[0])
    assert first_end <= 3 and (ours[0, first_end + 1 :] == 1).all()  # padding after the end
    if (ours[1] != end).all():  # the other row ran on to the limit
        assert ours.shape[1] == 10


def test_a_stop_string_ends_its_row_as_in_transformers(model):
    tokenizer = model.processor.tokenizer
    free, *_ = _both(model, {}, eos_token_id=None, pad_token_id=0)
    stop = tokenizer.decode(free[0, 2:4])
    assert stop.strip(), "the chosen tokens must decode to some text"
    ours, theirs, ours_stream, their_stream = _both(
        model, {}, eos_token_id=2, pad_token_id=0, stop_strings=[stop], tokenizer=tokenizer
    )
    assert torch.equal(ours, theirs) and ours_stream == their_stream
    assert stop in tokenizer.decode(ours[0][:4]) and (ours[0, 4:] == 0).all()  # ended: padding after


def test_the_plain_generation_config_is_known_and_others_go_to_transformers(model, monkeypatch):
    config = model.language_model.generation_config
    assert decoding_loop.plain_generation_config(config)
    ids = torch.tensor([[3, 6, 7, 8, 9, 11]])
    with torch.inference_mode():
        mine = model.generate(ids, max_new_tokens=6)
    called = []
    real = decoding_loop.decode
    monkeypatch.setattr("embodiedgpt.models.embodiedgpt.decode", lambda *a, **k: called.append(1) or real(*a, **k))
    monkeypatch.setattr(config, "repetition_penalty", 1.5)
    assert not decoding_loop.plain_generation_config(config)
    with torch.inference_mode():
        penalised = model.generate(ids, max_new_tokens=6)
        model.lean_inference = False
        reference = model.generate(ids, max_new_tokens=6)
        model.lean_inference = True
    assert called == [] and torch.equal(penalised, reference)  # transformers applied the penalty, both times
    monkeypatch.undo()
    with torch.inference_mode():
        assert torch.equal(model.generate(ids, max_new_tokens=6), mine)
