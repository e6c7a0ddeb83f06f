"""Each stage overfits a handful of synthetic examples and its saved model then generates the memorised answer.

The stages run chained as in the paper (0 -> 1 -> 2 -> 3, each from the previous one's `final/`): see
training_world.py for why a frozen random LLM cannot be taught anything and how the world is set up.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.processor import Message
from embodiedgpt.processing.prompts import CAPTION_PROMPTS, COT_PROMPTS
from embodiedgpt.training.config import TrainConfig
from embodiedgpt.training.stages import STAGE_MODULES, trains_in_stage
from embodiedgpt.training.trainer import Trainer
from training_world import CAPTIONS, PLANS, QUESTION, TAGS, scene, write_world

SETTINGS = {  # stage: (steps, lr, batch): stage 0 takes the full batch of its 30 texts
    0: (250, 1e-2, 30),
    1: (300, 1e-2, 4),  # at 150 or 200 steps it overfit or stalled at 0.2-0.3 by float rounding alone (CPUs, seeds)
    2: (250, 1e-2, 4),
    3: (80, 1e-2, 2),
}


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    root = tmp_path_factory.mktemp("stages")
    specs = write_world(root / "world")
    results, init = {}, None
    for stage, (steps, lr, batch) in SETTINGS.items():
        config = TrainConfig(
            stage=stage,
            out=str(root / f"stage{stage}"),
            data=[specs[str(stage)]],
            init=init,
            model={"former.num_query_tokens": 1} if init is None else {},
            steps=steps,
            lr=lr,
            batch_size=batch,
            micro_batch_size=batch,
            weight_decay=0.0,
            val_fraction=0.0,
            augment=False,
            log_every=1,
            save_every=1000,
            tensorboard=False,
        )
        results[stage] = Trainer(config, progress=False).run()
        init = str(results[stage].final)
    return results


def _generate(model: EmbodiedGPTForConditionalGeneration, conversation: list[Message], **visual) -> str:
    assert model.processor is not None
    inputs = model.processor([conversation], **visual)
    ids = model.generate(
        inputs["input_ids"],
        inputs["attention_mask"],
        inputs.get("pixel_values"),
        inputs.get("former_input_ids"),
        inputs.get("former_attention_mask"),
        max_new_tokens=48,
    )
    return model.processor.decode(ids[0])


def _losses(result) -> list[float]:
    return [row["loss"] for row in result.history["train"]]


@pytest.mark.slow
@pytest.mark.parametrize("stage", sorted(SETTINGS))
def test_stage_overfits_and_trains_only_its_parameters(chain, stage):
    result = chain[stage]
    losses = _losses(result)
    assert losses[-1] < losses[0] / 10, f"stage {stage} loss went {losses[0]:.3f} -> {losses[-1]:.3f}"
    assert result.trained and all(trains_in_stage(name, stage) for name in result.trained)
    model = EmbodiedGPTForConditionalGeneration.from_pretrained(result.final)
    previous = chain[stage - 1].final if stage else None
    if previous is not None:  # everything outside the stage's modules is exactly the previous stage's
        before = EmbodiedGPTForConditionalGeneration.from_pretrained(previous).state_dict()
        frozen = [name for name in model.state_dict() if not trains_in_stage(name, stage)]
        assert frozen and all(torch.equal(model.state_dict()[name], before[name]) for name in frozen)
    present = {p for p in STAGE_MODULES[stage] if any(n.startswith(p + ".") for n in model.state_dict())}
    assert present == set(STAGE_MODULES[stage]) - {"level_tokens"}  # this model has no multi-level CLS prompts
    assert {next(p for p in STAGE_MODULES[stage] if n.startswith(p)) for n in result.trained} == present


@pytest.mark.slow
def test_stage0_generates_the_memorised_text(chain):
    model = EmbodiedGPTForConditionalGeneration.from_pretrained(chain[0].final)
    for i, tag in enumerate(TAGS):
        assert _generate(model, [Message("human", f"{tag}\n{CAPTION_PROMPTS[2]}")]) == CAPTIONS[i]


@pytest.mark.slow
def test_stage1_generates_the_caption_of_each_image(chain):
    model = EmbodiedGPTForConditionalGeneration.from_pretrained(chain[1].final)
    for i in range(len(TAGS)):
        assert _generate(model, [Message("human", CAPTION_PROMPTS[i])], images=scene(i)) == CAPTIONS[i]


@pytest.mark.slow
def test_stage2_answers_the_new_question(chain):
    """Trained on two-turn chats (both answers labelled); the tiny model is asked the first turn's question."""
    model = EmbodiedGPTForConditionalGeneration.from_pretrained(chain[2].final)
    for i in range(len(TAGS)):
        assert _generate(model, [Message("human", QUESTION)], images=scene(i)) == CAPTIONS[i]


@pytest.mark.slow
def test_stage3_plans_from_the_clip(chain):
    model = EmbodiedGPTForConditionalGeneration.from_pretrained(chain[3].final)
    for i, plan in enumerate(PLANS):
        clip = np.stack([scene(i, shift=t) for t in range(8)])
        assert _generate(model, [Message("human", COT_PROMPTS[i])], videos=[clip]) == plan
