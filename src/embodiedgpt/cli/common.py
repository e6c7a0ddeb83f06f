"""What the command groups share: the parser pieces that several use, list parsing, and the extras check."""

from __future__ import annotations

import argparse
import importlib.util
from collections.abc import Callable

Handler = Callable[[argparse.Namespace], int]


def add_set(parser: argparse.ArgumentParser, what: str = "config") -> None:
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help=f"a {what} setting, dotted for sections"
    )


def add_config_file(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--config", help=f"a .toml or .json file of {what} settings (flags and --set override it)")


def names(text: str) -> tuple[str, ...]:
    """A comma-separated list without empty entries."""
    parts = tuple(n.strip() for n in text.split(","))
    if not all(parts):
        raise ValueError(f"{text!r}: expected a comma-separated list without empty entries")
    return parts


def integers(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(","))
    except ValueError as error:
        raise ValueError(f"{text!r}: expected comma-separated integers such as 10,25") from error


def need(module: str, extra: str) -> None:
    """A clear error naming the extra to install when an optional package is missing."""
    if importlib.util.find_spec(module) is None:
        raise ImportError(f"{module} is not installed: pip install 'embodiedgpt[{extra}]'")


def given(args: argparse.Namespace, *fields: str) -> dict[str, object]:
    """The flags among `fields` that were given (not None), as config keys."""
    return {name: getattr(args, name) for name in fields if getattr(args, name) is not None}
