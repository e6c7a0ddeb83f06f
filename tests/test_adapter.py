import math
from dataclasses import replace

import pytest
import torch
from transformers import LlamaForCausalLM

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.models.language import PrefixAdapter, build_language_model, hf_language_config


def logits(model, ids):
    return model.language_model(input_ids=ids).logits


def test_adapter_at_init_gives_exactly_the_frozen_llm_logits(model):
    ids = torch.randint(6, 400, (2, 12))
    with model.adapter_disabled():
        base = logits(model, ids)
    assert torch.equal(logits(model, ids), base)


def test_adapter_changes_logits_once_gates_open_and_switches_off_exactly(model, open_gates):
    ids = torch.randint(6, 400, (2, 12))
    with model.adapter_disabled():
        base = logits(model, ids)
    open_gates(model)
    adapted = logits(model, ids)
    assert (adapted - base).abs().max() > 1e-3
    with model.adapter_disabled():
        assert torch.equal(logits(model, ids), base)
    assert torch.equal(logits(model, ids), adapted)


def test_prefix_attention_matches_an_independent_computation():
    """One layer's gated prompt attention, computed here from the definition (single head group, no GQA)."""
    config = EmbodiedGPTConfig.from_preset("tiny", language={"num_key_value_heads": 2})
    torch.manual_seed(0)
    llm = LlamaForCausalLM(hf_language_config(config.language)).eval()
    adapter = PrefixAdapter(config.adapter, config.language)
    with torch.no_grad():
        adapter.gates.normal_()
    attention = llm.model.layers[0].self_attn
    hidden = torch.randn(1, 5, 32)
    position_ids = torch.arange(5)[None]
    cos, sin = llm.model.rotary_emb(hidden, position_ids)
    got = adapter.prefix_attention(attention, 0, hidden, (cos, sin))

    heads, d = 2, 16
    q = attention.q_proj(hidden).view(5, heads, d)
    k = attention.k_proj(adapter.prompts[0]).view(-1, heads, d)
    v = attention.v_proj(adapter.prompts[0]).view(-1, heads, d)
    expected = torch.zeros(5, heads, d)
    for h in range(heads):
        for s in range(5):
            c, si = cos[0, s], sin[0, s]
            qh = q[s, h]
            rotated = torch.cat([-qh[d // 2 :], qh[: d // 2]])
            qr = qh * c + rotated * si
            weights = torch.softmax(k[:, h] @ qr / math.sqrt(d), dim=0)
            expected[s, h] = math.tanh(adapter.gates[0, h].item()) * (weights @ v[:, h])
    expected = attention.o_proj(expected.reshape(1, 5, heads * d))
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)


def test_prompt_keys_and_values_are_computed_once_per_set_of_weights(model, open_gates):
    open_gates(model)
    adapter, ids = model.adapter, torch.randint(6, 400, (1, 8))
    projections = [model.language_model.model.layers[adapter.first_layer + i].self_attn.k_proj
                   for i in range(adapter.num_layers)]  # fmt: skip
    calls = []
    hooks = [p.register_forward_hook(lambda m, i, o: calls.append(i[0].dim())) for p in projections]
    try:
        with torch.no_grad():
            first = logits(model, ids)
            calls.clear()
            assert torch.equal(logits(model, ids), first)  # from the cache ...
            assert calls == [3] * adapter.num_layers  # ... k_proj ran on the (B, S, D) tokens, never the (n, D) prompts
            adapter.prompts.add_(0.5)  # an in-place change (what an optimiser step does): recomputed
            moved = logits(model, ids)
            projections[0].weight.mul_(1.1)  # a changed LLM weight too
            scaled = logits(model, ids)
        assert not torch.equal(moved, first) and not torch.equal(scaled, moved)
        adapter._prompt_cache.clear()
        with torch.no_grad():
            torch.testing.assert_close(logits(model, ids), scaled, rtol=0, atol=0)  # what a fresh computation gives
        adapter.cache_prompts = False  # the old path, kept for benchmarks: recomputed at every call, same logits
        calls.clear()
        with torch.no_grad():
            assert torch.equal(logits(model, ids), scaled)
        assert calls.count(2) == adapter.num_layers
        adapter.cache_prompts = True
        calls.clear()
        loss = model.language_model(input_ids=ids, labels=ids).loss  # with autograd: never cached
        assert calls.count(2) == adapter.num_layers
        loss.backward()
        assert adapter.prompts.grad is not None and adapter.prompts.grad.abs().sum() > 0
    finally:
        for hook in hooks:
            hook.remove()


def test_a_model_made_under_inference_mode_generates_as_any_other(open_gates):
    """Its weights keep no version counter: its prompts' keys and values are computed at every call instead."""
    config, ids = EmbodiedGPTConfig.from_preset("tiny"), torch.tensor([[3, 6, 7, 8, 9, 11]])
    made = open_gates(new_model(config, seed=0))
    with torch.inference_mode():
        inside = open_gates(new_model(config, seed=0))
        assert inside.adapter.prompts.is_inference()
        assert torch.equal(inside.generate(ids, max_new_tokens=6), made.generate(ids, max_new_tokens=6))
        assert inside.adapter._prompt_cache == {}


def test_adapter_only_trains_prompts_and_gates(model, open_gates):
    open_gates(model)
    ids = torch.randint(6, 400, (1, 8))
    model.language_model(input_ids=ids, labels=ids).loss.backward()
    assert model.adapter.prompts.grad is not None and model.adapter.prompts.grad.abs().sum() > 0
    assert model.adapter.gates.grad is not None
    assert all(p.grad is None for p in model.language_model.parameters())


def test_adapter_sits_on_the_top_layers_only(model):
    hooked = [bool(layer.self_attn._forward_hooks) for layer in model.language_model.model.layers]
    assert hooked == [True, True]
    config = EmbodiedGPTConfig.from_preset("tiny", adapter={"num_layers": 1})
    from embodiedgpt import EmbodiedGPTForConditionalGeneration

    one = EmbodiedGPTForConditionalGeneration(config)
    assert [bool(layer.self_attn._forward_hooks) for layer in one.language_model.model.layers] == [False, True]


def test_language_model_loads_from_a_local_llama_folder(tmp_path):
    config = EmbodiedGPTConfig.from_preset("tiny").language
    llama = LlamaForCausalLM(hf_language_config(replace(config, vocab_size=500)))
    llama.save_pretrained(tmp_path)

    loaded = build_language_model(replace(config, pretrained_path=str(tmp_path)))
    assert loaded.config.vocab_size == 512  # resized for the added placeholder tokens
    torch.testing.assert_close(loaded.model.embed_tokens.weight[:500], llama.model.embed_tokens.weight)
    with pytest.raises(ValueError, match="hidden_size"):
        build_language_model(replace(config, pretrained_path=str(tmp_path), hidden_size=64, num_attention_heads=2))
    with pytest.raises(FileNotFoundError, match=r"no config\.json"):
        build_language_model(replace(config, pretrained_path=str(tmp_path / "nothing")))
