"""What every command shares about files: user errors, strict JSON, output folders checked before work.

`UserError` marks a mistake in what the user gave (an argument, a file, a mismatch): the CLI
reports it in one line and exits 2, while any other exception is a bug and keeps its traceback.
Every JSON the project writes goes through `write_json`: strict JSON (a NaN or an infinity, such
as the best validation loss of a run that never validated, is written as null), replaced
atomically. `check_output_folder` runs before a command computes anything, so a bad --out fails
at once and a folder holding someone else's files is never written into or replaced.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any


class UserError(ValueError):
    """A bad argument, file or combination of settings: reported as one line, not a traceback."""


def strict(value: Any) -> Any:
    """`value` with every non-finite float replaced by None and tuples by lists (JSON's data model)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict(v) for v in value]
    return value


def to_json(value: Any, indent: int | None = 2, sort_keys: bool = False) -> str:
    """Strict JSON text of `value` (see `strict`); anything else JSON cannot hold raises."""
    return json.dumps(strict(value), indent=indent, sort_keys=sort_keys, allow_nan=False)


@contextlib.contextmanager
def replacing(path: str | os.PathLike):
    """Yield PATH.tmp to write; when the block ends it replaces `path` (so a reader never sees half a file),
    or, when the block fails, it is removed. An OSError (a full disk, a read-only mount) becomes a UserError
    naming `path`: the user's environment, not a bug."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError):
            raise UserError(f"cannot write {path}: {err.strerror or err}") from err
        raise


def write_json(path: str | os.PathLike, value: Any, sort_keys: bool = False) -> Path:
    """Write strict JSON to `path` through `replacing`."""
    text = to_json(value, sort_keys=sort_keys)
    with replacing(path) as tmp:
        tmp.write_text(text + "\n")
    return Path(path)


def _nearest_existing(path: Path) -> Path:
    while not path.exists():
        path = path.parent
    return path


def check_output_folder(
    out: str | os.PathLike, is_ours: Callable[[Path], bool], what: str, option: str = "--out"
) -> Path:
    """Refuse, before any work, an output folder that cannot be written or is not ours to write.

    `out` may be new, empty, or a folder `is_ours` recognises (a dataset or run of ours, named
    `what` in the message); a file, the working directory or one above it, a folder holding other
    files, or a place without write permission raise UserError. Returns `out` as a Path.
    """
    out = Path(out)
    resolved = out.resolve()
    if resolved == Path.cwd() or resolved in Path.cwd().parents:
        raise UserError(f"{option} {out} is the working directory or one above it; name a new folder for the {what}")
    if out.exists() and not out.is_dir():
        raise UserError(f"{option} {out} is a file, not a folder; name a new folder for the {what}")
    if out.is_dir() and any(out.iterdir()) and not is_ours(out):
        raise UserError(
            f"{option} {out} holds files that are not a beacon_rl {what}; choose a new or empty folder "
            "(nothing was changed)"
        )
    place = _nearest_existing(resolved)
    if not place.is_dir():
        raise UserError(f"{option} {out} cannot be created: {place} is a file")
    if not os.access(place, os.W_OK | os.X_OK):
        raise UserError(f"{option} {out} cannot be written: no write permission on {place}")
    try:  # permissions can lie (read-only mounts): try a real write
        with tempfile.TemporaryFile(dir=place):
            pass
    except OSError as err:
        raise UserError(f"{option} {out} cannot be written: {err.strerror} in {place}") from err
    return out


def holds_json(name: str, *keys: str) -> Callable[[Path], bool]:
    """is_ours for `check_output_folder`: the folder has a JSON object file `name` with these keys."""

    def check(folder: Path) -> bool:
        try:
            data = json.loads((folder / name).read_text())
        except (OSError, ValueError):
            return False
        return isinstance(data, dict) and all(k in data for k in keys)

    return check


def holds_only(patterns: Iterable[str], marker: tuple[str, str] | None = None) -> Callable[[Path], bool]:
    """is_ours for `check_output_folder`: every file below the folder is one we write, i.e. its path
    relative to the folder matches one of `patterns` (fnmatch: * also crosses /), and with `marker`
    (name, format) the JSON file `name` says {"format": format}. A sub-folder holding that marker is
    checked the same way (a run's eval/ folder), so a user's file anywhere in the tree makes it not ours."""
    patterns = tuple(patterns)

    def marked(folder: Path) -> bool:
        try:
            data = json.loads((folder / marker[0]).read_text())
        except (OSError, ValueError):
            return False
        return isinstance(data, dict) and data.get("format") == marker[1]

    def check(folder: Path) -> bool:
        if marker is not None and not marked(folder):
            return False
        for root, dirs, files in os.walk(folder):
            root = Path(root)
            for sub in [d for d in dirs if marker is not None and marked(root / d)]:
                dirs.remove(sub)  # a nested folder of ours, checked on its own
                if not check(root / sub):
                    return False
            links = [d for d in dirs if (root / d).is_symlink()]  # os.walk does not enter them
            for name in files + links:
                rel = (root / name).relative_to(folder).as_posix()
                if not any(fnmatch.fnmatchcase(rel, pattern) for pattern in patterns):
                    return False
        return True

    return check
