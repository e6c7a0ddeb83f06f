"""The lean inference passes (models/lean_llama.py): transformers' logits and cache for prompts and at every decoding
step, the same tokens from `generate` (greedy, seeded sampling, left-padded batches), and transformers' own forward
everywhere else."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from transformers import DynamicCache, LogitsProcessorList

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.models import bf16_products, lean_llama, row_kernels
from embodiedgpt.models.decoding_loop import decode
from gated_models import open_gates


def _model(kv_heads: int = 1, seed: int = 0):
    config = EmbodiedGPTConfig.from_preset("tiny", language={"num_key_value_heads": kv_heads})
    return open_gates(new_model(config, seed=seed))


def _prompt(model, batch: int, length: int, padded: bool) -> tuple[torch.Tensor, torch.Tensor]:
    embeds = torch.randn(
        batch, length, model.language_model.config.hidden_size, generator=torch.Generator().manual_seed(2)
    )
    mask = torch.ones(batch, length, dtype=torch.long)
    if padded:
        mask[0, :3] = 0  # the first row is left-padded by three
    return embeds, mask


@pytest.mark.parametrize("kv_heads", [1, 2])  # grouped-query attention (tiny: 2 heads) and plain multi-head
@pytest.mark.parametrize("padded", [False, True])
@pytest.mark.parametrize("adapter_on", [True, False])
def test_a_lean_step_gives_transformers_logits_and_cache(kv_heads, padded, adapter_on):
    model = _model(kv_heads)
    lm = model.language_model
    embeds, mask = _prompt(model, 2, 7, padded)
    position = (mask.cumsum(-1) - 1).clamp(min=0)
    with torch.inference_mode(), model.adapter_disabled() if not adapter_on else torch.inference_mode():
        ours, theirs = DynamicCache(config=lm.config), DynamicCache(config=lm.config)
        for cache in (ours, theirs):
            lm(inputs_embeds=embeds, attention_mask=mask, position_ids=position, cache=cache, use_cache=True)
        for step in range(3):
            ids = torch.tensor([[5 + step], [9 + step]])
            mask = torch.cat([mask, torch.ones(2, 1, dtype=torch.long)], dim=1)
            position = position[:, -1:] + 1
            step_args = {"input_ids": ids, "attention_mask": mask, "position_ids": position, "use_cache": True}
            expected = lm(**step_args, cache=theirs).logits
            got = lean_llama.lean_forward(lm, model.adapter, **step_args, cache=ours).logits
            assert got.shape == expected.shape == (2, 1, lm.config.vocab_size)
            torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
        for mine, reference in zip(ours.layers, theirs.layers, strict=True):
            torch.testing.assert_close(mine.keys, reference.keys)
            torch.testing.assert_close(mine.values, reference.values)


def test_zero_gates_are_left_out_of_inference_and_change_nothing(monkeypatch):
    """A fresh model's gates are zero (tanh(0) = 0): without autograd its prompt attention adds exactly nothing, even
    where the gates would train, so the lean passes leave it out; the logits are those of computing it."""
    model = new_model(EmbodiedGPTConfig.from_preset("tiny"), seed=0)
    lm = model.language_model
    assert model.adapter.gates.requires_grad and not bool(model.adapter.gates.any())
    embeds, mask = _prompt(model, 2, 7, True)
    logits = {}
    with torch.inference_mode():
        for path in ("computed", "left out"):
            if path == "left out":
                monkeypatch.undo()
                monkeypatch.setattr(model.adapter, "prompt_attention", _refuse)
            else:
                monkeypatch.setattr(model.adapter, "adds_nothing", lambda: False)
            cache = DynamicCache(config=lm.config)
            prompt = lean_llama.lean_forward(lm, model.adapter, inputs_embeds=embeds, attention_mask=mask, cache=cache)
            step_mask = torch.cat([mask, torch.ones(2, 1, dtype=torch.long)], dim=1)
            step = lean_llama.lean_forward(
                lm, model.adapter, input_ids=torch.tensor([[5], [9]]), attention_mask=step_mask, cache=cache
            )
            logits[path] = prompt.logits, step.logits
    for computed, left_out in zip(logits["computed"], logits["left out"], strict=True):
        assert torch.equal(computed, left_out)


def _refuse(*args, **kwargs):
    raise AssertionError("this path must not run")


@pytest.mark.parametrize("kv_heads", [1, 2])
@pytest.mark.parametrize("adapter_on", [True, False])
@pytest.mark.parametrize("as_ids", [True, False])
@pytest.mark.parametrize("padding", ["none", "left", "right"])
def test_a_prompt_gives_transformers_logits_and_cache(kv_heads, adapter_on, as_ids, padding):
    model = _model(kv_heads)
    lm = model.language_model
    embeds, _ = _prompt(model, 2, 7, False)
    prompt = {"input_ids": torch.arange(3, 17).view(2, 7)} if as_ids else {"inputs_embeds": embeds}
    mask = torch.ones(2, 7, dtype=torch.long)
    if padding != "none":
        mask[0, :3] = 0 if padding == "left" else 1
        mask[1, 4:] = 0 if padding == "right" else 1
    real = mask.bool()
    with torch.inference_mode(), model.adapter_disabled() if not adapter_on else torch.inference_mode():
        for keep in (0, 1) if padding == "none" else (0,):
            expected = lm(**prompt, attention_mask=mask, logits_to_keep=keep, use_cache=True)
            got = lean_llama.lean_forward(lm, model.adapter, **prompt, attention_mask=mask, logits_to_keep=keep)
            assert got.logits.shape == expected.logits.shape == (2, keep or 7, lm.config.vocab_size)
            assert torch.isfinite(got.logits).all()
            rows = real[:, -keep:] if keep else real  # padded positions: values that reach no other token
            torch.testing.assert_close(got.logits[rows], expected.logits[rows], rtol=1e-5, atol=1e-5)
            for mine, reference in zip(got.cache.layers, expected.cache.layers, strict=True):  # made, as transformers
                torch.testing.assert_close(mine.keys.transpose(1, 2)[real], reference.keys.transpose(1, 2)[real])
        assert lean_llama.lean_forward(lm, model.adapter, **prompt, use_cache=False).cache is None


@pytest.mark.parametrize("padded", [False, True])
def test_a_prompt_after_cached_tokens_gives_the_logits_of_the_whole_prompt(padded):
    """A batch's shared prefix: its tokens run once, for one row, the cache repeated over the rows, then the rows'
    own tokens (padded after the prefix, or not at all: several new tokens after a cache need a mask of their
    own, SDPA's is_causal aligning them with the first keys) give the logits of the whole prompt in one pass."""
    model = _model(2)
    lm = model.language_model
    embeds, mask = _prompt(model, 2, 9, False)
    embeds[1, :4] = embeds[0, :4]  # the shared tokens
    if padded:
        mask[0, 4:6] = 0  # the first row's own tokens are two fewer: padding after the prefix
    position = (mask.cumsum(-1) - 1).masked_fill(mask == 0, 0)
    own = mask[:, 4:].bool()
    with torch.inference_mode():
        whole = lm(inputs_embeds=embeds, attention_mask=mask, position_ids=position, use_cache=True)
        expected = whole.logits[:, 4:]
        cache = DynamicCache(config=lm.config)
        lean_llama.lean_forward(lm, model.adapter, inputs_embeds=embeds[:1, :4], position_ids=position[:1, :4],
                                cache=cache)  # fmt: skip
        cache.batch_repeat_interleave(2)
        got = lean_llama.lean_forward(
            lm, model.adapter, inputs_embeds=embeds[:, 4:], attention_mask=mask, position_ids=position[:, 4:],
            cache=cache,
        ).logits  # fmt: skip
    assert cache.get_seq_length() == 9
    torch.testing.assert_close(got[own], expected[own], rtol=1e-5, atol=1e-5)
    valid = mask.bool()
    for mine, reference in zip(cache.layers, whole.past_key_values.layers, strict=True):  # the repeated prefix too
        torch.testing.assert_close(mine.keys.transpose(1, 2)[valid], reference.keys.transpose(1, 2)[valid])
        torch.testing.assert_close(mine.values.transpose(1, 2)[valid], reference.values.transpose(1, 2)[valid])


@pytest.fixture
def lean_lengths(monkeypatch):
    """The sequence length of every call that took the lean path."""
    lengths = []
    lean = lean_llama.lean_forward

    def counting(*args, **kwargs):
        tokens = kwargs.get("input_ids")
        lengths.append((tokens if tokens is not None else kwargs["inputs_embeds"]).shape[1])
        return lean(*args, **kwargs)

    monkeypatch.setattr(lean_llama, "lean_forward", counting)
    return lengths


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"do_sample": True, "temperature": 0.9, "top_p": 0.9, "seed": 3},
        {"do_sample": True, "temperature": 1.3, "top_k": 20, "seed": 4},
        {"stop_strings": ("###", "zzzz")},  # generate() then hands its tokenizer to every pass
    ],
)
@pytest.mark.parametrize("padded", [True, False])
def test_generate_gives_the_same_tokens_with_and_without_the_lean_passes(options, padded, lean_lengths):
    model = _model()
    ids = torch.tensor([[0, 0, 7, 8, 9, 10], [3, 6, 7, 8, 9, 11]] if padded else [[3, 6, 7, 8, 9, 11]])
    mask = (ids != 0).long()
    with torch.inference_mode():
        lean = model.generate(ids, mask, max_new_tokens=12, **options)
        steps = [1] * (lean.shape[1] - 1)
        assert lean_lengths == [6, *steps]
        model.lean_inference = False
        reference = model.generate(ids, mask, max_new_tokens=12, **options)
    assert len(lean_lengths) == len(steps) + 1 and len(steps) > 0
    assert torch.equal(lean, reference)
    assert "forward" not in vars(model.language_model)  # transformers' own forward again


def test_the_model_forward_without_gradients_is_lean_and_equal(lean_lengths):
    model = _model()
    ids = torch.tensor([[3, 6, 7, 8, 9, 11]])
    with torch.inference_mode():
        lean = model(ids).logits
        model.lean_inference = False
        reference = model(ids).logits
    assert lean_lengths == [6]
    torch.testing.assert_close(lean, reference, rtol=1e-5, atol=1e-5)
    model.lean_inference = True
    assert model(ids, labels=ids).loss.requires_grad and lean_lengths == [6]  # training: transformers'


def test_everything_else_is_transformers_own(lean_lengths):
    model = _model()
    lm = model.language_model
    embeds, mask = _prompt(model, 2, 5, True)
    with lean_llama.lean_inference(lm, model.adapter):
        assert "forward" in vars(lm)
        with lean_llama.lean_inference(lm, model.adapter):  # nested (another generation on the same model)
            pass
        assert "forward" in vars(lm)
        cache = DynamicCache(config=lm.config)
        lm(inputs_embeds=embeds[:1], cache=cache, use_cache=True)  # with gradients
        loss = lm(input_ids=torch.tensor([[5]]), cache=cache, labels=torch.tensor([[5]])).loss
        assert loss is not None and loss.requires_grad
        with torch.no_grad():
            lm(inputs_embeds=embeds, attention_mask=mask[:, 1:])  # a mask that does not fit
            lm(inputs_embeds=embeds[:1], output_hidden_states=True)
            lm.config.attention_dropout = 0.1
            lm.train()
            lm(inputs_embeds=embeds[:1])  # attention dropout, in training mode
            lm.eval()
            assert lean_lengths == []
            lm(input_ids=torch.tensor([[5, 6]]), cache=cache)  # two tokens on a filled cache (a batch's own tokens)
            lm(input_ids=torch.tensor([[5]]), past_key_values=cache)  # a step, by the argument's old name
            lm(inputs_embeds=embeds[1:])  # an unpadded prompt
    assert lean_lengths == [2, 1, 5] and "forward" not in vars(lm)


def test_a_sharded_llama_is_left_to_transformers():
    """FSDP2's fully_shard swaps each layer's class for a subclass that gathers its shards around its forward."""
    model = _model()
    lm = model.language_model
    layer = lm.model.layers[1]
    layer.__class__ = type("FSDPLlamaDecoderLayer", (type(layer),), {})
    assert not lean_llama.supports_lean_inference(lm)


def test_a_llama_with_other_layers_is_left_to_transformers():
    model = _model()
    lm = model.language_model
    assert lean_llama.supports_lean_inference(lm)

    class LoraLike(nn.Linear):
        pass

    projection = lm.model.layers[0].self_attn.q_proj
    lm.model.layers[0].self_attn.q_proj = LoraLike(projection.in_features, projection.out_features, bias=False)
    assert not lean_llama.supports_lean_inference(lm)
    with lean_llama.lean_inference(lm, model.adapter):
        assert "forward" not in vars(lm)


def test_single_bf16_rows_through_mv_give_the_same_logits(monkeypatch):
    """On a CPU without bf16 units a single bf16 row meets large matrices through torch.mv (faster there); forced
    here on every matrix of a tiny model, the logits are F.linear's up to bf16 rounding."""
    monkeypatch.setattr(lean_llama, "MV_MIN_WEIGHTS", 0)
    monkeypatch.setattr(bf16_products, "cpu_without_bf16_units", lambda: True)
    monkeypatch.setattr(row_kernels, "available", lambda: False)  # where the row kernels do not build
    model = _model().to(torch.bfloat16)
    lm = model.language_model
    embeds, _ = _prompt(model, 1, 6, False)
    with torch.no_grad():
        assert lean_llama._few_rows(embeds[:, :1].bfloat16()) and not lean_llama._few_rows(embeds[:, :2].bfloat16())
    logits = {}
    with torch.inference_mode():
        for path in ("mv", "linear"):
            cache = DynamicCache(config=lm.config)
            lm(inputs_embeds=embeds.bfloat16(), cache=cache, use_cache=True)
            if path == "linear":
                monkeypatch.setattr(bf16_products, "cpu_without_bf16_units", lambda: False)
            logits[path] = lean_llama.lean_forward(lm, model.adapter, input_ids=torch.tensor([[5]]), cache=cache).logits
    torch.testing.assert_close(logits["mv"].float(), logits["linear"].float(), rtol=2e-2, atol=2e-2)


def _counting_kernel(monkeypatch) -> list[torch.dtype]:
    """The dtype of every weight that goes through row_kernels.linear_rows from now on."""
    calls: list[torch.dtype] = []
    kernel = row_kernels.linear_rows
    monkeypatch.setattr(row_kernels, "linear_rows", lambda x, w, b: calls.append(w.dtype) or kernel(x, w, b))
    return calls


def test_single_fp32_rows_through_the_kernel_give_f_linear_logits_and_tokens(monkeypatch):
    """One fp32 row goes through the fp32 kernel (models/row_kernels.py) where it builds: the decoding step's logits
    are F.linear's up to the order of summation, and greedy decoding picks the same tokens. (The prompt, nine rows,
    is more than FEW_ROWS: F.linear's.)"""
    if not row_kernels.available():
        pytest.skip("the AVX2 kernels do not build here")
    model = _model()
    lm = model.language_model
    embeds, mask = _prompt(model, 1, lean_llama.FEW_ROWS + 1, False)
    with torch.no_grad():
        assert lean_llama._few_rows(embeds[:, : lean_llama.FEW_ROWS]) and not lean_llama._few_rows(embeds)
    assert not lean_llama._few_rows(embeds[:, :1])  # under autograd: the kernels have no backward
    calls = _counting_kernel(monkeypatch)
    outputs = {}
    with torch.inference_mode(), lean_llama.lean_inference(lm, model.adapter):
        for path in ("kernel", "linear"):
            if path == "linear":
                monkeypatch.setattr(row_kernels, "available", lambda: False)
            cache = DynamicCache(config=lm.config)
            lm(inputs_embeds=embeds, cache=cache, use_cache=True)
            step = lean_llama.lean_forward(lm, model.adapter, input_ids=torch.tensor([[5]]), cache=cache)
            tokens = decode(lm, embeds, mask, max_new_tokens=12, processors=LogitsProcessorList())
            outputs[path] = step.logits, tokens
    per_step = 7 * lm.config.num_hidden_layers + 1  # q, k, v, o, gate, up, down in every layer, and the head
    assert calls == [torch.float32] * per_step * 12  # the step above, then 11 steps of the 12-token decode
    torch.testing.assert_close(outputs["kernel"][0], outputs["linear"][0], rtol=1e-5, atol=1e-5)
    assert torch.equal(outputs["kernel"][1], outputs["linear"][1])


def test_single_bf16_rows_of_small_matrices_go_through_the_kernel_too(monkeypatch):
    """The million-weight threshold is torch.mv's: with the kernels every matrix of a decoding step takes them."""
    if not row_kernels.available():
        pytest.skip("the AVX2 kernels do not build here")
    monkeypatch.setattr(bf16_products, "cpu_without_bf16_units", lambda: True)
    model = _model().to(torch.bfloat16)
    lm = model.language_model
    assert max(p.numel() for p in lm.parameters()) < lean_llama.MV_MIN_WEIGHTS
    embeds, _ = _prompt(model, 1, 6, False)
    calls = _counting_kernel(monkeypatch)
    with torch.inference_mode():
        cache = DynamicCache(config=lm.config)
        lm(inputs_embeds=embeds.bfloat16(), cache=cache, use_cache=True)
        lean_llama.lean_forward(lm, model.adapter, input_ids=torch.tensor([[5]]), cache=cache)
    assert calls == [torch.bfloat16] * (7 * lm.config.num_hidden_layers + 1)


def test_with_bf16_units_one_or_two_bf16_rows_take_the_kernel_and_more_take_f_linear(monkeypatch):
    """With AVX512-BF16 or AMX, F.linear reads one bf16 row's weights 2-5x slower than the kernel and wins from about
    four rows: up to FEW_BF16_ROWS rows take the kernel, the logits F.linear's up to the order of summation."""
    if not row_kernels.available():
        pytest.skip("the AVX2 kernels do not build here")
    monkeypatch.setattr(bf16_products, "cpu_without_bf16_units", lambda: False)
    model = _model().to(torch.bfloat16)
    lm = model.language_model
    embeds, _ = _prompt(model, 1, 6, False)
    embeds = embeds.bfloat16()
    with torch.no_grad():
        takes = [lean_llama._few_rows(embeds[:, :rows]) for rows in range(1, 5)]
    assert takes == [rows <= lean_llama.FEW_BF16_ROWS for rows in range(1, 5)] and lean_llama.FEW_BF16_ROWS >= 1
    calls = _counting_kernel(monkeypatch)
    logits = {}
    with torch.inference_mode():
        for path in ("kernel", "linear"):
            if path == "linear":
                monkeypatch.setattr(lean_llama, "FEW_BF16_ROWS", 0)
            cache = DynamicCache(config=lm.config)
            lm(inputs_embeds=embeds, cache=cache, use_cache=True)
            logits[path] = lean_llama.lean_forward(lm, model.adapter, input_ids=torch.tensor([[5]]), cache=cache).logits
    assert calls == [torch.bfloat16] * (7 * lm.config.num_hidden_layers + 1)  # the kernel's step alone
    torch.testing.assert_close(logits["kernel"].float(), logits["linear"].float(), rtol=2e-2, atol=2e-2)


def test_the_lean_cache_appends_in_place_and_follows_what_transformers_does_to_it():
    """`_append` keeps each layer's keys and values as views of buffers with room (a step copies only its own
    token) and agrees with DynamicCache.update through growth, a crop, a reorder and a reset."""
    generator = torch.Generator().manual_seed(0)
    lean, reference = DynamicCache(), DynamicCache()

    def both(length: int, batch: int = 2) -> None:
        k, v = torch.randn(2, batch, 3, length, 4, generator=generator)
        got = lean_llama._append(lean, 0, k, v)
        want = reference.update(k, v, 0)
        for g, w in zip(got, want, strict=True):
            assert torch.equal(g, w)
        assert torch.equal(lean.layers[0].keys, reference.layers[0].keys)
        assert lean.get_seq_length() == reference.get_seq_length()

    both(5)  # a prompt (the layer made by DynamicCache.update: this cache was built without a config)
    both(1)  # buffers with room for 128 tokens: 6 + 64 rounded up to a power of two
    assert lean.layers[0].lean_buffers[0].shape[-2] == 128
    pointer = lean.layers[0].keys.data_ptr()
    for _ in range(122):
        both(1)
    assert lean.layers[0].keys.data_ptr() == pointer  # 122 steps, no copy of the past
    both(1)  # past the room: new buffers, twice as large
    assert lean.layers[0].keys.data_ptr() != pointer
    assert lean.layers[0].lean_buffers[0].shape[-2] == 512  # 2 x 129, rounded up
    lean.crop(-3), reference.crop(-3)  # assisted decoding's rollback
    both(1)
    indices = torch.tensor([1, 0])
    lean.batch_select_indices(indices), reference.batch_select_indices(indices)  # a reorder: new tensors
    both(1)
    lean.batch_repeat_interleave(2), reference.batch_repeat_interleave(2)
    both(1, batch=4)
    lean.reset(), reference.reset()
    both(4, batch=4)
