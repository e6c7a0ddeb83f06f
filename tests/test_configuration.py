"""The one config idiom: every config checks types and ranges, names each bad field, and takes overrides the same
way from dotted `--set` pairs and from TOML files."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from embodiedgpt.configs import AdapterConfig, EmbodiedGPTConfig, FormerConfig, LanguageConfig, VisionConfig
from embodiedgpt.configuration import (
    Config,
    ConfigError,
    build,
    override,
    parse_assignments,
    read_settings,
    resolve,
)
from embodiedgpt.control.bc import BCConfig
from embodiedgpt.control.benchmark import BenchmarkConfig
from embodiedgpt.control.policy import EmbodiedGPTPolicyConfig
from embodiedgpt.control.record import RecordConfig
from embodiedgpt.data.sources import DataSource
from embodiedgpt.demo.pipeline import DemoConfig
from embodiedgpt.egocot.pipeline import BuildConfig
from embodiedgpt.inference import GenerationOptions
from embodiedgpt.models.policy_networks import NetworkConfig
from embodiedgpt.serving.inputs import Limits
from embodiedgpt.training.config import TrainConfig
from embodiedgpt.training.optim import OptimConfig

REQUIRED: dict[type, dict[str, typing.Any]] = {
    BenchmarkConfig: {"suite": "metaworld", "tasks": ("drawer-open-v3",)},
    RecordConfig: {"suite": "metaworld", "task": "drawer-open-v3"},
    BuildConfig: {"narrations": "n.json", "videos": "v", "out": "o"},
    DataSource: {"format": "coco", "path": "x"},
}
CONFIGS = [
    VisionConfig, FormerConfig, LanguageConfig, AdapterConfig, EmbodiedGPTConfig, TrainConfig, OptimConfig, BCConfig,
    BenchmarkConfig, RecordConfig, BuildConfig, DemoConfig, NetworkConfig, EmbodiedGPTPolicyConfig,
    GenerationOptions, Limits,
]  # fmt: skip


def test_every_config_of_the_project_uses_the_idiom():
    assert all(issubclass(cls, Config) for cls in [*CONFIGS, DataSource])


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_config_names_each_field_of_the_wrong_type(cls):
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls) if hints[f.name] in (int, float, bool, str)]
    assert fields, cls
    bad = {name: [1, 2] for name in fields}  # a list is no integer, number, boolean or string
    with pytest.raises(ConfigError) as error:
        build(cls, REQUIRED.get(cls, {}) | bad)
    message = str(error.value)
    assert message.startswith(f"bad {cls.section} config: ")
    for name in fields:
        assert f"{name} must be " in message and "got [1, 2] (list)" in message
    assert len(error.value.problems) == len(fields)  # every problem, in one message


def test_types_are_normalised_and_nested_problems_carry_their_path():
    config = build(TrainConfig, {"betas": [0.9, 0.99], "lr": 1})
    assert config.betas == (0.9, 0.99) and isinstance(config.lr, float)
    with pytest.raises(ConfigError, match=r"^bad model config: vision\.hidden_size must be an integer, got '32'"):
        EmbodiedGPTConfig.from_preset("tiny", vision={"hidden_size": "32"})
    with pytest.raises(ConfigError, match=r"vision\.patch_size must be >= 1, got 0"):
        EmbodiedGPTConfig.from_preset("tiny", vision={"patch_size": 0})  # not a ZeroDivisionError
    with pytest.raises(ConfigError, match=r"language\.num_hidden_layers must be an integer, got None"):
        EmbodiedGPTConfig.from_preset("tiny", language={"num_hidden_layers": None})
    with pytest.raises(ConfigError, match=r"policy networks config: loss must be one of 'gaussian', 'mse'"):
        NetworkConfig(loss="l1")
    with pytest.raises(ConfigError, match="must be a finite number, got nan"):
        BCConfig(lr=float("nan"))
    with pytest.raises(ConfigError, match=r"seed must be in 0\.\.2\*\*32 - 1"):
        BCConfig(seed=2**70)
    with pytest.raises(ConfigError, match="model must be a mapping, got"):
        EmbodiedGPTConfig.from_dict(["a", "list"])


def test_dotted_pairs_and_toml_tables_go_through_the_same_override(tmp_path):
    base = BenchmarkConfig("metaworld", ("drawer-open-v3",))
    pairs = parse_assignments(["bc.steps=50", "networks.hidden_sizes=[64, 64]", 'views=["left"]', "model=runs/m"])
    assert pairs == {"bc.steps": 50, "networks.hidden_sizes": [64, 64], "views": ["left"], "model": "runs/m"}
    (tmp_path / "b.toml").write_text('model = "runs/m"\nviews = ["left"]\n[bc]\nsteps = 50\n[networks]\n'
                                     "hidden_sizes = [64, 64]\n")  # fmt: skip
    from_pairs, from_toml = override(base, pairs), override(base, read_settings(tmp_path / "b.toml"))
    assert from_pairs == from_toml
    assert from_pairs.bc.steps == 50 and from_pairs.networks.hidden_sizes == (64, 64) and from_pairs.views == ("left",)
    assert base.bc.steps == 20_000  # a copy
    with pytest.raises(ConfigError, match=r"unknown key 'bc\.stpes' \(expected one of steps, batch_size"):
        override(base, {"bc.stpes": 1})
    with pytest.raises(ConfigError, match=r"unknown key 'suite\.name': suite has no fields"):
        override(base, {"suite.name": 1})
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        parse_assignments(["steps"])


def test_layers_merge_before_the_config_is_built_and_mapping_fields_take_dotted_rest():
    # the file's preset is invalid alone, a flag replaces it: the layers merge first, then one build
    config = resolve(TrainConfig, {"preset": "nope", "steps": 3}, {"preset": "tiny", "model.vision.hidden_size": 64})
    assert config.preset == "tiny" and config.steps == 3 and config.model == {"vision.hidden_size": 64}
    with pytest.raises(ConfigError, match="preset must be one of"):
        resolve(TrainConfig, {"preset": "nope"})


def test_read_settings_names_its_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="benchmark file not found"):
        read_settings(tmp_path / "x.toml", "benchmark")
    (tmp_path / "bad.toml").write_text("steps = = 3")
    with pytest.raises(ValueError, match=r"bad\.toml is not valid TOML"):
        read_settings(tmp_path / "bad.toml")
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(ValueError, match="expected a mapping of config settings, got list"):
        read_settings(tmp_path / "list.json")
