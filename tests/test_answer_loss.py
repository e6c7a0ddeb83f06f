"""The training loss with the LM head only where a label follows (`answer_loss_only`) equals the summed
cross-entropy of the full logits, in value and in every trained parameter's gradient."""

from __future__ import annotations

import pytest
import torch

from embodiedgpt.models.embodiedgpt import SHARED_PREFIX_MIN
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


@pytest.mark.parametrize(("stage", "extra"), [(1, []), (1, ["language_model"]), (3, ["language_model"])])
def test_the_answer_loss_equals_the_full_logits_loss_and_its_gradients(model, open_gates, stage, extra):
    """Frozen LLM (stage 1 as the paper trains it) and trained (as the demo trains it); the system prompt shared."""
    open_gates(model)
    batch = _batch(model)
    assert batch["attention_mask"].min() == 0  # right padding in the batch
    assert model._shared_prefix(batch["input_ids"], batch["attention_mask"], batch["labels"]) >= SHARED_PREFIX_MIN
    trained = apply_stage(model, stage, extra)
    parameters = [p for p in model.parameters() if p.requires_grad]
    expected = _full_logits_loss(model, batch)
    expected_grads = torch.autograd.grad(expected, parameters, allow_unused=True)  # e.g. the video patches
    loss = model(**batch, answer_loss_only=True).loss
    grads = torch.autograd.grad(loss, parameters, allow_unused=True)
    assert any(name.startswith("language_model.lm_head") for name in trained) == bool(extra)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-5)
    assert [g is None for g in grads] == [g is None for g in expected_grads]
    assert sum(g is not None for g in grads) > 10
    for got, want in zip(grads, expected_grads, strict=True):
        if want is not None:
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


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


def test_the_answer_loss_needs_labels(model):
    batch = {k: v for k, v in _batch(model).items() if k != "labels"}
    with pytest.raises(ValueError, match="answer_loss_only needs labels"):
        model(**batch, answer_loss_only=True)
