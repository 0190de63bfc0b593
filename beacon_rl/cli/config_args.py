"""Command-line flags made from config dataclass fields, so every default lives in its dataclass.

A flag defaults to None (not given); `overrides` returns the given ones as {field: value}, which
experiments.training.build_configs lays over the dataclass defaults. Numbers are checked when
parsed: an int field takes an integer >= 1 and a float field a number > 0, unless `types` says
otherwise (a seed: >= 0).
"""

from __future__ import annotations

import argparse
import dataclasses

from beacon_rl.cli.arg_types import positive_float, positive_int

PARSED = {int: positive_int, float: positive_float}


def add_config_arguments(
    parser: argparse.ArgumentParser,
    config_cls,
    fields,
    helps: dict | None = None,
    choices: dict | None = None,
    types: dict | None = None,
) -> None:
    """One --field-name flag per field of `config_cls` in `fields`, typed and documented by its default."""
    defaults = {f.name: f for f in dataclasses.fields(config_cls)}
    for name in fields:
        field = defaults[name]
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        value = default[0] if isinstance(default, tuple) else default
        parse = (types or {}).get(name, PARSED.get(type(value), type(value)))
        kind = {"nargs": "+", "type": parse} if isinstance(default, tuple) else {"type": parse}
        text = (helps or {}).get(name, "")
        parser.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            default=None,
            help=f"{text + ' ' if text else ''}(default: {default if not isinstance(default, tuple) else ' '.join(map(str, default))})",
            choices=(choices or {}).get(name),
            **kind,
        )


def overrides(args: argparse.Namespace, fields) -> dict:
    """The given flags among `fields` as {field: value} (lists as tuples)."""
    given = {name: getattr(args, name) for name in fields if getattr(args, name, None) is not None}
    return {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
