"""The training loop of all stages: one optimiser step per global batch, the paper's recipe, checkpoints to resume
from exactly, on one CPU process or many under torchrun.

A step takes stream positions [step * B, (step + 1) * B) of the data mixture (B = batch_size); each rank encodes
its share, runs it in micro-batches (gradient accumulation), the gradients are summed over ranks, clipped, and
AdamW steps. Everything random is a function of the seed and the position or restored from the checkpoint, so an
interrupted run resumed with `resume=True` follows the loss curve of an uninterrupted one.
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from embodiedgpt.configs import EmbodiedGPTConfig
from embodiedgpt.data.examples import Augmentation, Example, ExampleError
from embodiedgpt.fileio import write_text_atomic
from embodiedgpt.heap import retain_freed_memory
from embodiedgpt.models.embodiedgpt import EmbodiedGPTForConditionalGeneration
from embodiedgpt.processing.processor import EmbodiedGPTProcessor
from embodiedgpt.runinfo import run_environment
from embodiedgpt.training.checkpoint import completed_checkpoints, load_checkpoint, save_checkpoint
from embodiedgpt.training.config import TrainConfig
from embodiedgpt.training.data import (
    Batch,
    StageData,
    append_skipped,
    collate,
    count_answer_tokens,
    record_texts,
    to_device,
)
from embodiedgpt.training.distributed import Distributed, init_distributed
from embodiedgpt.training.logs import RunLogger, plot_losses
from embodiedgpt.training.optim import build_optimizer, build_schedule
from embodiedgpt.training.sharding import full_model_state, full_optimizer_state, load_full_state, shard
from embodiedgpt.training.stages import apply_stage, stage_delta, train_mode

AUTOCAST = {"bf16": torch.bfloat16, "fp16": torch.float16}
RESUME_INVARIANTS = ("stage", "batch_size", "seed", "data", "preset", "init", "strategy", "extra_trainable")


@dataclass
class StepInfo:
    step: int  # optimiser steps done
    loss: float
    lr: float


@dataclass
class TrainResult:
    out: Path
    final: Path
    history: dict[str, list[dict[str, float]]]
    trained: list[str]


class TrainingInterrupted(RuntimeError):
    """Raised after a SIGINT / SIGTERM once the checkpoint of the current step is written."""


VIDEO_PATCH_WEIGHT = "vision.video_patch_embedding.proj.weight"


def build_model(config: TrainConfig, corpus: Callable[[], list[str]]) -> EmbodiedGPTForConditionalGeneration:
    """The saved model of `init`, or a fresh seeded model of the preset with tokenizers trained on the data."""
    if config.init is not None:
        model = EmbodiedGPTForConditionalGeneration.from_pretrained(config.init)
        if model.processor is None:
            raise ValueError(f"init model {config.init} has no processor files (tokenizers); save it with one")
        return model
    from embodiedgpt.from_scratch import new_model

    model_config = EmbodiedGPTConfig.from_preset(config.preset).with_overrides(config.model)
    return new_model(model_config, seed=config.seed, corpus=corpus())


class Trainer:
    def __init__(self, config: TrainConfig, *, dist: Distributed | None = None, progress: bool = True) -> None:
        retain_freed_memory()  # each step's tensors reuse the last step's pages (embodiedgpt/heap.py)
        self.config = config
        self.dist = dist or init_distributed()
        self.out = Path(config.out)
        self.progress = progress
        self.accumulation = config.accumulation_steps(self.dist.world_size)
        self.summed: list[torch.nn.Parameter] = []
        self.loss_scale = float(self.dist.world_size) if config.strategy == "fsdp" else 1.0

    # --- set-up --------------------------------------------------------------------------------------------------
    def _latest_checkpoint(self, resume: bool) -> Path | None:
        checkpoints = completed_checkpoints(self.out)
        if not resume and (checkpoints or (self.out / "final").exists()):
            raise FileExistsError(
                f"{self.out} already holds a training run; pass --resume to continue it or choose another --out"
            )
        return checkpoints[-1] if resume and checkpoints else None

    def _record_skipped(self, errors: list[ExampleError]) -> None:
        for error in errors:
            append_skipped(self.out / "skipped.jsonl", error, self.dist.rank)
        self.skipped += len(errors)

    def run(self, *, resume: bool = False, callbacks: Sequence[Callable[[StepInfo], None]] = ()) -> TrainResult:
        config, dist = self.config, self.dist
        checkpoint = self._latest_checkpoint(resume)
        self.out.mkdir(parents=True, exist_ok=True)
        self.skipped = 0
        sources = config.sources
        if not sources:
            raise ValueError("no training data: give at least one --data FORMAT:PATH")
        records = [source.records() for source in sources]  # first: a fresh model's tokenizers learn their text
        model = build_model(config, lambda: record_texts(records))
        processor = model.processor
        assert processor is not None
        _check_precision(model, config.precision)
        data = StageData(
            sources,
            records,
            processor,
            seed=config.seed,
            val_fraction=config.val_fraction,
            augmentation=Augmentation() if config.augment else None,
            skip_bad_records=config.on_bad_record == "skip",
            frame_cache_mib=config.frame_cache_mib,
        )
        if config.stage == 3 and config.inflate_video_patch and checkpoint is None:
            if model.config.vision.video_patch_trained:
                if dist.is_main:
                    print("stage 3: the video patch embedding holds trained weights: kept, not inflated from 2D")
            else:
                model.vision.video_patch_embedding.inflate_from(model.vision.vit.embeddings)
        trained = apply_stage(model, config.stage, config.extra_trainable)
        self.video_patch_start = model.vision.video_patch_embedding.proj.weight.detach().float().cpu().clone()
        parameters = [p for _, p in model.named_parameters() if p.requires_grad]
        for parameter in parameters:  # fp32 master weights even beside a half-precision frozen model
            parameter.data = parameter.data.float()
        model.lean_training = config.lean_loss
        train_mode(model.to(dist.device))
        sharded = config.strategy == "fsdp" and dist.world_size > 1
        # the parameters whose gradients this loop sums over ranks itself (FSDP reduces the rest)
        self.summed = [p for p in (shard(model) if sharded else parameters) if p.requires_grad]
        parameters = [p for p in model.parameters() if p.requires_grad]  # FSDP replaces them with DTensors
        optimizer = build_optimizer(model, config.optim)
        schedule = build_schedule(optimizer, config.steps, config.optim)
        scaler = torch.amp.GradScaler(dist.device.type, enabled=config.precision == "fp16")
        state: dict[str, Any] = {"step": 0, "history": {}, "skipped": 0}
        if checkpoint is not None:
            state = self._restore(checkpoint, model, optimizer, schedule, scaler)
            self.skipped = state["skipped"]
        else:
            torch.manual_seed(config.seed)
        if dist.is_main:
            self._write_run_files(model, data, trained)
        logger = RunLogger(
            self.out,
            total_steps=config.steps,
            start_step=state["step"],
            history=state["history"],
            tensorboard=config.tensorboard,
            wandb_project=config.wandb_project,
            config=config.to_dict(),
            main=dist.is_main,
            progress=self.progress,
        )
        step = state["step"]
        val_batch = data.val_examples(config.val_max_examples, dist.rank, dist.world_size)
        self._record_skipped(val_batch.skipped)
        # collated once, before the data thread starts: the same inputs at every validation, and the tokenizers
        # are never called from two threads at once
        self.val_inputs = self._collated(val_batch.examples, processor)
        try:
            with _interrupts_as_exceptions(), ThreadPoolExecutor(1, thread_name_prefix="data") as prefetch:
                upcoming = prefetch.submit(self._batch_of, data, step, processor)
                while step < config.steps:
                    started = time.perf_counter()
                    batch, inputs = upcoming.result()  # the next step's data is prepared while this one computes
                    if step + 1 < config.steps:
                        upcoming = prefetch.submit(self._batch_of, data, step + 1, processor)
                    self._record_skipped(batch.skipped)
                    info = self._step(model, batch.examples, inputs, parameters, optimizer, schedule, scaler, started)
                    step += 1
                    state = {"step": step, "history": logger.history, "skipped": self.skipped}
                    if step % config.log_every == 0 or step == config.steps:
                        logger.train(step, info)
                    if step % config.eval_every == 0 or step == config.steps:
                        loss = self.validate(model)
                        if loss is not None:
                            logger.validation(step, loss)
                    logger.advance()
                    if step % config.save_every == 0 and step < config.steps:
                        self._checkpoint(model, optimizer, schedule, scaler, state)
                        logger.save_history()
                    for callback in callbacks:
                        callback(StepInfo(step, info["loss"], info["lr"]))
        except KeyboardInterrupt as interrupt:
            self._checkpoint(model, optimizer, schedule, scaler, state)
            logger.save_history()
            logger.close()
            raise TrainingInterrupted(f"interrupted at step {state['step']}; resume with --resume") from interrupt
        self._checkpoint(model, optimizer, schedule, scaler, state)
        final = self._finish(model, logger)
        return TrainResult(self.out, final, logger.history, trained)

    # --- one step ------------------------------------------------------------------------------------------------
    def _batch_of(
        self, data: StageData, step: int, processor: EmbodiedGPTProcessor
    ) -> tuple[Batch, list[dict[str, Any]]]:
        """The step's examples and the model inputs of its micro-batches, collated (in the data thread, off the
        training step's path: collating was 1.5 % of a demo step)."""
        start = step * self.config.batch_size
        batch = data.train_examples(start, start + self.config.batch_size, self.dist.rank, self.dist.world_size)
        return batch, self._collated(batch.examples, processor)

    def _collated(self, examples: list[Example], processor: EmbodiedGPTProcessor) -> list[dict[str, Any]]:
        """The model inputs of `examples`' micro-batches."""
        return [collate(chunk, processor) for chunk in _chunks(examples, self.config.micro_batch_size)]

    def _step(
        self,
        model: EmbodiedGPTForConditionalGeneration,
        examples: list[Example],
        micro_batches: list[dict[str, Any]],
        parameters: list[torch.nn.Parameter],
        optimizer: torch.optim.Optimizer,
        schedule: Any,
        scaler: torch.amp.GradScaler,
        started: float,
    ) -> dict[str, float]:
        """One optimiser step over `examples`, collated as `micro_batches`; rates count from `started`, when the
        step began waiting for its data."""
        config, dist = self.config, self.dist
        tokens = dist.all_sum(torch.tensor(float(count_answer_tokens(examples)))).item()
        norm = max(tokens, 1.0)
        loss_sum = torch.zeros((), dtype=torch.float64)
        seen_tokens = 0
        for inputs in micro_batches:
            batch = to_device(inputs, self.dist.device)
            with self._autocast():
                loss = model(**batch, answer_loss_only=True).loss
            scaler.scale(loss * self.loss_scale / norm).backward()
            loss_sum += loss.detach().double().cpu()
            seen_tokens += int(batch["attention_mask"].sum())
        dist.sum_gradients(self.summed, 1.0 / self.loss_scale)
        scaler.unscale_(optimizer)
        grad_norm = dist.clip_grad_norm(parameters, config.max_grad_norm)
        lr = optimizer.param_groups[0]["lr"]
        scaler.step(optimizer)
        scaler.update()
        schedule.step()
        optimizer.zero_grad(set_to_none=True)
        loss_value = dist.all_sum(loss_sum).item() / norm
        elapsed = max(time.perf_counter() - started, 1e-9)
        tokens_per_s = dist.all_sum(torch.tensor(float(seen_tokens))).item() / elapsed
        return {
            "loss": loss_value,
            "lr": lr,
            "grad_norm": grad_norm,
            "tokens_per_s": tokens_per_s,
            "samples_per_s": config.batch_size / elapsed,
        }

    def _autocast(self) -> Any:
        if self.config.precision == "fp32":
            return nullcontext()
        return torch.autocast(self.dist.device.type, dtype=AUTOCAST[self.config.precision])

    @torch.no_grad()
    def validate(self, model: EmbodiedGPTForConditionalGeneration) -> float | None:
        """The mean answer-token loss on the held-out split (None when there is none)."""
        total = torch.zeros(2, dtype=torch.float64)
        model.eval()
        for inputs in self.val_inputs:
            batch = to_device(inputs, self.dist.device)
            answers = float((batch["labels"] != -100).sum())
            with self._autocast():
                total += torch.tensor([model(**batch, answer_loss_only=True).loss.item(), answers])
        train_mode(model)
        total = self.dist.all_sum(total)
        return None if total[1] == 0 else float(total[0] / total[1])

    # --- persistence ---------------------------------------------------------------------------------------------
    def _checkpoint(
        self,
        model: EmbodiedGPTForConditionalGeneration,
        optimizer: torch.optim.Optimizer,
        schedule: Any,
        scaler: torch.amp.GradScaler,
        state: dict[str, Any],
    ) -> None:
        # collectives: every rank takes part
        delta = stage_delta(full_model_state(model), self.config.stage, self.config.extra_trainable)
        optimizer_state = full_optimizer_state(model, optimizer)
        if self.dist.is_main:
            trainer = {
                "optimizer": optimizer_state,
                "scheduler": schedule.state_dict(),
                "scaler": scaler.state_dict(),
                "rng_torch": torch.get_rng_state(),
            }
            payload = {**state, "position": state["step"] * self.config.batch_size, "config": self.config.to_dict()}
            save_checkpoint(self.out, state["step"], delta, trainer, payload, self.config.keep_last)
        self.dist.barrier()

    def _restore(
        self,
        checkpoint: Path,
        model: EmbodiedGPTForConditionalGeneration,
        optimizer: torch.optim.Optimizer,
        schedule: Any,
        scaler: torch.amp.GradScaler,
    ) -> dict[str, Any]:
        delta, trainer, state = load_checkpoint(checkpoint)
        saved = state.get("config", {})
        changed = {
            k: (saved.get(k), v)
            for k, v in self.config.to_dict().items()
            if k in RESUME_INVARIANTS and saved.get(k) != v
        }
        if changed:
            raise ValueError(f"cannot resume {checkpoint}: the run's settings changed {json.dumps(changed)}")
        load_full_state(model, optimizer, delta, trainer["optimizer"])
        schedule.load_state_dict(trainer["scheduler"])
        scaler.load_state_dict(trainer["scaler"])
        torch.set_rng_state(trainer["rng_torch"])
        return state

    def _write_run_files(self, model: EmbodiedGPTForConditionalGeneration, data: StageData, trained: list[str]) -> None:
        counts = model.parameter_counts()
        info = {
            "config": self.config.to_dict(),
            "environment": run_environment(),
            "world_size": self.dist.world_size,
            "accumulation_steps": self.accumulation,
            "data": data.summary(),
            "trained_parameters": len(trained),
            "parameter_counts": counts,
        }
        write_text_atomic(self.out / "run.json", json.dumps(info, indent=2) + "\n")

    def _finish(self, model: EmbodiedGPTForConditionalGeneration, logger: RunLogger) -> Path:
        final = self.out / "final"
        state = full_model_state(model)
        video_patch = state.get(VIDEO_PATCH_WEIGHT)  # only rank 0 holds the whole state under FSDP
        if video_patch is not None and not torch.equal(video_patch.float().cpu(), self.video_patch_start):
            model.config.vision.video_patch_trained = True  # saved with the model: a later stage 3 keeps it
        if self.dist.is_main:
            model.save_pretrained(final, state)
            delta = stage_delta(state, self.config.stage, self.config.extra_trainable)
            save_file({k: v.contiguous() for k, v in delta.items()}, str(final / "delta.safetensors"))
            logger.save_history()
            plot_losses(logger.history, self.out / "loss.png", f"stage {self.config.stage}")
        logger.close()
        self.dist.barrier()
        return final


def _check_precision(model: EmbodiedGPTForConditionalGeneration, precision: str) -> None:
    """Half-precision frozen towers (the paper's set-up) meet fp32 trained weights only under autocast."""
    half = [
        f"{n}.dtype={d}"
        for n, d in (("vision", model.config.vision.dtype), ("language", model.config.language.dtype))
        if d != "float32"
    ]
    if half and precision == "fp32":
        raise ValueError(f"the model has {', '.join(half)}: train it with precision bf16 or fp16 (autocast)")


def _chunks(items: list[Example], size: int) -> Iterator[list[Example]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


@contextmanager
def _interrupts_as_exceptions() -> Iterator[None]:
    """SIGTERM (a scheduler's kill) behaves like Ctrl-C, so the run checkpoints its last step before it ends."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def train(config: TrainConfig, *, resume: bool = False, progress: bool = True) -> TrainResult:
    return Trainer(config, progress=progress).run(resume=resume)
