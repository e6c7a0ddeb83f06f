"""A tiny served world for the serving tests and the benchmark: a model folder, a policy on its features, images."""

from __future__ import annotations

import base64
import io
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from embodiedgpt import EmbodiedGPTConfig
from embodiedgpt.control.policy import EmbodiedGPTPolicy, EmbodiedGPTPolicyConfig
from embodiedgpt.from_scratch import new_model
from embodiedgpt.models.policy_networks import NetworkConfig

STATE_DIM, ACTION_DIM = 4, 3


def image(seed: int = 0, size: int = 32) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (size, size, 3), dtype=np.uint8)


def png_data_url(array: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, "PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def make_world(root: Path, preset: str = "tiny", seed: int = 0) -> tuple[Path, Path]:
    """(model folder, policy folder): a random `preset` model and a random policy head on its features."""
    model = new_model(EmbodiedGPTConfig.from_preset(preset), seed=seed)
    model.save_pretrained(root / "model")
    config = NetworkConfig(resnet_layout="tiny", resnet_image_size=32, hidden_sizes=(16,))
    settings = EmbodiedGPTPolicyConfig(
        state_dim=STATE_DIM, action_dim=ACTION_DIM, networks=config, model=str(root / "model")
    )
    EmbodiedGPTPolicy(settings, model).save_pretrained(root / "policy")
    return root / "model", root / "policy"


def served_world(root: Path, max_waiting: int = 8) -> tuple[Any, Any, Path]:
    """(engine, action server, model folder) over a fresh `make_world` in `root`; close the action server after."""
    from embodiedgpt.serving.actions import ActionServer
    from embodiedgpt.serving.engine import Engine

    model_dir, policy_dir = make_world(root)
    engine = Engine.from_folder(model_dir, max_waiting=max_waiting)
    return engine, ActionServer(engine, policy_dir), model_dir
