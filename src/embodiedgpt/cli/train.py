"""`train`: one training stage (0-3), in one process or under torchrun."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from embodiedgpt.cli.common import add_config_file, add_set, given
from embodiedgpt.configs import PRESETS
from embodiedgpt.configuration import parse_assignments

TRAIN_FLAGS = ("stage", "preset", "init", "out", "steps", "batch_size", "micro_batch_size", "lr", "precision", "seed")


def cmd_train(args: argparse.Namespace) -> int:
    from embodiedgpt.training.config import TrainConfig, resolve
    from embodiedgpt.training.distributed import init_distributed, shutdown_distributed
    from embodiedgpt.training.trainer import Trainer, TrainingInterrupted

    settings = TrainConfig.load(args.config) if args.config else {}
    flags = given(args, *TRAIN_FLAGS) | ({"data": args.data} if args.data else {})
    config = resolve(settings, flags | parse_assignments(args.set))
    dist = init_distributed()
    try:
        result = Trainer(config, dist=dist, progress=not args.quiet).run(resume=args.resume)
    except TrainingInterrupted as interrupted:
        print(f"embodiedgpt: {interrupted}", file=sys.stderr)
        return 130
    finally:
        shutdown_distributed()
    if dist.is_main:
        loss = result.history["train"][-1]["loss"]
        print(f"stage {config.stage}: {len(result.trained)} trained tensors; final training loss {loss:.4f}")
        print(f"model {result.final}; curves {result.out / 'loss.png'}; metrics {result.out / 'metrics.json'}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("train", help="one training stage (0-3); runs under torchrun for several processes")
    add_config_file(p, "training")
    p.add_argument("--stage", type=int, choices=[0, 1, 2, 3])
    p.add_argument("--data", action="append", help="FORMAT:PATH[,root=DIR][,weight=W] (repeat to mix)")
    p.add_argument("--preset", choices=sorted(PRESETS), help="a fresh model of this model preset (default tiny)")
    p.add_argument("--init", help="start from this saved model folder, e.g. the previous stage's OUT/final")
    p.add_argument("--out")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int, help="global batch per optimiser step")
    p.add_argument("--micro-batch-size", type=int, help="per process per forward (accumulation fills the rest)")
    p.add_argument("--lr", type=float)
    p.add_argument("--precision", choices=["fp32", "bf16", "fp16"])
    p.add_argument("--seed", type=int)
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_set(p, "training (model.* too)")
    p.set_defaults(handler=cmd_train)
