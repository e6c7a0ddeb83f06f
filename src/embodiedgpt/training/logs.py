"""What a run reports: a progress bar (loss, lr, tokens/s), TensorBoard scalars, wandb when asked, the history in
metrics.json, and loss.png at the end. Only rank 0 reports."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from embodiedgpt.fileio import write_text_atomic


class RunLogger:
    def __init__(
        self,
        out: Path,
        *,
        total_steps: int,
        start_step: int,
        history: dict[str, list[dict[str, float]]],
        tensorboard: bool,
        wandb_project: str | None,
        config: dict[str, Any],
        main: bool,
        progress: bool,
    ) -> None:
        self.out = out
        self.enabled = main
        self.progress = main and progress
        self.history = history
        self.bar = tqdm(total=total_steps, initial=start_step, desc="train", unit="step", disable=not self.progress)
        self.tensorboard = None
        self.wandb = None
        if not main:
            return
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tensorboard = SummaryWriter(str(out / "tensorboard"), purge_step=start_step or None)
        if wandb_project:
            try:
                import wandb
            except ImportError as error:
                raise RuntimeError("wandb_project is set but wandb is not installed: pip install wandb") from error
            self.wandb = wandb.init(project=wandb_project, dir=str(out), config=config, resume="allow")

    def train(self, step: int, values: dict[str, float]) -> None:
        self.history.setdefault("train", []).append({"step": step, **values})
        self.bar.set_postfix(
            loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}", tok_s=f"{values['tokens_per_s']:.0f}"
        )
        self._scalars("train", step, values)

    def validation(self, step: int, loss: float) -> None:
        self.history.setdefault("val", []).append({"step": step, "loss": loss})
        if self.progress:
            self.bar.write(f"step {step}: validation loss {loss:.4f}")
        self._scalars("val", step, {"loss": loss})

    def _scalars(self, prefix: str, step: int, values: dict[str, float]) -> None:
        if self.tensorboard is not None:
            for key, value in values.items():
                self.tensorboard.add_scalar(f"{prefix}/{key}", value, step)
        if self.wandb is not None:
            self.wandb.log({f"{prefix}/{k}": v for k, v in values.items()}, step=step)

    def advance(self) -> None:
        self.bar.update(1)

    def save_history(self) -> None:
        if self.enabled:
            write_text_atomic(self.out / "metrics.json", json.dumps(self.history, indent=1) + "\n")

    def close(self) -> None:
        self.bar.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        if self.wandb is not None:
            self.wandb.finish()


def plot_losses(history: dict[str, list[dict[str, float]]], path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.5))
    for name, style in (("train", "-"), ("val", "o-")):
        rows = history.get(name, [])
        if rows:
            axis.plot([r["step"] for r in rows], [r["loss"] for r in rows], style, label=name, markersize=3)
    axis.set_xlabel("step")
    axis.set_ylabel("loss (answer tokens)")
    axis.set_yscale("log")
    axis.set_title(title)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path
