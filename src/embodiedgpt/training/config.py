"""The training run's config: one dataclass, read from a JSON or TOML file, then overridden by command-line flags
and `--set key=value` pairs (dotted `model.*` keys override the model preset). Unknown keys are errors."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from embodiedgpt.configs import PRESETS
from embodiedgpt.data.sources import DataSource
from embodiedgpt.training.optim import OptimConfig
from embodiedgpt.training.stages import STAGE_MODULES

PRECISIONS = ("fp32", "bf16", "fp16")


@dataclass
class TrainConfig:
    stage: int = 1
    out: str = "runs/train"
    data: list[str] = field(default_factory=list)  # FORMAT:PATH[,root=DIR][,weight=W], see data/sources.py
    preset: str = "tiny"  # a fresh model of this preset, unless `init` names a saved model folder
    init: str | None = None  # e.g. the previous stage's <out>/final
    model: dict[str, Any] = field(default_factory=dict)  # dotted overrides of the preset, e.g. {"vision.dtype": ...}
    steps: int = 1000
    batch_size: int = 8  # samples per optimiser step, over all ranks and accumulation steps
    micro_batch_size: int = 8  # samples per forward-backward on one rank
    lr: float = 2e-5
    betas: tuple[float, float] = (0.9, 0.98)
    weight_decay: float = 0.05
    warmup_fraction: float = 0.05
    max_grad_norm: float = 1.0  # 0 turns clipping off
    precision: str = "fp32"  # autocast: fp32 (off), bf16 or fp16 (with a gradient scaler)
    seed: int = 0
    augment: bool = True
    save_every: int = 500
    keep_last: int = 3
    log_every: int = 10
    eval_every: int = 200
    val_fraction: float = 0.02
    val_max_examples: int = 256
    on_bad_record: str = "raise"  # or "skip": the record is left out of its batch and listed in skipped.jsonl
    tensorboard: bool = True
    wandb_project: str | None = None
    strategy: str = "ddp"  # with several processes: "ddp" (whole model per rank) or "fsdp" (sharded, e.g. 7B)
    inflate_video_patch: bool = True  # stage 3: re-inflate the Conv3D from the (loaded) 2D patch weights
    extra_trainable: list[str] = field(default_factory=list)  # module prefixes trained beyond the stage's own

    def __post_init__(self) -> None:
        self.betas = tuple(self.betas)  # type: ignore[assignment]
        problems = []
        if self.stage not in STAGE_MODULES:
            problems.append(f"stage must be one of {sorted(STAGE_MODULES)}, got {self.stage!r}")
        if self.init is None and self.preset not in PRESETS:
            problems.append(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.init is not None and self.model:
            problems.append("model overrides apply to a fresh preset; a model from init keeps its saved config")
        for name in ("steps", "batch_size", "micro_batch_size", "save_every", "keep_last", "log_every", "eval_every"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                problems.append(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.precision not in PRECISIONS:
            problems.append(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.strategy not in ("ddp", "fsdp"):
            problems.append(f"strategy must be 'ddp' or 'fsdp', got {self.strategy!r}")
        if self.strategy == "fsdp" and self.on_bad_record == "skip":
            problems.append("on_bad_record='skip' cannot run under strategy='fsdp' (ranks must run equal batches)")
        if self.on_bad_record not in ("raise", "skip"):
            problems.append(f"on_bad_record must be 'raise' or 'skip', got {self.on_bad_record!r}")
        if not 0 <= self.val_fraction < 1:
            problems.append(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.max_grad_norm < 0:
            problems.append(f"max_grad_norm must be >= 0, got {self.max_grad_norm}")
        if problems:
            raise ValueError("bad training config: " + "; ".join(problems))
        self.optim  # noqa: B018 - validates lr, weight decay and warm-up
        self.sources  # noqa: B018 - validates the data specs

    @property
    def optim(self) -> OptimConfig:
        return OptimConfig(self.lr, self.betas, self.weight_decay, self.warmup_fraction)

    @property
    def sources(self) -> list[DataSource]:
        return [DataSource.parse(spec) for spec in self.data]

    def accumulation_steps(self, world_size: int) -> int:
        per_step = self.micro_batch_size * world_size
        if self.batch_size % per_step:
            raise ValueError(
                f"batch_size {self.batch_size} is not a multiple of micro_batch_size x processes "
                f"({self.micro_batch_size} x {world_size})"
            )
        return self.batch_size // per_step

    # --- files and overrides -------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown training config keys {unknown}; expected some of {sorted(names)}")
        return cls(**data)

    @classmethod
    def load(cls, path: str | Path) -> dict[str, Any]:
        """The raw settings of a .json or .toml file (merged with flags, then built by `resolve`)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"training config file not found: {path}")
        try:
            data = tomllib.loads(path.read_text()) if path.suffix == ".toml" else json.loads(path.read_text())
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as error:
            raise ValueError(f"{path} is not valid {path.suffix.lstrip('.').upper() or 'JSON'}: {error}") from error
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of training settings")
        return data


def resolve(settings: dict[str, Any], overrides: dict[str, Any]) -> TrainConfig:
    """File settings, then overrides; a dotted `model.x.y` key lands in the model overrides."""
    data = dict(settings)
    data["model"] = dict(data.get("model", {}))
    for key, value in overrides.items():
        if key.startswith("model."):
            data["model"][key.removeprefix("model.")] = value
        else:
            data[key] = value
    return TrainConfig.from_dict(data)
