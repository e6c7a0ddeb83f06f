"""LLM sampling against a local server that speaks the chat-completions protocol with scripted replies."""

from __future__ import annotations

import pytest

from chat_server import ScriptedServer
from embodiedgpt.llm_client import (
    LLMError,
    OpenAIChatBackend,
    RequestBudgetExceeded,
    SampleCache,
    Sampler,
    Sampling,
    user_message,
)


@pytest.fixture
def server():
    s = ScriptedServer()
    yield s
    s.server.shutdown()


def backend(server, **kw) -> OpenAIChatBackend:
    return OpenAIChatBackend(server.url, "test-model", api_key="k", backoff=0.001, **kw)


def test_samples_use_the_paper_settings_and_are_cached(server, tmp_path):
    sampler = Sampler(backend(server), SampleCache(tmp_path), concurrency=3)
    out = sampler.samples([user_message("caption one"), user_message("caption two")])
    assert out[1] == [f"caption two #{i}" for i in range(5)]
    assert server.requests == 10 == sampler.requests
    body = server.bodies[0]
    assert (body["temperature"], body["top_p"], body["model"], body["auth"]) == (0.9, 0.95, "test-model", "Bearer k")
    again = Sampler(backend(server), SampleCache(tmp_path)).samples([user_message("caption one")])
    assert again == [out[0]] and server.requests == 10  # the second run pays for nothing
    more = Sampler(backend(server), SampleCache(tmp_path), Sampling(num_samples=6))
    assert more.samples([user_message("caption one")])[0][:5] == out[0] and more.requests == 1


def test_rate_limits_server_errors_and_timeouts_are_retried(server, tmp_path):
    server.script = ["429", "500", "slow", "fine"]
    b = backend(server, timeout=0.2)
    assert b.complete(user_message("x"), Sampling(), 0) == "fine"
    assert server.requests == 4


def test_permanent_errors_and_garbage_are_reported_not_raised(server, tmp_path):
    server.script = ["400", "garbage"]
    sampler = Sampler(backend(server, max_retries=1), SampleCache(tmp_path), Sampling(num_samples=2), concurrency=1)
    results = sampler.samples([user_message("x")])[0]
    assert isinstance(results[0], LLMError) and "HTTP 400" in str(results[0])
    assert isinstance(results[1], LLMError) and "not a chat-completions reply" in str(results[1])
    assert not list(tmp_path.rglob("*.json"))  # failures are not cached


def test_giving_up_names_the_last_problem(server):
    server.script = ["500"] * 3
    with pytest.raises(LLMError, match=r"gave up after 3 attempts \(HTTP 500"):
        backend(server, max_retries=2).complete(user_message("x"), Sampling(), 0)


def test_request_budget(server, tmp_path):
    sampler = Sampler(backend(server), SampleCache(tmp_path), Sampling(num_samples=3), concurrency=1, budget=2)
    results = sampler.samples([user_message("x")])[0]
    assert results[:2] == ["x #0", "x #1"] and isinstance(results[2], RequestBudgetExceeded)
    assert server.requests == 2


def test_local_backend_samples_reproducibly(tmp_path):
    from transformers import LlamaConfig, LlamaForCausalLM

    from embodiedgpt.llm_client import LocalChatBackend
    from embodiedgpt.processing.tokenizers import train_tokenizer

    tokenizer = train_tokenizer(["C opens the drawer", "Plan: pull the handle Actions: 1. pull(handle)"], 300)
    config = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2
    )
    LlamaForCausalLM(config).save_pretrained(tmp_path / "lm")
    tokenizer.save_pretrained(tmp_path / "lm")
    local = LocalChatBackend(tmp_path / "lm")
    sampling = Sampling(max_tokens=6)
    first = local.complete(user_message("C opens the drawer"), sampling, 3)
    assert first == local.complete(user_message("C opens the drawer"), sampling, 3) and isinstance(first, str)
    with pytest.raises(FileNotFoundError, match="local LLM folder not found"):
        LocalChatBackend(tmp_path / "missing")
