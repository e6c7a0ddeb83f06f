"""The training loss with the LM head only where a label follows (`answer_loss_only`) equals the summed
cross-entropy of the full logits, in value and in every trained parameter's gradient."""

from __future__ import annotations

import pytest
import torch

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
    labels[:, : ids.shape[1] // 2] = -100  # the prompts' first half carries no label
    labels[1, -3] = -100  # nor a position inside the answer
    return {**batch, "labels": labels}


def _full_logits_loss(model, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    inputs = {k: v for k, v in batch.items() if k != "labels"}
    logits = model(**inputs).logits
    return torch.nn.functional.cross_entropy(
        logits[:, :-1].flatten(0, 1).float(), batch["labels"][:, 1:].flatten(), ignore_index=-100, reduction="sum"
    )


@pytest.mark.parametrize("stage", [1, 3])
def test_the_answer_loss_equals_the_full_logits_loss_and_its_gradients(model, open_gates, stage):
    open_gates(model)
    batch = _batch(model)
    assert batch["attention_mask"].min() == 0  # right padding in the batch
    trained = apply_stage(model, stage, ["language_model"])
    parameters = [p for p in model.parameters() if p.requires_grad]
    expected = _full_logits_loss(model, batch)
    expected_grads = torch.autograd.grad(expected, parameters, allow_unused=True)  # e.g. the video patches
    loss = model(**batch, answer_loss_only=True).loss
    grads = torch.autograd.grad(loss, parameters, allow_unused=True)
    assert any(name.startswith("language_model.lm_head") for name in trained)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-5)
    assert [g is None for g in grads] == [g is None for g in expected_grads]
    assert sum(g is not None for g in grads) > 10
    for got, want in zip(grads, expected_grads, strict=True):
        if want is not None:
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)


def test_the_answer_loss_needs_labels(model):
    batch = {k: v for k, v in _batch(model).items() if k != "labels"}
    with pytest.raises(ValueError, match="answer_loss_only needs labels"):
        model(**batch, answer_loss_only=True)
