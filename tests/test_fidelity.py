"""Paper fidelity (issue 17): the closed loop never switches off silently, training and rollouts plan alike,
frozen modules stay in eval mode while others train, and stage 3 never inflates over a trained Conv3D."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch

from embodiedgpt.control.bc import SharedParts, demonstration_features
from embodiedgpt.control.features import FeatureExtractor
from embodiedgpt.control.policy import EmbodiedGPTPolicy, EmbodiedGPTPolicyConfig
from embodiedgpt.data.examples import conversation_for
from embodiedgpt.data.records import Record
from embodiedgpt.keys import OBS_STATE, TASK, image_key
from embodiedgpt.models.policy_networks import GlobalEncoder, NetworkConfig
from embodiedgpt.processing.processor import Message
from embodiedgpt.processing.prompts import COT_PROMPTS, plan_question
from embodiedgpt.training.config import TrainConfig
from embodiedgpt.training.stages import apply_stage, train_mode
from embodiedgpt.training.trainer import Trainer
from training_world import write_world

TINY = NetworkConfig(resnet_layout="tiny", resnet_image_size=32)


def test_a_former_that_reads_no_text_refuses_every_text_variant(make_model):
    blind = make_model(former={"text_input": False})
    for name in ("embodiedgpt", "no-cot", "blip2"):
        with pytest.raises(ValueError, match=f"variant {name} feeds the .* former reads no text"):
            FeatureExtractor(name, GlobalEncoder(TINY), blind)
    assert FeatureExtractor("no-closed-loop", GlobalEncoder(TINY), blind).variant.text is None
    with pytest.raises(ValueError, match="former reads no text"):
        EmbodiedGPTPolicy(EmbodiedGPTPolicyConfig(networks=TINY), blind)


def test_a_converted_release_model_refuses_a_text_variant_in_the_benchmark(tmp_path, capsys):
    from checkpoint_sources import release
    from embodiedgpt.cli import main

    release(tmp_path / "release")
    assert main(["convert", "release", str(tmp_path / "release"), str(tmp_path / "converted")]) == 0
    capsys.readouterr()
    command = ["control", "benchmark", "--suite", "metaworld", "--protocol", "quick", "--model"]
    code = main([*command, str(tmp_path / "converted"), "--variants", "embodiedgpt", "--out", str(tmp_path / "b")])
    assert code == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "variant embodiedgpt feeds the plan to the Embodied-former" in error
    assert not (tmp_path / "b" / "demos").exists()  # refused before recording anything


@dataclass
class _Episode:
    images: dict[str, np.ndarray]
    task: str
    state: np.ndarray
    action: np.ndarray


class _Dataset:
    """One recorded demonstration in memory (EpisodeDataset's `episode` and `first_frame` interface)."""

    def __init__(self, frames: np.ndarray) -> None:
        self.frames = frames

    def first_frame(self, index: int, camera: str) -> tuple[np.ndarray, str]:
        return self.frames[0], "open the drawer"

    def episode(self, index: int, cameras: list[str]) -> _Episode:
        steps = len(self.frames)
        return _Episode({"left": self.frames}, "open the drawer", np.zeros((steps, 4), np.float32),
                        np.zeros((steps, 4), np.float32))  # fmt: skip


def test_a_demonstration_replayed_as_a_rollout_gets_the_same_plan_and_features(model, tmp_path):
    frames = np.random.default_rng(0).integers(0, 255, (12, 40, 40, 3), dtype=np.uint8)
    config = EmbodiedGPTPolicyConfig(state_dim=4, action_dim=4, networks=TINY, plan_tokens=12)
    policy = EmbodiedGPTPolicy(config, model)
    demos = demonstration_features(_Dataset(frames), [0], "left", policy.extractor, tmp_path, progress=False)
    rollout = {image_key("left"): frames[0], OBS_STATE: np.zeros(4, np.float32), TASK: "open the drawer"}
    policy.select_action(rollout)
    assert policy.texts == demos.texts  # the same plan text ...
    observed = policy.extractor.observe(frames[:1], policy.texts)
    torch.testing.assert_close(policy.extractor.features(observed), demos.features[:1])  # ... and features
    with pytest.raises(ValueError, match="a plan is made from one observation"):
        policy.extractor.plan(frames[:8], "open the drawer")


def test_variants_sharing_encoder_outputs_get_exactly_their_own_features(model, tmp_path, monkeypatch):
    frames = np.random.default_rng(1).integers(0, 255, (40, 40, 40, 3), dtype=np.uint8)  # two chunks of frames
    shared = SharedParts(tmp_path / "tokens", tmp_path / "global")
    alone = {}
    for name in ("embodiedgpt", "no-closed-loop", "r3m"):
        extractor = FeatureExtractor(name, GlobalEncoder(TINY), model if name != "r3m" else None, plan_tokens=6)
        alone[name] = demonstration_features(_Dataset(frames), [0], "left", extractor, tmp_path / name, progress=False)
    first = FeatureExtractor("embodiedgpt", GlobalEncoder(TINY), model, plan_tokens=6)
    computed = demonstration_features(
        _Dataset(frames), [0], "left", first, tmp_path / "a", shared=shared, progress=False
    )
    assert torch.equal(computed.features, alone["embodiedgpt"].features)
    for name in ("no-closed-loop", "r3m"):  # these read the stored tokens and z_global: no encoder runs
        reader = FeatureExtractor(name, GlobalEncoder(TINY), model if name != "r3m" else None)
        monkeypatch.setattr(reader, "visual_tokens", lambda images: pytest.fail("the ViT ran again"))
        monkeypatch.setattr(reader, "global_features", lambda images: pytest.fail("the ResNet ran again"))
        read = demonstration_features(_Dataset(frames), [0], "left", reader, tmp_path / f"b-{name}", shared=shared,
                                      progress=False)  # fmt: skip
        assert torch.equal(read.features, alone[name].features)
    assert not torch.equal(alone["embodiedgpt"].features, alone["no-closed-loop"].features)  # the plan matters


def test_frozen_modules_stay_in_eval_mode_while_the_stage_trains(make_model):
    model = make_model(former={"dropout": 0.5})
    apply_stage(model, 2)
    train_mode(model)
    assert model.language_projection.training and model.adapter.training
    assert not model.former.training and not any(m.training for m in model.former.modules())
    assert not model.vision.training and not model.language_model.training
    tokens = torch.randn(2, 5, model.config.vision.hidden_size)
    torch.testing.assert_close(model.former(tokens, None, None), model.former(tokens, None, None))  # no dropout
    apply_stage(model, 1)
    train_mode(model)
    assert model.former.training  # a trained former keeps its dropout


def test_stage_three_questions_plans_with_listing_1_and_with_section_3_4s_question():
    record = Record([Message("assistant", "Task: open the drawer\nPlan: ...")], None, "x", {"kind": "egocot",
                    "caption": "C opens the drawer"})  # fmt: skip
    questions = [conversation_for(record, i)[0].content for i in range(4)]
    assert (
        questions[1]
        == questions[3]
        == plan_question("C opens the drawer")
        == "How to do the task that c opens the drawer?"
    )
    assert questions[0] in COT_PROMPTS and questions[2] in COT_PROMPTS


@pytest.mark.slow
def test_stage_three_inflates_only_from_2d_weights_never_over_a_trained_conv3d(tmp_path):
    specs = write_world(tmp_path / "world")
    common = {"data": [specs["3"]], "steps": 2, "batch_size": 2, "micro_batch_size": 2, "val_fraction": 0.0,
              "tensorboard": False, "augment": False, "save_every": 1000}  # fmt: skip
    first = Trainer(TrainConfig(stage=3, out=str(tmp_path / "a"), lr=1e-2, **common), progress=False).run()
    from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration

    trained = EmbodiedGPTForConditionalGeneration.from_pretrained(first.final)
    assert trained.config.vision.video_patch_trained  # stage 3 trained the Conv3D: the saved config says so
    weight = trained.vision.video_patch_embedding.proj.weight.detach().clone()
    trained.vision.video_patch_embedding.inflate_from(trained.vision.vit.embeddings)
    assert not torch.equal(trained.vision.video_patch_embedding.proj.weight, weight)  # inflating would overwrite it
    again = TrainConfig(stage=3, out=str(tmp_path / "b"), init=str(first.final), lr=1e-12, **common)
    second = EmbodiedGPTForConditionalGeneration.from_pretrained(Trainer(again, progress=False).run().final)
    torch.testing.assert_close(second.vision.video_patch_embedding.proj.weight, weight, atol=1e-8, rtol=0)
    fresh = replace(again, out=str(tmp_path / "c"), init=None, preset="tiny")
    images_only = Trainer(
        replace(fresh, stage=1, data=[specs["1"]]), progress=False
    ).run()  # no clip: the Conv3D gets no gradient
    assert not EmbodiedGPTForConditionalGeneration.from_pretrained(images_only.final).config.vision.video_patch_trained


def test_the_paper_protocol_is_appendix_as():
    from embodiedgpt.control.benchmark import protocol

    paper = protocol("paper", "metaworld")
    assert (paper.episodes, paper.terminate_on_success, paper.proprioception) == (100, False, False)
    assert paper.demo_steps_after_success is None and paper.horizon is None  # the suite's: Meta-World 500


@pytest.mark.slow
def test_a_demonstration_recorded_to_the_horizon_has_every_step(tmp_path):
    pytest.importorskip("metaworld")
    from embodiedgpt.control.record import RecordConfig, record
    from embodiedgpt.data.lerobot import EpisodeDataset

    config = RecordConfig("metaworld", "button-press-topdown-v3", 1, ("left",), 16, steps_after_success=None)
    record(config, tmp_path / "d", progress=False)
    episode = EpisodeDataset(tmp_path / "d").episode(0)
    assert len(episode) == 500 and episode.metadata["success"]  # appendix A: 500 state-action pairs


def test_egocot_captions_give_the_captions_only_models_video_caption_records(tmp_path):
    import json

    from embodiedgpt.data.examples import conversation_for as question_for
    from embodiedgpt.data.sources import DataSource
    from embodiedgpt.processing.prompts import VIDEO_CAPTION_PROMPTS

    (tmp_path / "clips").mkdir()
    rows = [{"image": "a.npy", "caption": "C opens the drawer", "plan_text": "Task: open the drawer\nPlan: pull."},
            {"image": "b.npy", "qa": [{"question": "is it open?", "answer": "yes"}]}]  # fmt: skip
    (tmp_path / "records-00000.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    records = DataSource.parse(f"egocot-captions:{tmp_path}").records()
    assert [r.conversation[-1].content for r in records] == ["C opens the drawer"]  # the plan is left out
    assert records[0].video == tmp_path / "clips" / "a.npy"
    assert question_for(records[0], 0)[0].content in VIDEO_CAPTION_PROMPTS
    release = tmp_path / "egocot.json"
    release.write_text(json.dumps([{"image": "a.npy", "caption": "C pulls it", "planing": "Plan: pull."}]))
    with pytest.raises(ValueError, match="needs root=CLIP_FOLDER"):
        DataSource.parse(f"egocot-captions:{release}").records()
    assert DataSource.parse(f"egocot-captions:{release},root={tmp_path}").records()[0].conversation[-1].content == (
        "C pulls it"
    )


def test_every_shipped_training_config_resolves():
    from pathlib import Path

    from embodiedgpt.training.config import TrainConfig, resolve

    files = sorted((Path(__file__).parents[1] / "configs" / "train").glob("*.toml"))
    assert len(files) >= 5
    for path in files:
        config = resolve(TrainConfig.load(path), {})
        assert config.stage in (0, 1, 2, 3) and config.sources, path
