"""One idiom for every config dataclass: validation of types and ranges with every problem in one message, and one
way to override (dotted `--set key=value` pairs and TOML / JSON files go through the same function).

    @dataclass
    class BCConfig(Config):
        section = "behaviour cloning"
        steps: int = 20_000

        def problems(self) -> list[str]:           # ranges and rules between fields, read after the types
            return at_least(self, 1, "steps")

A config's fields are checked against their annotations when it is built (a list is taken for a tuple, an integer
for a float, a mapping for a nested config); a wrong type, an unknown key or a bad range raises `ConfigError`
naming the field, what was expected and what came. `override(config, {"bc.steps": 10})` returns a copy.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar, Union, get_args, get_origin

C = TypeVar("C", bound="Config")


class ConfigError(ValueError):
    """A config that cannot be built: every problem, each naming its field."""

    def __init__(self, section: str, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__(f"bad {section} config: " + "; ".join(self.problems))


class Config:
    """Base of the config dataclasses (see the module docstring)."""

    section: ClassVar[str] = "config"

    def __post_init__(self) -> None:
        validate(self)

    def problems(self) -> list[str]:
        """Range and cross-field problems; called only when every field has the right type."""
        return []

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
        return build(cls, data)

    def with_overrides(self: C, updates: Mapping[str, Any]) -> C:
        return override(self, updates)


# --- building and checking ---------------------------------------------------------------------------------------
def build(cls: type[C], data: Any, prefix: str = "") -> C:
    """`cls` from a mapping; unknown keys, wrong types and bad ranges of it and its nested configs in one error."""
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise ConfigError(cls.section, [f"{prefix.rstrip('.') or cls.section} must be a mapping, got {_show(data)}"])
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    problems = [f"unknown key {prefix}{key!r} (expected one of {', '.join(names)})" for key in data if key not in names]
    kwargs = {}
    hints = _hints(cls)
    for name in names:
        if name not in data:
            continue
        nested = _config_type(hints[name])
        if nested is not None and isinstance(data[name], Mapping):
            try:
                kwargs[name] = build(nested, data[name], f"{prefix}{name}.")
            except ConfigError as error:
                problems += error.problems
        else:
            kwargs[name] = data[name]
    if problems:
        raise ConfigError(cls.section, problems)
    try:
        return cls(**kwargs)
    except ConfigError as error:
        if not prefix:
            raise
        raise ConfigError(cls.section, [f"{prefix}{p}" for p in error.problems]) from None


def validate(config: Config) -> None:
    """Check (and normalise: list -> tuple, int -> float) every field, then the config's own `problems()`."""
    problems = []
    hints = _hints(type(config))
    for f in dataclasses.fields(config):  # type: ignore[arg-type]
        value = getattr(config, f.name)
        ok, normalised = _conform(value, hints[f.name])
        if ok:
            object.__setattr__(config, f.name, normalised)  # works on frozen dataclasses too
        else:
            problems.append(f"{f.name} must be {describe(hints[f.name])}, got {_show(value)}")
    if not problems:
        problems = config.problems()
    if problems:
        raise ConfigError(config.section, problems)


def _hints(cls: type) -> Mapping[str, Any]:
    """The annotations of the dataclass fields (not of class variables such as `section`), read-only; resolved once
    a class (resolving the string annotations was half the time of a served request's options, 0.3 ms)."""
    if cls not in _HINTS:
        hints = typing.get_type_hints(cls)
        _HINTS[cls] = types.MappingProxyType({f.name: hints[f.name] for f in dataclasses.fields(cls)})
    return _HINTS[cls]


_HINTS: dict[type, Mapping[str, Any]] = {}


def _config_type(hint: Any) -> type[Config] | None:
    for candidate in (hint, *get_args(hint)):
        if isinstance(candidate, type) and issubclass(candidate, Config):
            return candidate
    return None


def _conform(value: Any, hint: Any) -> tuple[bool, Any]:
    """(whether `value` fits `hint`, the value normalised to it)."""
    origin, args = get_origin(hint), get_args(hint)
    if hint is Any:
        return True, value
    if hint is type(None):
        return value is None, value
    if origin in (Union, types.UnionType):
        for arg in args:
            ok, normalised = _conform(value, arg)
            if ok:
                return True, normalised
        return False, value
    if origin is Literal:
        return value in args and type(value) in {type(a) for a in args}, value
    if hint is bool:
        return isinstance(value, bool), value
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool), value
    if hint is float:
        number = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        return number, float(value) if number else value
    if hint is str:
        return isinstance(value, str), value
    if isinstance(hint, type) and issubclass(hint, Config):
        return isinstance(value, hint), value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            return False, value
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis) and len(args) != len(value):
            return False, value
        items = args[:1] * len(value) if origin is list or args[1:] == (Ellipsis,) else args
        conformed = [_conform(v, a) for v, a in zip(value, items, strict=True)]
        if not all(ok for ok, _ in conformed):
            return False, value
        return True, origin(v for _, v in conformed)
    if origin is dict:
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            return False, value
        entries = {k: _conform(v, args[1]) for k, v in value.items()}
        return all(ok for ok, _ in entries.values()), {k: v for k, (_, v) in entries.items()}
    return isinstance(value, hint) if isinstance(hint, type) else True, value


def describe(hint: Any) -> str:
    """What a value of `hint` is, in words: "an integer", "null or a string", "a list of integers"."""
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        named = [describe(a) for a in args if a is not type(None)]
        return ("null or " if type(None) in args else "") + " or ".join(named)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (tuple, list):
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} ({', '.join(describe(a) for a in args)})"
        return f"a list of {_plural(describe(args[0]))}" if args else "a list"
    if origin is dict:
        return "a mapping"
    names = {bool: "true or false", int: "an integer", float: "a finite number", str: "a string", Any: "anything"}
    if hint in names:
        return names[hint]
    return f"a {hint.section} mapping" if isinstance(hint, type) and issubclass(hint, Config) else str(hint)


def _plural(words: str) -> str:
    return words.removeprefix("an ").removeprefix("a ") + "s"


def _show(value: Any) -> str:
    text = repr(value)
    return f"{text[:60]}... ({type(value).__name__})" if len(text) > 60 else f"{text} ({type(value).__name__})"


# --- range helpers for problems() --------------------------------------------------------------------------------
def at_least(config: Any, low: float, *names: str) -> list[str]:
    return [f"{n} must be >= {low}, got {getattr(config, n)!r}" for n in names if getattr(config, n) < low]


def greater_than(config: Any, low: float, *names: str) -> list[str]:
    return [f"{n} must be > {low}, got {getattr(config, n)!r}" for n in names if not getattr(config, n) > low]


def share(config: Any, *names: str) -> list[str]:
    return [f"{n} must be a share in [0, 1], got {v}" for n in names if not 0 <= (v := getattr(config, n)) <= 1]


def one_of(config: Any, name: str, choices: Sequence[Any]) -> list[str]:
    value = getattr(config, name)
    return [] if value in choices else [f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}"]


def a_device(config: Any, name: str = "device") -> list[str]:
    """A device this project runs on: "cpu", "cuda" or "cuda:N" (whether it exists is asked where it is used: a
    config may be written on one machine and run on another)."""
    value = getattr(config, name)
    ok = isinstance(value, str) and re.fullmatch(r"cpu|cuda(:\d+)?", value) is not None
    return [] if ok else [f"{name} must be 'cpu', 'cuda' or 'cuda:N', got {value!r}"]


def seed_range(config: Any, name: str = "seed") -> list[str]:
    """Seeds go to numpy and torch, which take 0 .. 2**32 - 1 (numpy) and 64-bit integers."""
    value = getattr(config, name)
    return [] if value is None or 0 <= value < 2**32 else [f"{name} must be in 0..2**32 - 1, got {value}"]


def rule(condition: bool, message: str) -> list[str]:
    return [] if condition else [message]


# --- overrides and files -----------------------------------------------------------------------------------------
def override(config: C, updates: Mapping[str, Any]) -> C:
    """A copy of `config` with `updates` applied: dotted keys ("bc.steps") or nested mappings (a TOML table);
    a key that runs into a mapping-typed field (TrainConfig.model) keeps the rest of its path as that mapping's key."""
    return build(type(config), apply(type(config), config.to_dict(), updates, config.section))


def resolve(cls: type[C], *layers: Mapping[str, Any]) -> C:
    """`cls` from layers of settings applied in order (a file's, then flags, then `--set`), built once at the end."""
    data: dict[str, Any] = {}
    for layer in layers:
        data = apply(cls, data, layer, cls.section)
    return build(cls, data)


def apply(cls: type[Config], data: dict[str, Any], updates: Mapping[str, Any], section: str) -> dict[str, Any]:
    """`data` (a config's mapping) with `updates` set in it; every unknown key in one error."""
    data = copy.deepcopy(data)
    problems = [_assign(cls, data, key.split("."), value, key) for key, value in flatten(cls, updates).items()]
    if any(problems):
        raise ConfigError(section, [p for p in problems if p])
    return data


def flatten(cls: type[Config], updates: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings for nested configs become dotted keys; mappings for any other field stay values."""
    flat: dict[str, Any] = {}
    hints = _hints(cls)
    for key, value in updates.items():
        head = key.split(".")[0]
        nested = _config_type(hints[head]) if head in hints and "." not in key else None
        if nested is not None and isinstance(value, Mapping):
            flat |= flatten(nested, value, f"{prefix}{key}.")
        else:
            flat[prefix + key] = value
    return flat


def _assign(cls: type[Config], data: dict[str, Any], path: list[str], value: Any, dotted: str) -> str:
    """Sets `dotted` in `data`; returns the problem, or "" when there is none."""
    hints = _hints(cls)
    head, rest = path[0], path[1:]
    if head not in hints:
        return f"unknown key {dotted!r} (expected one of {', '.join(hints)})"
    if not rest:
        data[head] = value
        return ""
    nested = _config_type(hints[head])
    if nested is not None and isinstance(data.setdefault(head, {}), dict):
        return _assign(nested, data[head], rest, value, dotted)
    if get_origin(hints[head]) is dict:
        data[head] = {**(data.get(head) or {}), ".".join(rest): value}
        return ""
    return f"unknown key {dotted!r}: {head} has no fields"


def parse_assignments(pairs: Sequence[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` pairs: the value as JSON where it parses (numbers, true, null, lists), else the string."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {pair!r}: expected KEY=VALUE, e.g. vision.hidden_size=64")
        try:
            out[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            out[key.strip()] = text
    return out


def read_settings(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The mapping in a .toml or .json file (to pass to `override` / `build`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    try:
        text = path.read_text()
        data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    except UnicodeDecodeError as error:
        raise ValueError(f"{path} is not a text file: {error}") from error
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as error:
        raise ValueError(f"{path} is not valid {path.suffix.lstrip('.').upper() or 'JSON'}: {error}") from error
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping of {what} settings, got {type(data).__name__}")
    return data


__all__ = [
    "Config",
    "ConfigError",
    "apply",
    "at_least",
    "build",
    "describe",
    "flatten",
    "greater_than",
    "one_of",
    "override",
    "parse_assignments",
    "read_settings",
    "resolve",
    "rule",
    "seed_range",
    "validate",
]
