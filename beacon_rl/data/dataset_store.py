"""On-disk demonstration datasets: a TorchRL replay buffer on memmap storage plus a manifest.

A dataset folder holds `manifest.json` and the dumped `TensorDictReplayBuffer` (its
`storage/*.memmap` files). Every step is one row of the buffer; `"episode"` numbers the
episodes 0..E-1 in order and `"step"` counts steps within each. The manifest records what
is needed to trust the folder on load: format version, domain, demonstrator, seed, k,
counts, the key shapes and a checksum of the stored bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

FORMAT = "beacon_rl.demos"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"


class DatasetError(ValueError):
    """A dataset folder that is missing, truncated, corrupted or of another format."""


def _key_name(key) -> str:
    return key if isinstance(key, str) else "/".join(key)


def _key_shapes(td: TensorDictBase) -> dict[str, dict]:
    return {
        _key_name(k): {"shape": list(v.shape[1:]), "dtype": str(v.dtype).removeprefix("torch.")}
        for k, v in sorted(td.items(include_nested=True, leaves_only=True), key=lambda kv: _key_name(kv[0]))
        if _key_name(k) != "index"
    }


def _storage_checksum(folder: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted((folder / "storage").rglob("*.memmap")):
        if path.name == "index.memmap":
            continue
        digest.update(str(path.relative_to(folder)).encode())
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                digest.update(block)
    return digest.hexdigest()


def _check_sizes(folder: Path, manifest: dict) -> None:
    """Each key's memmap file must hold exactly `steps` rows of its recorded shape."""
    for name, meta in manifest["keys"].items():
        path = folder / "storage" / f"{name}.memmap"
        if not path.exists():
            raise DatasetError(f"{folder} is truncated: {path.relative_to(folder)} is missing")
        itemsize = torch.empty((), dtype=getattr(torch, meta["dtype"])).element_size()
        expected = manifest["steps"] * itemsize * int(torch.tensor(meta["shape"]).prod())
        if path.stat().st_size != expected:
            raise DatasetError(
                f"{folder} is truncated or corrupted: {path.relative_to(folder)} has "
                f"{path.stat().st_size} bytes, {expected} expected for {manifest['steps']} steps"
            )


def concat_episodes(episodes: list[TensorDictBase], first_episode: int = 0) -> TensorDictBase:
    """Stack episodes ([T_i] each) into one [sum T_i] TensorDict with "episode" and "step" keys."""
    if not episodes:
        raise DatasetError("no episodes to write")
    parts = []
    for i, ep in enumerate(episodes):
        ep = ep.clone(False)
        n = ep.shape[0]
        ep["episode"] = torch.full((n,), first_episode + i, dtype=torch.int64)
        ep["step"] = torch.arange(n, dtype=torch.int64)
        parts.append(ep)
    return torch.cat(parts, 0)


def write_dataset(folder: str | os.PathLike, episodes: list[TensorDictBase], info: dict, append: bool = False) -> dict:
    """Write (or append) episodes to a dataset folder and return its manifest.

    `info` holds the descriptive fields (domain, demonstrator, seed, k, source, ...). With
    `append`, the existing steps are kept and the new episodes numbered after them, so a
    teleop session that crashes loses no episode written before.
    """
    folder = Path(folder)
    old, old_manifest = None, None
    if append and (folder / MANIFEST).exists():
        old, old_manifest = load_dataset(folder)
    first = 0 if old is None else old_manifest["episodes"]
    steps = concat_episodes(episodes, first)
    if old is not None:
        old = old.exclude("index").to_tensordict()
        if set(old.keys(True, True)) != set(steps.keys(True, True)):
            raise DatasetError(f"{folder}: the new episodes have other keys than the stored ones")
        steps = torch.cat([old, steps], 0)
    # write beside the folder, then swap it in: an interrupted write leaves the old dataset intact
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(steps.shape[0]), batch_size=1)
    buffer.extend(steps)
    buffer.dumps(partial)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **(old_manifest or {}),
        **info,
        "episodes": int(steps["episode"].max()) + 1,
        "steps": int(steps.shape[0]),
        "keys": _key_shapes(steps),
        "checksum": _storage_checksum(partial),
    }
    if old_manifest is not None:
        manifest["discarded"] = old_manifest.get("discarded", 0) + info.get("discarded", 0)
    (partial / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    if folder.exists():
        retired = folder.with_name(folder.name + ".old")
        shutil.rmtree(retired, ignore_errors=True)
        folder.rename(retired)
        partial.rename(folder)
        shutil.rmtree(retired)
    else:
        folder.parent.mkdir(parents=True, exist_ok=True)
        partial.rename(folder)
    return manifest


def read_manifest(folder: str | os.PathLike) -> dict:
    """The manifest of a dataset folder, checked for existence and format."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"dataset folder {folder} does not exist")
    path = folder / MANIFEST
    if not path.exists():
        raise DatasetError(f"{folder} has no {MANIFEST}: not a beacon_rl dataset (write one with `beacon collect`)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path} is not valid JSON ({err})") from err
    if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"{path} has format {manifest.get('format')!r} version {manifest.get('format_version')!r}; "
            f"this beacon_rl reads {FORMAT!r} version {FORMAT_VERSION}"
        )
    return manifest


def load_dataset(folder: str | os.PathLike, verify: bool = True) -> tuple[TensorDictBase, dict]:
    """All steps of a dataset as a memory-mapped [steps] TensorDict, and its manifest.

    Raises DatasetError naming the problem when the folder is missing, of another format,
    truncated (fewer steps or keys than the manifest says) or corrupted (checksum).
    """
    folder = Path(folder)
    manifest = read_manifest(folder)
    if not (folder / "storage").is_dir():
        raise DatasetError(f"{folder} has a manifest but no storage/ folder: the buffer is missing")
    _check_sizes(folder, manifest)
    if verify and _storage_checksum(folder) != manifest["checksum"]:
        raise DatasetError(f"{folder}: stored data does not match the manifest checksum (corrupted or modified)")
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(manifest["steps"]), batch_size=1)
    try:
        buffer.loads(folder)
        steps = buffer[:]
    except Exception as err:  # torchrl raises several types for broken files
        raise DatasetError(f"{folder}: the replay buffer cannot be read ({type(err).__name__}: {err})") from err
    if steps.shape[0] != manifest["steps"]:
        raise DatasetError(f"{folder} is truncated: {steps.shape[0]} steps stored, manifest says {manifest['steps']}")
    stored = _key_shapes(steps)
    if stored != manifest["keys"]:
        missing = sorted(set(manifest["keys"]) - set(stored))
        raise DatasetError(f"{folder}: stored keys/shapes differ from the manifest (missing: {missing})")
    return steps, manifest


def episode_bounds(episode: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each step of a flat [S] episode-id tensor, the first and last step index of its episode."""
    new = torch.ones_like(episode, dtype=torch.bool)
    new[1:] = episode[1:] != episode[:-1]
    starts_at = torch.nonzero(new).squeeze(-1)
    ends_at = torch.cat([starts_at[1:] - 1, torch.tensor([episode.shape[0] - 1])])
    seg = torch.cumsum(new.long(), 0) - 1
    return starts_at[seg], ends_at[seg]


__all__ = [
    "DatasetError",
    "FORMAT",
    "FORMAT_VERSION",
    "concat_episodes",
    "episode_bounds",
    "load_dataset",
    "read_manifest",
    "write_dataset",
]
