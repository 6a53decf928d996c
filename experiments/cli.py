"""Turn frozen config dataclasses into argparse subcommands (the CLI stays thin).

Each subcommand is a frozen dataclass `Config` (every field has a default and a `help` in its
metadata) and a function `run(config)`. `add_config_arguments` makes one flag per field
(`--n-demos 50` for `n_demos`), and `config_from_args` builds the frozen config back.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from typing import Any


def parse_bool(text: str) -> bool:
    """A command-line boolean: 1 / true / yes / on or 0 / false / no / off (any case)."""
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def add_config_arguments(parser: argparse.ArgumentParser, config_cls: type) -> None:
    """Add a `--field-name` flag for each field of the dataclass `config_cls`."""
    hints = typing.get_type_hints(config_cls)
    for f in dataclasses.fields(config_cls):
        if not f.init:
            continue
        kind = hints[f.name]
        origin = typing.get_origin(kind)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        flag = "--" + f.name.replace("_", "-")
        text = f.metadata.get("help", "")
        kwargs: dict[str, Any] = dict(dest=f.name, default=default, help=f"{text} (default: {default!r})")
        if "choices" in f.metadata:
            kwargs["choices"] = f.metadata["choices"]
        if kind is bool:
            kwargs.update(type=parse_bool, metavar="BOOL")
        elif origin is tuple:
            item = typing.get_args(kind)[0]
            kwargs.update(type=item, nargs="+")
        elif origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
            item = next(a for a in typing.get_args(kind) if a is not type(None))
            kwargs.update(type=item)
        else:
            kwargs.update(type=kind)
        parser.add_argument(flag, **kwargs)


def config_from_args(config_cls: type, args: argparse.Namespace) -> Any:
    """Build the frozen config from parsed flags (tuples stay tuples, so configs hash)."""
    values = {}
    for f in dataclasses.fields(config_cls):
        if f.init and hasattr(args, f.name):
            v = getattr(args, f.name)
            values[f.name] = tuple(v) if isinstance(v, list) else v
    return config_cls(**values)
