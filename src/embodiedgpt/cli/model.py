"""`init` (a randomly initialised model folder) and `info` (parameter counts per module)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from embodiedgpt.cli.common import add_set
from embodiedgpt.configs import PRESETS, EmbodiedGPTConfig
from embodiedgpt.configuration import parse_assignments


def model_config(args: argparse.Namespace) -> EmbodiedGPTConfig:
    return EmbodiedGPTConfig.from_preset(args.preset).with_overrides(parse_assignments(args.set))


def cmd_init(args: argparse.Namespace) -> int:
    from embodiedgpt.from_scratch import new_model

    new_model(model_config(args), seed=args.seed).save_pretrained(args.out)
    print(f"wrote a randomly initialised {args.preset!r} model (seed {args.seed}) to {args.out}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from embodiedgpt.models.embodiedgpt import CONFIG_NAME
    from embodiedgpt.models.summary import parameter_table

    config = EmbodiedGPTConfig.load(Path(args.model) / CONFIG_NAME) if args.model else model_config(args)
    print(parameter_table(config))
    return 0


def _add_model_preset(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="the model preset")
    add_set(parser, "model config")


def register(sub: Any) -> None:
    p = sub.add_parser("init", help="write a randomly initialised model folder")
    _add_model_preset(p)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=cmd_init)

    p = sub.add_parser("info", help="parameter counts per module")
    _add_model_preset(p)
    p.add_argument("--model", help="read the config of a saved model folder instead of a preset")
    p.set_defaults(handler=cmd_info)
