"""The `embodiedgpt` command. Each command group is a module here with its parsers beside its handlers; a handler
builds a config and calls the library. Bad input ends in one line `embodiedgpt: error: ...` and exit status 2;
`--debug` shows the traceback instead. The groups are imported when the parser is built, not with this module:
a worker that multiprocessing spawns from the `embodiedgpt` script imports the script again, and with it this
module, and needs none of them."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from embodiedgpt.heap import retain_freed_memory

if TYPE_CHECKING:
    from embodiedgpt.cli.common import Handler

GROUPS = ("model", "generate", "sim", "egocot", "train", "control", "evaluation", "serve", "convert", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="embodiedgpt", description=__doc__)
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        importlib.import_module(f"embodiedgpt.cli.{group}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    from embodiedgpt.control.record import RecordingError
    from embodiedgpt.processing.plan_format import PlanParseError

    expected = (FileNotFoundError, FileExistsError, ValueError, ImportError, PlanParseError, RecordingError)
    args = build_parser().parse_args(argv)
    handler: Handler = args.handler
    retain_freed_memory()  # every command's repeated batches reuse their pages (embodiedgpt/heap.py)
    try:
        return handler(args)
    except expected as error:
        if args.debug:
            raise
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        print(f"embodiedgpt: error: {message}", file=sys.stderr)
        return 2


__all__ = ["build_parser", "main"]
