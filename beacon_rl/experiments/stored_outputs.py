"""A reproduction stage's output kept on disk, so a rerun reads it back instead of computing it again.

A full reproduction's evaluations are most of its two hours; without this, a run interrupted near its
end (or continued with a stage added) evaluated every row again. The file holds the output and the
key it was computed under (the stage's settings and a digest of each checkpoint it read): a rerun
whose key differs (another preset, a retrained checkpoint) computes it again. The outputs are
TensorDict episodes, tensors, dicts, lists and numbers; they are stored as plain tensors and
containers, read back with torch.load(weights_only=True): nothing is unpickled.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from beacon_rl.experiments.evaluate import Evaluation
from beacon_rl.tasks import RowSpec

FORMAT_VERSION = 1
_TENSORDICT, _EVALUATION = "__tensordict__", "__evaluation__"


def file_digest(path: Path) -> str:
    """sha256 of a file's bytes (a checkpoint a stage read)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def describe(value):
    """A stage setting as it goes into a key: the same in every process (a row by its name, a function by its
    name, not its address)."""
    if isinstance(value, RowSpec):
        return value.name
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: describe(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): describe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [describe(v) for v in value]
    if callable(value):
        return f"{value.__module__}.{getattr(value, '__qualname__', type(value).__qualname__)}"
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def encode(value):
    """`value` as tensors, numbers, strings and containers of them."""
    if isinstance(value, Evaluation):
        return {_EVALUATION: encode(dataclasses.asdict(value))}
    if isinstance(value, TensorDictBase):
        return {_TENSORDICT: {"batch_size": list(value.batch_size), "data": value.to_dict()}}
    if isinstance(value, dict):
        return {k: encode(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [encode(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def decode(value):
    """The inverse of encode (tuples come back as lists, Paths as strings)."""
    if isinstance(value, dict):
        if _EVALUATION in value:
            return Evaluation(**decode(value[_EVALUATION]))
        if _TENSORDICT in value:
            entry = value[_TENSORDICT]
            return TensorDict(entry["data"], batch_size=entry["batch_size"])
        return {k: decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode(v) for v in value]
    return value


def stored_output(path: Path, key: dict, compute: Callable[[], object]):
    """The output kept in `path` when it was computed under `key`; else compute(), kept there (written
    through a hidden name and renamed, so a killed write leaves nothing that reads as finished)."""
    key = {"format_version": FORMAT_VERSION, **key}
    if path.is_file():
        kept = torch.load(path, weights_only=True)
        if kept.get("key") == key:
            return decode(kept["output"])
    output = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    torch.save({"key": key, "output": encode(output)}, partial)
    os.replace(partial, path)
    return output
