"""argparse types that check numbers when the command line is parsed, so nothing fails minutes into a run.

Each raises argparse.ArgumentTypeError, which the parser reports as one line naming the option.
"""

from __future__ import annotations

import argparse
import math

from beacon_rl.devices import DEVICES, resolve_device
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


def _bounded(kind, low, strict: bool, doc: str):
    """An argparse type: a number of `kind` >= low (> low if strict)."""

    def check(text: str):
        value = _number(kind, text)
        if value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {low}, got {value:g}")
        return value

    check.__doc__ = doc
    return check


positive_int = _bounded(int, 1, False, "An integer >= 1 (counts: episodes, envs, particles, steps, ...).")
non_negative_int = _bounded(int, 0, False, "An integer >= 0 (seeds, numpy's and torch's range; periods that may be 0).")
positive_float = _bounded(float, 0, True, "A finite number > 0 (learning rates, scales).")
non_negative_float = _bounded(float, 0, False, "A finite number >= 0 (noise levels).")


def k_spec(text: str) -> str:
    """The stalk's k: a number in [0, 1] or a range LO:HI with LO <= HI; kept as the text given."""
    try:
        parse_k(text)
    except UserError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def device(text: str):
    """--device: auto (cuda when torch sees a GPU, else cpu), cpu or cuda, as a torch.device (devices.resolve_device)."""
    if text not in DEVICES:
        raise argparse.ArgumentTypeError(f"invalid choice {text!r} (choose from {', '.join(DEVICES)})")
    try:
        return resolve_device(text)
    except UserError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_device_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--device",
        type=device,
        default="auto",
        metavar="{" + ",".join(DEVICES) + "}",
        help="where envs, filter, policy and training run (default auto: cuda when torch sees a GPU, else cpu)",
    )
