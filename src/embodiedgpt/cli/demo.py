"""`demo`: the whole EmbodiedGPT loop on a world it builds itself (see embodiedgpt/demo/pipeline.py)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from embodiedgpt.cli.common import add_set
from embodiedgpt.configuration import parse_assignments


def cmd_demo(args: argparse.Namespace) -> int:
    from embodiedgpt.demo.pipeline import run_demo

    start = time.perf_counter()
    overrides = {"seed": args.seed} | parse_assignments(args.set)
    results = run_demo(args.scale, args.out, fresh=args.fresh, progress=not args.quiet, overrides=overrides)
    print()
    print(results["report"]["tables"])
    print(f"report {results['report']['report']}; every number in {Path(args.out) / 'demo.json'}")
    print(f"elapsed {time.perf_counter() - start:.1f} s")
    return 0


def register(sub: Any) -> None:
    from embodiedgpt.demo.pipeline import SCALES

    p = sub.add_parser("demo", help="the main job: the whole EmbodiedGPT loop on its own small world (resumable)")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--scale", choices=sorted(SCALES), default="standard", help="the demo's size (not a model preset)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="start over instead of reusing finished phases")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_set(p, "demo")
    p.set_defaults(handler=cmd_demo)
