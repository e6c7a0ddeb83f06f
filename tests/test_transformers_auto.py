"""transformers' Auto classes open a model folder after `import embodiedgpt`; loading builds on the meta device
(no random initialisation) and casts to the dtype asked for."""

from __future__ import annotations

import json
from multiprocessing import get_context

import numpy as np
import pytest
import torch
from torch import nn
from transformers import AutoConfig, AutoModel, AutoModelForImageTextToText, AutoProcessor

import embodiedgpt  # noqa: F401 (registers the classes)
from embodiedgpt.configs import EmbodiedGPTConfig
from embodiedgpt.inference import GenerationOptions, Visual, respond
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.models.meta_init import parameters_on_meta, resolve_dtype
from embodiedgpt.processing.processor import EmbodiedGPTProcessor, Message


@pytest.fixture
def folder(model, tmp_path):
    model.save_pretrained(tmp_path / "m")
    return tmp_path / "m"


def test_a_spawned_worker_imports_the_package_without_transformers_and_can_register(folder):
    """Simulator workers and recording jobs unpickle their task from this package (and a worker of the CLI imports
    the `embodiedgpt` script again): none of that imports torch or transformers, seconds of each worker's start."""
    heavy = "sorted(m for m in ('torch', 'transformers') if m in __import__('sys').modules)"
    light = ("embodiedgpt.envs", "embodiedgpt.cli", "embodiedgpt.control.record")
    registered = (
        "__import__('embodiedgpt.auto').auto.register() or "
        f"type(__import__('transformers').AutoConfig.from_pretrained({str(folder)!r})).__name__"
    )
    with get_context("spawn").Pool(1) as pool:  # one worker: the second call runs where the first did
        assert pool.apply(eval, (f"[__import__(m) for m in {light!r}] and {heavy}",)) == []
        assert pool.apply(eval, (registered,)) == "EmbodiedGPTAutoConfig"


def test_the_auto_classes_open_a_folder(model, folder):
    config = AutoConfig.from_pretrained(folder)
    assert config.model_type == "embodiedgpt" and config.to_embodiedgpt() == model.config
    assert json.loads((folder / "config.json").read_text())["architectures"] == ["EmbodiedGPTForConditionalGeneration"]
    for auto in (AutoModel, AutoModelForImageTextToText):
        loaded = auto.from_pretrained(folder)
        assert isinstance(loaded, EmbodiedGPTForConditionalGeneration)
        state = loaded.state_dict()
        assert all(torch.equal(value, state[key]) for key, value in model.state_dict().items())
    processor = AutoProcessor.from_pretrained(folder)
    assert (
        isinstance(processor, EmbodiedGPTProcessor) and processor.num_query_tokens == model.processor.num_query_tokens
    )


def test_auto_model_answers_like_the_saved_model_and_casts_to_the_dtype_asked(model, folder):
    visual = Visual(model.processor.preprocess_images(np.full((32, 32, 3), 90, np.uint8)), "image")
    conversation = [Message("human", "What is it?")]
    options = GenerationOptions(max_new_tokens=6)
    loaded = AutoModel.from_pretrained(folder)
    assert respond(loaded, conversation, visual, options) == respond(model.eval(), conversation, visual, options)
    for load, asked in (
        (AutoModel, torch.bfloat16),
        (AutoModel, "bfloat16"),
        (EmbodiedGPTForConditionalGeneration, "bf16"),
    ):
        half = load.from_pretrained(folder, dtype=asked)
        assert {p.dtype for p in half.parameters()} == {torch.bfloat16}
        assert isinstance(respond(half, conversation, visual, options), str)
    legacy = AutoModel.from_pretrained(folder, torch_dtype="auto")
    assert {p.dtype for p in legacy.parameters()} == {p.dtype for p in model.parameters()}
    with pytest.raises(ValueError, match="expected a floating dtype"):
        resolve_dtype("int8")
    with pytest.raises(TypeError, match=r"unexpected options \['quantum'\]"):
        EmbodiedGPTForConditionalGeneration.from_pretrained(folder, quantum=True)


def test_loading_initialises_no_weight_at_random(folder, monkeypatch):
    real = []
    reset = nn.Linear.reset_parameters

    def watched(self):
        real.append(not self.weight.is_meta)
        reset(self)

    monkeypatch.setattr(nn.Linear, "reset_parameters", watched)
    loaded = EmbodiedGPTForConditionalGeneration.from_pretrained(folder)
    assert real and not any(real)  # every Linear was initialised on the meta device, i.e. not at all
    assert not any(p.is_meta for p in loaded.parameters())
    assert not any(b.is_meta for b in loaded.buffers())  # the rotary tables and position ids were built for real


def test_parameters_on_meta_keeps_buffers_and_requires_grad():
    with parameters_on_meta():
        layer = nn.BatchNorm1d(8)
        frozen = nn.Linear(4, 4).requires_grad_(False)
    assert layer.weight.is_meta and not layer.running_mean.is_meta
    assert frozen.weight.is_meta and not frozen.weight.requires_grad
    assert not nn.Linear(2, 2).weight.is_meta  # outside the block, nothing changes


def test_a_config_saved_by_transformers_reads_back(model, folder, tmp_path):
    AutoConfig.from_pretrained(folder).save_pretrained(tmp_path / "hf")
    assert EmbodiedGPTConfig.load(tmp_path / "hf" / "config.json") == model.config
