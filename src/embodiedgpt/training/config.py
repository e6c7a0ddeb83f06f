"""The training run's config: one dataclass, read from a JSON or TOML file, then overridden by command-line flags
and `--set key=value` pairs (dotted `model.*` keys override the model preset), all through
`embodiedgpt.configuration`. Unknown keys and wrong types are errors naming the field."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from embodiedgpt.configs import PRESETS
from embodiedgpt.configuration import Config, at_least, one_of, read_settings, seed_range
from embodiedgpt.configuration import resolve as resolve_layers
from embodiedgpt.data.sources import DataSource
from embodiedgpt.training.optim import OptimConfig
from embodiedgpt.training.stages import STAGE_MODULES

PRECISIONS = ("fp32", "bf16", "fp16")


@dataclass
class TrainConfig(Config):
    section = "training"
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
    inflate_video_patch: bool = True  # stage 3: inflate the Conv3D from the 2D patch weights, unless it was trained
    extra_trainable: list[str] = field(default_factory=list)  # module prefixes trained beyond the stage's own
    frame_cache_mib: int = 2048  # decoded images / clips kept for later epochs, per process (0: decode every read)
    lean_loss: bool = True  # the answer loss through models/lean_training.py (false: full logits, as before)

    def problems(self) -> list[str]:
        problems = one_of(self, "stage", sorted(STAGE_MODULES)) + one_of(self, "precision", PRECISIONS)
        if self.init is None:
            problems += one_of(self, "preset", sorted(PRESETS))
        if self.init is not None and self.model:
            problems.append("model overrides apply to a fresh preset; a model from init keeps its saved config")
        counts = ("steps", "batch_size", "micro_batch_size", "save_every", "keep_last", "log_every", "eval_every")
        problems += at_least(self, 1, *counts)
        problems += at_least(self, 0, "max_grad_norm", "val_max_examples", "frame_cache_mib")
        problems += seed_range(self)
        problems += one_of(self, "strategy", ("ddp", "fsdp")) + one_of(self, "on_bad_record", ("raise", "skip"))
        if self.strategy == "fsdp" and self.on_bad_record == "skip":
            problems.append("on_bad_record='skip' cannot run under strategy='fsdp' (ranks must run equal batches)")
        if not 0 <= self.val_fraction < 1:
            problems.append(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        for check in (lambda: self.optim, lambda: self.sources):  # lr, betas, weight decay, warm-up; the data specs
            try:
                check()
            except ValueError as error:
                problems.append(str(error).removeprefix("bad optimiser config: "))
        return problems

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

    # --- files -------------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> dict[str, Any]:
        """The raw settings of a .json or .toml file (merged with flags, then built by `resolve`)."""
        return read_settings(path, "training config")


def resolve(settings: dict[str, Any], overrides: dict[str, Any]) -> TrainConfig:
    """File settings, then overrides (flags and `--set`); a dotted `model.x.y` key lands in the model overrides."""
    return resolve_layers(TrainConfig, settings, overrides)
