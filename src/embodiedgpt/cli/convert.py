"""`convert`: InstructBLIP / BLIP-2 / the paper's released weights into this project's layout."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def cmd_convert(args: argparse.Namespace) -> int:
    from embodiedgpt.convert import convert, write

    if Path(args.out).exists() and not args.force:  # before the (long) conversion, not after it
        raise FileExistsError(f"{args.out} exists; pass --force to replace it")
    converted = convert(
        args.source, args.src, llm=args.llm, adapter=not args.no_adapter, allow_partial=args.allow_partial
    )
    write(converted, args.out, overwrite=args.force)
    print(converted.report.summary())
    print(f"wrote {args.out} (per-tensor report in {Path(args.out) / 'conversion.json'})")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("convert", help="InstructBLIP / BLIP-2 / the paper's release weights into this layout")
    p.add_argument("source", choices=["instructblip", "blip2", "release"], help="the layout of SRC")
    p.add_argument("src", help="a local Hugging Face model folder")
    p.add_argument("out", help="the folder to write (config.json, model.safetensors, tokenizers, conversion.json)")
    p.add_argument("--llm", help="a local LLaMA / Vicuna folder to use as the frozen LLM instead of SRC's")
    p.add_argument("--allow-partial", action="store_true", help="fill unmapped tensors freshly instead of failing")
    p.add_argument("--no-adapter", action="store_true", help="leave the prefix adapter out")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    p.set_defaults(handler=cmd_convert)
