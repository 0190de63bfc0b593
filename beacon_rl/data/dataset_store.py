"""On-disk demonstration datasets: a TorchRL replay buffer on memmap storage plus a manifest.

A dataset folder holds `manifest.json` and the dumped `TensorDictReplayBuffer` (its
`storage/*.memmap` files and JSON metadata). Every step is one row of the buffer; `"episode"`
numbers the episodes 0..E-1 in order and `"step"` counts steps within each. The manifest records
what is needed to trust the folder on load: format version, domain, demonstrator, seed, k,
counts, the key shapes and a checksum of the stored bytes.

Where each step comes from (format version 2): `"round"` is the data-aggregation round that recorded
its episode (0: the demonstrations; r >= 1: round r of `beacon dagger`) and `"source"` is SOURCES's
code of who acted (DEMONSTRATION: the demonstrator, "action" is what it did, up to DART noise;
RELABELLED: the learner acted and "action" is the label the demonstrator gave, "executed_action"
what ran). The manifest's "rounds" counts the episodes and steps of each (round, source), computed
from those keys at every write. Version 1 folders (no such keys: demonstrations only) still load,
as round 0 demonstrations.

Datasets are shared, so loading one never runs code: `load_dataset` reads the raw memmap files
the manifest lists (no unpickling, no TensorDict.load_memmap, which unpickles non-tensor leaves)
and refuses, naming the cause, any entry a dataset does not hold: a link, a file that is not a
regular file (a FIFO would block the reader), a memmap the manifest does not list, or the
`prefetch.pkl` pickle that TorchRL's `dumps` writes (removed before a dataset is swapped in). A
folder is only ever replaced when it holds a dataset and nothing else.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import math
import os
import re
import secrets
import shutil
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from beacon_rl.files import UserError, check_output_folder, to_json

FORMAT = "beacon_rl.demos"
FORMAT_VERSION = 2
READ_VERSIONS = (1, 2)  # version 1: no "round" / "source" keys (every step a round-0 demonstration)
SOURCES = {"demonstration": 0, "relabelled": 1}  # the per-step "source" codes
DEMONSTRATION, RELABELLED = SOURCES["demonstration"], SOURCES["relabelled"]
_PROVENANCE = ("round", "source")  # the per-step keys of version 2
MANIFEST = "manifest.json"
TORCHRL_PICKLE = "prefetch.pkl"  # written by TorchRL's ReplayBuffer.dumps; never read, never kept
_TOP_FILES = {MANIFEST, "buffer_metadata.json", "writer/metadata.json", "storage/storage_metadata.json"}
_INDEX = "storage/index.memmap"  # TorchRL's, not a key of the manifest
_MANIFEST_FIELDS = {"format": str, "format_version": int, "episodes": int, "steps": int, "keys": dict, "checksum": str}
_SUMMED = ("discarded", "successful", "failed")  # episode counts that add up over appends
_KEY_PART = re.compile(r"[A-Za-z0-9_]+")
DTYPES = {
    name: getattr(torch, name)
    for name in ("float16", "bfloat16", "float32", "float64", "uint8", "int8", "int16", "int32", "int64", "bool")
}


class DatasetError(UserError):
    """A dataset folder that is missing, truncated, corrupted or of another format."""


def _key_name(key) -> str:
    return key if isinstance(key, str) else "/".join(key)


def _key_shapes(td: TensorDictBase) -> dict[str, dict]:
    return {
        _key_name(k): {"shape": list(v.shape[1:]), "dtype": str(v.dtype).removeprefix("torch.")}
        for k, v in sorted(td.items(include_nested=True, leaves_only=True), key=lambda kv: _key_name(kv[0]))
        if _key_name(k) != "index"
    }


def _key_path(folder: Path, name: str) -> Path:
    return folder / "storage" / f"{name}.memmap"


def _storage_checksum(folder: Path, names) -> str:
    """sha256 of the memmap files of the keys `names` (their paths and bytes, in path order)."""
    digest = hashlib.sha256()
    for path in sorted(_key_path(folder, name) for name in names):
        digest.update(str(path.relative_to(folder)).encode())
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                digest.update(block)
    return digest.hexdigest()


def _is_dataset_file(rel: str) -> bool:
    """A file a dataset folder holds: the manifest, TorchRL's JSON metadata, memmap storage."""
    if rel in _TOP_FILES:
        return True
    if not rel.startswith("storage/"):
        return False
    name = rel.rsplit("/", 1)[-1]
    return name == "meta.json" or name.endswith(".memmap")


def foreign_files(folder: Path, manifest: dict) -> list[str]:
    """The entries of `folder` a dataset with this manifest does not hold, each with its cause when
    the name alone does not say it (a link, not a regular file, a memmap the manifest does not list)."""
    listed = {_key_path(folder, name).relative_to(folder).as_posix() for name in manifest["keys"]} | {_INDEX}
    found = []
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder).as_posix()
        if path.is_symlink():
            found.append(f"{rel} (a symbolic link)")
        elif path.is_dir():
            if rel not in ("storage", "writer") and not rel.startswith("storage/"):
                found.append(rel)
        elif not _is_dataset_file(rel):
            found.append(rel)
        elif not path.is_file():
            found.append(f"{rel} (not a regular file)")
        elif rel.endswith(".memmap") and rel not in listed:
            found.append(f"{rel} (not in the manifest)")
    return found


def is_dataset_folder(folder: str | os.PathLike) -> bool:
    """Whether `folder` holds a dataset of ours and nothing else (so it may be replaced)."""
    try:
        manifest = read_manifest(folder)
    except DatasetError:
        return False
    return not foreign_files(Path(folder), manifest)


def _key_files(folder: Path, manifest: dict) -> dict[str, tuple[Path, torch.dtype, list[int]]]:
    """name -> (memmap path, dtype, per-step shape) of every key the manifest lists, names and dtypes checked."""
    files = {}
    for name, meta in manifest["keys"].items():
        parts = name.split("/")
        shape = meta.get("shape") if isinstance(meta, dict) else None
        dtype = DTYPES.get(meta.get("dtype")) if isinstance(meta, dict) else None
        if not all(_KEY_PART.fullmatch(p) for p in parts) or dtype is None:
            raise DatasetError(f"{folder / MANIFEST}: key {name!r} has an invalid name or dtype ({meta!r})")
        if not isinstance(shape, list) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape
        ):
            raise DatasetError(f"{folder / MANIFEST}: key {name!r} has an invalid shape {shape!r}")
        files[name] = (_key_path(folder, name), dtype, shape)
    numbering = ("episode", "step", *(_PROVENANCE if manifest["format_version"] >= 2 else ()))
    for name in numbering:  # the numbering (and provenance) every reader relies on
        if manifest["keys"].get(name) != {"shape": [], "dtype": "int64"}:
            raise DatasetError(
                f"{folder / MANIFEST}: key {name!r} must be one int64 per step, got {manifest['keys'].get(name)!r}"
            )
    return files


def _check_sizes(folder: Path, manifest: dict) -> None:
    """Each key's memmap file must hold exactly `steps` rows of its recorded shape."""
    for path, dtype, shape in _key_files(folder, manifest).values():
        if not path.is_file():
            raise DatasetError(f"{folder} is truncated: {path.relative_to(folder)} is missing")
        itemsize = torch.empty((), dtype=dtype).element_size()
        expected = manifest["steps"] * itemsize * math.prod(shape)  # Python ints: no overflow
        if path.stat().st_size != expected:
            raise DatasetError(
                f"{folder} is truncated or corrupted: {path.relative_to(folder)} has "
                f"{path.stat().st_size} bytes, {expected} expected for {manifest['steps']} steps"
            )


def concat_episodes(episodes: list[TensorDictBase], first_episode: int = 0) -> TensorDictBase:
    """Stack episodes ([T_i] each) into one [sum T_i] TensorDict with "episode" and "step" keys, and "round"
    and "source" where an episode lacks them (round 0, DEMONSTRATION: a recorded demonstration)."""
    if not episodes:
        raise DatasetError("no episodes to write")
    parts = []
    for i, ep in enumerate(episodes):
        ep = ep.clone(False)
        n = ep.shape[0]
        ep["episode"] = torch.full((n,), first_episode + i, dtype=torch.int64)
        ep["step"] = torch.arange(n, dtype=torch.int64)
        for name in _PROVENANCE:
            if name not in ep.keys():
                ep[name] = torch.zeros(n, dtype=torch.int64)
        parts.append(ep)
    return torch.cat(parts, 0)


def round_counts(steps: TensorDictBase) -> list[dict]:
    """Per round (ascending): its episodes and its steps of each source, from the per-step keys."""
    rounds, source, episode = steps.get("round"), steps.get("source"), steps.get("episode")
    counts = []
    for r in torch.unique(rounds).tolist():
        mine = rounds == r
        entry = {"round": int(r), "episodes": int(torch.unique(episode[mine]).numel())}
        entry.update({f"{name}_steps": int((mine & (source == code)).sum()) for name, code in SOURCES.items()})
        counts.append(entry)
    return counts


def check_dataset_output(folder: str | os.PathLike, replace: bool = False, option: str = "--out") -> Path:
    """Refuse, before any work, a dataset destination that is a file, unwritable, holds files that are
    not a dataset of ours, or holds a dataset and `replace` is False."""
    folder = check_output_folder(folder, is_dataset_folder, "dataset", option)
    if (folder / MANIFEST).exists() and not replace:
        raise DatasetError(f"{folder} already holds a dataset; pass --overwrite to replace it")
    return folder


def destination_state(folder: str | os.PathLike) -> tuple[int, int] | None:
    """What `folder` is now (its device and inode; None: absent). A folder is only replaced by a swap, so a
    writer that finds another state at its own swap knows another process wrote there meanwhile."""
    try:
        st = os.stat(folder)
    except FileNotFoundError:
        return None
    return st.st_dev, st.st_ino


@contextlib.contextmanager
def _locked(directory: Path):
    """An exclusive flock on `directory` (released on close), so two swaps beside each other do not interleave."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _new_sibling(folder: Path, tag: str) -> Path:
    """A new empty folder FOLDER.tag-XXXXXXXX beside `folder`, made under the user's umask (mkdtemp's is 0700)."""
    while True:
        path = folder.with_name(f"{folder.name}.{tag}-{secrets.token_hex(4)}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue


def _check_free_space(folder: Path, steps: TensorDictBase) -> None:
    """Refuse a write the disk cannot hold: memmap writes to a full disk end the process with SIGBUS."""
    needed = sum(v.numel() * v.element_size() for v in steps.values(True, True)) + 8 * steps.shape[0] + (1 << 20)
    free = shutil.disk_usage(folder.parent).free
    if free < needed:
        raise DatasetError(
            f"not enough space for {folder}: {needed / 2**20:.1f} MiB needed, {free / 2**20:.1f} MiB free "
            f"in {folder.parent} (nothing was changed)"
        )


@contextlib.contextmanager
def _quiet_torchrl():
    """TorchRL logs an INFO line for every storage it initializes; a dataset write is not worth one."""
    log = logging.getLogger("torchrl")
    level = log.level
    log.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        log.setLevel(level)


_NOW = object()  # write_dataset's `seen` default: the destination as write_dataset finds it


def write_dataset(
    folder: str | os.PathLike, episodes: list[TensorDictBase], info: dict, append: bool = False, seen=_NOW
) -> dict:
    """Write (or append) episodes to a dataset folder and return its manifest.

    `info` holds the descriptive fields (domain, demonstrator, seed, k, source, ...). With
    `append`, the existing steps are kept and the new episodes numbered after them (the counts
    of _SUMMED add up), so a teleop session that crashes loses no episode written before. The folder is written beside
    its destination under a fresh name, then swapped in: an interrupted write (Ctrl-C included)
    leaves the previous dataset as it was, and so does a write that fails (a full disk: refused
    beforehand when the free space is short). Only a new or empty folder, or one holding a dataset
    of ours and nothing else, is ever replaced, and only if it is still what it was when the caller
    checked it (`seen`, from `destination_state`; default: when this call starts): a dataset another
    process wrote meanwhile is kept and this write refused.
    """
    folder = check_output_folder(folder, is_dataset_folder, "dataset")
    seen = destination_state(folder) if seen is _NOW else seen
    old, old_manifest = None, None
    if append and (folder / MANIFEST).exists():
        old, old_manifest = load_dataset(folder)
    first = 0 if old is None else old_manifest["episodes"]
    steps = concat_episodes(episodes, first)
    if old is not None:
        old = old.to_tensordict()
        if set(old.keys(True, True)) != set(steps.keys(True, True)):
            raise DatasetError(f"{folder}: the new episodes have other keys than the stored ones")
        changed = [_key_name(k) for k, v in steps.items(True, True) if v.dtype != old.get(k).dtype]
        if changed:
            raise DatasetError(f"{folder}: the new episodes store {', '.join(changed)} with other dtypes")
        steps = torch.cat([old, steps], 0)
    folder.parent.mkdir(parents=True, exist_ok=True)
    _check_free_space(folder, steps)
    partial = _new_sibling(folder, "partial")
    retired = None
    try:
        with _quiet_torchrl():
            # auto_cleanup=False: the scratch storage is anonymous memory, and TorchRL's clean-up would install
            # process-wide SIGINT / SIGTERM handlers (a Ctrl-C after the write then killed the process silently)
            storage = LazyMemmapStorage(steps.shape[0], auto_cleanup=False)
            buffer = TensorDictReplayBuffer(storage=storage, batch_size=1)
            buffer.extend(steps)
            buffer.dumps(partial)
        (partial / TORCHRL_PICKLE).unlink(missing_ok=True)  # nothing a dataset needs lives in a pickle
        keys = _key_shapes(steps)
        manifest = {
            **(old_manifest or {}),
            **info,
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "rounds": round_counts(steps),
            "episodes": int(steps["episode"].max()) + 1,
            "steps": int(steps.shape[0]),
            "keys": keys,
            "checksum": _storage_checksum(partial, keys),
        }
        for count in _SUMMED if old_manifest is not None else ():
            if count in old_manifest or count in info:
                manifest[count] = old_manifest.get(count, 0) + info.get(count, 0)
        (partial / MANIFEST).write_text(to_json(manifest, sort_keys=True))
        with _locked(folder.parent):
            if destination_state(folder) != seen:
                raise DatasetError(
                    f"{folder} was written by another process while this one ran; it is kept and these "
                    "episodes are not stored (run again with another --out)"
                )
            if folder.exists():
                retired = _new_sibling(folder, "old")
                os.replace(folder, retired)  # onto the fresh empty folder
            os.replace(partial, folder)
    except BaseException as err:
        if retired is not None and not folder.exists():
            os.replace(retired, folder)  # put the previous dataset back
        shutil.rmtree(partial, ignore_errors=True)
        if isinstance(err, OSError):
            raise DatasetError(f"cannot write {folder}: {err.strerror or err} (nothing was changed)") from err
        raise
    finally:
        if retired is not None and retired.exists():
            shutil.rmtree(retired)
    return manifest


def read_manifest(folder: str | os.PathLike) -> dict:
    """The manifest of a dataset folder, checked for existence, format and the fields loading needs."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise DatasetError(f"{folder} is a file, not a dataset folder")
    if not folder.is_dir():
        raise DatasetError(f"dataset folder {folder} does not exist")
    path = folder / MANIFEST
    if not path.is_file():
        raise DatasetError(f"{folder} has no {MANIFEST}: not a beacon_rl dataset (write one with `beacon collect`)")
    try:
        manifest = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path} is not valid JSON ({err})") from err
    except RecursionError as err:
        raise DatasetError(f"{path} nests its JSON too deeply to be a manifest") from err
    if not isinstance(manifest, dict):
        raise DatasetError(f"{path} holds a JSON {type(manifest).__name__}, not a manifest object")
    if manifest.get("format") != FORMAT or manifest.get("format_version") not in READ_VERSIONS:
        raise DatasetError(
            f"{path} has format {manifest.get('format')!r} version {manifest.get('format_version')!r}; "
            f"this beacon_rl reads {FORMAT!r} versions {', '.join(map(str, READ_VERSIONS))}"
        )
    wrong = [
        f"{field} ({kind.__name__})"
        for field, kind in _MANIFEST_FIELDS.items()
        if not isinstance(manifest.get(field), kind) or isinstance(manifest.get(field), bool)
    ]
    if wrong:
        raise DatasetError(f"{path} lacks or mistypes the field(s) {', '.join(wrong)}")
    if manifest["steps"] < 1 or manifest["episodes"] < 1:
        raise DatasetError(f"{path} records {manifest['episodes']} episodes of {manifest['steps']} steps: no data")
    return manifest


def load_dataset(folder: str | os.PathLike, verify: bool = True) -> tuple[TensorDictBase, dict]:
    """All steps of a dataset as a memory-mapped [steps] TensorDict, and its manifest.

    Reads only the manifest and the raw memmap files it lists; nothing is unpickled. Raises
    DatasetError naming the problem when the folder is missing, of another format, holds files a
    dataset does not (pickles included), is truncated (fewer steps or keys than the manifest
    says) or corrupted (checksum).
    """
    folder = Path(folder)
    manifest = read_manifest(folder)
    foreign = foreign_files(folder, manifest)
    if foreign:
        raise DatasetError(
            f"{folder} holds file(s) a beacon_rl dataset does not: {', '.join(foreign)}; "
            "refusing to load it (a dataset is manifest.json, JSON metadata and storage/*.memmap)"
        )
    if not (folder / "storage").is_dir():
        raise DatasetError(f"{folder} has a manifest but no storage/ folder: the buffer is missing")
    _check_sizes(folder, manifest)
    if verify and _storage_checksum(folder, manifest["keys"]) != manifest["checksum"]:
        raise DatasetError(f"{folder}: stored data does not match the manifest checksum (corrupted or modified)")
    steps = TensorDict(batch_size=[manifest["steps"]])
    for name, (path, dtype, shape) in _key_files(folder, manifest).items():
        steps.set(tuple(name.split("/")), MemoryMappedTensor.from_filename(path, dtype, [manifest["steps"], *shape]))
    if manifest["format_version"] == 1:  # demonstrations only: every step of round 0, the demonstrator's
        for name in _PROVENANCE:
            steps.set(name, torch.zeros(manifest["steps"], dtype=torch.int64))
    _check_numbering(folder, steps, manifest)
    return steps, manifest


def _check_numbering(folder: Path, steps: TensorDictBase, manifest: dict) -> None:
    """ "episode" numbers the episodes 0..E-1 in order, "step" counts 0, 1, ... within each, and E is the
    manifest's count: windows and splits by episode rely on it."""
    episode, step = steps.get("episode"), steps.get("step")
    gaps = episode[1:] - episode[:-1]
    if int(episode[0]) != 0 or bool(((gaps != 0) & (gaps != 1)).any()):
        raise DatasetError(f"{folder}: the episode ids do not number the episodes 0, 1, ... in order")
    first, _ = episode_bounds(episode)
    if not torch.equal(step, torch.arange(episode.shape[0]) - first):
        raise DatasetError(f"{folder}: the step ids do not count 0, 1, ... within each episode")
    if int(episode[-1]) + 1 != manifest["episodes"]:
        raise DatasetError(
            f"{folder}: the manifest records {manifest['episodes']} episodes, the steps hold {int(episode[-1]) + 1}"
        )
    rounds, source = steps.get("round"), steps.get("source")
    if bool((rounds < 0).any()) or not torch.equal(rounds, rounds[first]):
        raise DatasetError(f"{folder}: the round ids are negative or change within an episode")
    if not bool(torch.isin(source, torch.tensor(list(SOURCES.values()))).all()):
        raise DatasetError(f"{folder}: a step's source is none of {SOURCES}")


def episode_bounds(episode: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each step of a flat [S] episode-id tensor, the first and last step index of its episode."""
    new = torch.ones_like(episode, dtype=torch.bool)
    new[1:] = episode[1:] != episode[:-1]
    starts_at = torch.nonzero(new).squeeze(-1)
    ends_at = torch.cat([starts_at[1:] - 1, torch.tensor([episode.shape[0] - 1])])
    seg = torch.cumsum(new.long(), 0) - 1
    return starts_at[seg], ends_at[seg]


__all__ = [
    "DEMONSTRATION",
    "DatasetError",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "RELABELLED",
    "SOURCES",
    "check_dataset_output",
    "concat_episodes",
    "destination_state",
    "episode_bounds",
    "is_dataset_folder",
    "load_dataset",
    "read_manifest",
    "round_counts",
    "write_dataset",
]
