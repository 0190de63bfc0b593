"""argparse types that check numbers when the command line is parsed, so nothing fails minutes into a run.

Each raises argparse.ArgumentTypeError, which the parser reports as one line naming the option.
"""

from __future__ import annotations

import argparse
import math

from beacon_rl.files import UserError
from beacon_rl.tasks.stalk import parse_k


def _number(kind, text: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}"
        ) from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (counts: episodes, envs, particles, steps, ...)."""
    value = _number(int, text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds, numpy's and torch's range; periods that may be 0)."""
    value = _number(int, text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0 (learning rates, scales)."""
    value = _number(float, text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {value:g}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0 (noise levels)."""
    value = _number(float, text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value:g}")
    return value


def k_spec(text: str) -> str:
    """The stalk's k: a number in [0, 1] or a range LO:HI with LO <= HI; kept as the text given."""
    try:
        parse_k(text)
    except UserError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text
