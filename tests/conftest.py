"""Shared fixtures: tiny configs, tokenizers trained on a small corpus, and model factories."""

from __future__ import annotations

import pytest
import torch

import gated_models
from embodiedgpt import EmbodiedGPTConfig, EmbodiedGPTForConditionalGeneration, EmbodiedGPTProcessor
from embodiedgpt.from_scratch import new_processor

CORPUS = [
    "a robot arm opens the drawer",
    "Task: open the drawer Plan: grasp the handle and pull it Actions: 1. grasp(handle) 2. pull(handle)",
    "the gripper picks up a red cup from the table",
]


@pytest.fixture(scope="session")
def tiny_config() -> EmbodiedGPTConfig:
    return EmbodiedGPTConfig.from_preset("tiny")


@pytest.fixture(scope="session")
def processor(tiny_config: EmbodiedGPTConfig) -> EmbodiedGPTProcessor:
    return new_processor(tiny_config, CORPUS)


@pytest.fixture
def make_model(tiny_config: EmbodiedGPTConfig, processor: EmbodiedGPTProcessor):
    def make(seed: int = 0, **overrides) -> EmbodiedGPTForConditionalGeneration:
        config = EmbodiedGPTConfig.from_preset("tiny", **overrides) if overrides else tiny_config
        torch.manual_seed(seed)
        model = EmbodiedGPTForConditionalGeneration(config)
        model.processor = processor
        return model.eval()

    return make


@pytest.fixture
def model(make_model) -> EmbodiedGPTForConditionalGeneration:
    return make_model()


@pytest.fixture
def open_gates():
    """Opens the zero-initialised adapter gates of a model so that the adapter changes the output (a fixture for
    the tests that take one; gated_models.open_gates for module-wide models)."""
    return gated_models.open_gates
