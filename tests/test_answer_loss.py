"""The training loss (`answer_loss_only`: the lean training pass, models/lean_training.py) equals the summed
cross-entropy of transformers' full logits, in value and in every trained parameter's gradient."""

from __future__ import annotations

import pytest
import torch

from embodiedgpt.models import embodiedgpt as embodiedgpt_module
from embodiedgpt.models import lean_training
from embodiedgpt.models.attention import attention
from embodiedgpt.models.embodiedgpt import SHARED_PREFIX_MIN
from embodiedgpt.models.lean_llama import causal_mask, decoder_layer
from embodiedgpt.models.lean_training import summed_answer_loss, supports_lean_training
from embodiedgpt.processing.processor import Message
from embodiedgpt.training.stages import apply_stage


def _batch(model) -> dict[str, torch.Tensor]:
    processor = model.processor
    size = processor.image_size
    conversations = [
        [Message("human", "<image>\nWhat is in the image?"), Message("assistant", "a robot arm opens the drawer")],
        [Message("human", "<image>\nHi"), Message("assistant", "the gripper")],
    ]
    pixels = torch.rand(2, 3, size, size, generator=torch.Generator().manual_seed(0))
    batch = processor(conversations, pixel_values=pixels, add_generation_prompt=False)
    ids, mask = batch["input_ids"], batch["attention_mask"]
    placeholders = ids == model.config.image_token_id  # never labelled (the model masks them itself)
    labels = ids.masked_fill((mask == 0) | placeholders, -100)
    first_visual = int(placeholders[0].nonzero()[0])
    labels[:, : first_visual + 4] = -100  # the system prompt, the visual prompts and more carry no label
    labels[1, -3] = -100  # nor a position inside the answer
    return {**batch, "labels": labels}


def _full_logits_loss(model, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    inputs = {k: v for k, v in batch.items() if k != "labels"}
    logits = model(**inputs).logits
    return torch.nn.functional.cross_entropy(
        logits[:, :-1].flatten(0, 1).float(), batch["labels"][:, 1:].flatten(), ignore_index=-100, reduction="sum"
    )


def _loss_and_grads(loss: torch.Tensor, parameters: list) -> tuple[torch.Tensor, tuple]:
    return loss, torch.autograd.grad(loss, parameters, allow_unused=True)


def _assert_same(got: tuple, want: tuple) -> None:
    torch.testing.assert_close(got[0], want[0], rtol=1e-5, atol=1e-5)
    for grad, expected in zip(got[1], want[1], strict=True):
        assert (grad is None) == (expected is None)
        if expected is not None:
            torch.testing.assert_close(grad, expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(("stage", "extra"), [(1, []), (1, ["language_model"]), (3, ["language_model"])])
def test_the_answer_loss_equals_the_full_logits_loss_and_its_gradients(model, open_gates, stage, extra):
    """Frozen LLM (stage 1 as the paper trains it) and trained (as the demo trains it); the system prompt shared."""
    open_gates(model)
    batch = _batch(model)
    assert batch["attention_mask"].min() == 0  # right padding in the batch
    assert model._shared_prefix(batch["input_ids"], batch["attention_mask"], batch["labels"]) >= SHARED_PREFIX_MIN
    trained = apply_stage(model, stage, extra)
    assert supports_lean_training(model.language_model)
    parameters = [p for p in model.parameters() if p.requires_grad]
    expected = _loss_and_grads(_full_logits_loss(model, batch), parameters)  # some unused: e.g. the video patches
    got = _loss_and_grads(model(**batch, answer_loss_only=True).loss, parameters)
    assert any(name.startswith("language_model.lm_head") for name in trained) == bool(extra)
    _assert_same(got, expected)
    assert sum(g is not None for g in got[1]) > 10


def test_only_what_every_row_shares_before_its_visual_prompt_and_labels_runs_once(model):
    batch = _batch(model)
    ids, mask, labels = batch["input_ids"], batch["attention_mask"], batch["labels"]
    first_visual = int((ids[0] == model.config.image_token_id).nonzero()[0])
    assert model._shared_prefix(ids, mask, labels) == first_visual  # the system prompt and "### Human: "
    early = labels.clone()
    early[1, 12] = ids[1, 12]  # a labelled token inside the system prompt: its prediction is the row's own
    assert model._shared_prefix(ids, mask, early) == 11
    other = ids.clone()
    other[1, 3] = other[0, 3] + 1  # another system prompt
    assert model._shared_prefix(other, mask, labels) == 0  # 3 tokens are not worth a pass
    assert model._shared_prefix(ids[:1], mask[:1], labels[:1]) == 0  # one row
    for name in ("input_ids", "attention_mask", "labels"):
        assert torch.equal(batch[name], _batch(model)[name])  # nothing changed in place


@pytest.mark.parametrize(("extra", "recorded"), [([], False), (["language_model"], True)])
def test_a_frozen_llms_system_prompt_has_no_backward_pass(model, monkeypatch, extra, recorded):
    """Its embeddings carry no visual prompt: with the LLM frozen, the shared pass is constants (no autograd
    record, no backward), while a trained LLM's weights need it recorded (their gradients are tested above)."""
    batch = _batch(model)
    apply_stage(model, 1, extra)
    records = []

    def recording(layer, index, adapter, hidden, *args, **kwargs):
        out = decoder_layer(layer, index, adapter, hidden, *args, **kwargs)
        if hidden.shape[0] == 1:  # the shared pass runs one row
            records.append(out.requires_grad)
        return out

    monkeypatch.setattr(lean_training, "decoder_layer", recording)
    model(**batch, answer_loss_only=True).loss.backward()
    assert records == [recorded] * model.config.language.num_hidden_layers


def test_the_answer_loss_needs_labels(model):
    batch = {k: v for k, v in _batch(model).items() if k != "labels"}
    with pytest.raises(ValueError, match="answer_loss_only needs labels"):
        model(**batch, answer_loss_only=True)


def _refuse(*args, **kwargs):
    raise AssertionError("this path must not run")


def test_zero_gates_that_nothing_trains_are_left_out_and_change_nothing(model, monkeypatch):
    """Stage 1 trains neither gates nor prompts, and tanh(0) = 0: the prompt attention adds exactly nothing."""
    batch = _batch(model)
    apply_stage(model, 1)
    assert model.adapter.adds_nothing() and supports_lean_training(model.language_model)
    parameters = [p for p in model.parameters() if p.requires_grad]
    expected = _loss_and_grads(_full_logits_loss(model, batch), parameters)  # transformers' hooks run it
    monkeypatch.setattr(model.adapter, "prompt_attention", _refuse)
    _assert_same(_loss_and_grads(model(**batch, answer_loss_only=True).loss, parameters), expected)


def test_zero_gates_that_train_keep_the_prompt_attention_and_get_its_gradient(model):
    batch = _batch(model)
    apply_stage(model, 2)  # the adapter trains: a zero gate's gradient needs the prompt attention
    assert not model.adapter.adds_nothing()
    with torch.no_grad():
        assert model.adapter.adds_nothing()  # no gradient is taken there: zero gates add nothing
    parameters = [p for p in model.parameters() if p.requires_grad]
    expected = _loss_and_grads(_full_logits_loss(model, batch), parameters)
    got = _loss_and_grads(model(**batch, answer_loss_only=True).loss, parameters)
    _assert_same(got, expected)
    gates = [g for p, g in zip(parameters, got[1], strict=True) if p is model.adapter.gates]
    assert gates[0].abs().sum() > 0


def test_the_last_layer_at_some_positions_gives_the_whole_layers_rows_there(model, open_gates):
    open_gates(model)
    llm = model.language_model
    layer, index = llm.model.layers[-1], len(llm.model.layers) - 1
    hidden = torch.randn(2, 9, llm.config.hidden_size, generator=torch.Generator().manual_seed(0))
    valid = torch.ones(2, 9, dtype=torch.bool)
    valid[1, 7:] = False  # right padding
    cos, sin = (t.unsqueeze(1) for t in llm.model.rotary_emb(hidden, torch.arange(9)[None]))
    at = torch.tensor([[2, 5, 8], [0, 3, 6]])
    masks = {9: causal_mask(torch.arange(9).expand(2, -1), valid), 3: causal_mask(at, valid)}

    def attend(index, q, k, v, scale):
        return attention(q, k, v, scale=scale, mask=masks[q.shape[2]])

    with torch.no_grad():
        whole = decoder_layer(layer, index, model.adapter, hidden, (cos, sin), attend, False)
        some = decoder_layer(layer, index, model.adapter, hidden, (cos, sin), attend, False, at=at)
    torch.testing.assert_close(some, torch.stack([whole[row, at[row]] for row in range(2)]), rtol=1e-5, atol=1e-6)


def test_lean_training_off_is_transformers_full_logits(model, open_gates, monkeypatch):
    open_gates(model)
    batch = _batch(model)
    model.lean_training = False
    monkeypatch.setattr(embodiedgpt_module, "summed_answer_loss", _refuse)
    torch.testing.assert_close(model(**batch, answer_loss_only=True).loss, _full_logits_loss(model, batch))


def test_attention_dropout_in_training_takes_transformers_pass(model, monkeypatch):
    batch = _batch(model)
    model.language_model.config.attention_dropout = 0.5
    model.train()
    assert not supports_lean_training(model.language_model)  # the lean pass has no dropout
    monkeypatch.setattr(embodiedgpt_module, "summed_answer_loss", _refuse)
    assert torch.isfinite(model(**batch, answer_loss_only=True).loss)
    model.eval()
    assert supports_lean_training(model.language_model)


def test_a_label_inside_the_shared_tokens_is_refused(model):
    batch = _batch(model)
    embeds = model.language_model.get_input_embeddings()(batch["input_ids"])
    labels = batch["labels"].clone()
    labels[:, 5] = batch["input_ids"][:, 5]
    with pytest.raises(ValueError, match="predicted inside the 10 shared tokens"):
        summed_answer_loss(model.language_model, None, embeds, batch["attention_mask"], labels, 10)


def test_a_left_padded_batch_gives_the_full_logits_loss(model, open_gates):
    """No shared prefix then (row 1 starts with padding); each padded query sees itself, as transformers."""
    open_gates(model)
    batch = _batch(model)
    lengths = batch["attention_mask"].sum(1)
    for name in ("input_ids", "attention_mask", "labels"):
        fill = {"input_ids": 0, "attention_mask": 0, "labels": -100}[name]
        rows = [
            torch.cat([row.new_full((len(row) - n,), fill), row[:n]])
            for row, n in zip(batch[name], lengths, strict=True)
        ]
        batch[name] = torch.stack(rows)
    assert batch["attention_mask"][:, 0].min() == 0
    apply_stage(model, 1)
    parameters = [p for p in model.parameters() if p.requires_grad]
    expected = _loss_and_grads(_full_logits_loss(model, batch), parameters)
    _assert_same(_loss_and_grads(model(**batch, answer_loss_only=True).loss, parameters), expected)
