"""Loading a shared dataset or checkpoint never runs code; broken manifests are DatasetErrors naming the file."""

import builtins
import hashlib
import json
import os
import pickle
import re
import signal
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from beacon_rl import cli
from beacon_rl.data.dataset_store import FORMAT, FORMAT_VERSION, DatasetError, load_dataset, write_dataset
from beacon_rl.trainers.checkpoint import FORMAT as CHECKPOINT_FORMAT
from beacon_rl.trainers.checkpoint import read_checkpoint

PRETRAINED = Path(cli.__file__).resolve().parents[1] / "pretrained" / "beacon_world_stalk.pt"


class Payload:
    """Unpickling this creates the file `marker` (builtins.open in write mode): proof that code ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return builtins.open, (self.marker, "w")


def _dataset(folder):
    episode = TensorDict({"obs": torch.zeros(4, 2), ("particles", "states"): torch.ones(4, 3, 6)}, [4])
    write_dataset(folder, [episode], {"domain": "stalk", "source": "scripted"})
    return folder


def test_the_writer_leaves_no_pickle(tmp_path):
    folder = _dataset(tmp_path / "d")
    assert not [p for p in folder.rglob("*") if p.suffix in (".pkl", ".pickle", ".pt")]


def test_a_crafted_dataset_never_runs_its_payload(tmp_path, capsys):
    """Every file a loader could unpickle carries a payload; the real entry point loads the folder."""
    folder = _dataset(tmp_path / "d")
    marker = tmp_path / "pwned"
    # TorchRL's ReplayBuffer.loads unpickles prefetch.pkl; tensordict's load_memmap, a level's other.pickle
    for name in ("prefetch.pkl", "storage/other.pickle", "storage/particles/other.pickle"):
        (folder / name).write_bytes(pickle.dumps(Payload(marker)))
    argv = ["train", "--data", str(folder), "--row", "beacon", "--out", str(tmp_path / "run"), "--steps", "1"]
    try:
        code = cli.main(argv)
    finally:
        assert not marker.exists(), "loading the dataset ran its payload"
    err = capsys.readouterr().err
    assert code == 2
    assert "storage/other.pickle" in err and "refusing to load it" in err and err.count("\n") == 1
    assert not marker.exists()
    # TorchRL's prefetch.pkl alone is refused too (README: unknown files are refused), never opened
    for name in ("storage/other.pickle", "storage/particles/other.pickle"):
        (folder / name).unlink()
    with pytest.raises(DatasetError, match="prefetch.pkl"):
        load_dataset(folder)
    (folder / "prefetch.pkl").unlink()
    steps, _ = load_dataset(folder)
    assert steps["particles", "states"].shape == (4, 3, 6) and not marker.exists()


def test_unknown_files_and_links_are_refused(tmp_path):
    folder = _dataset(tmp_path / "d")
    (folder / "extra.pickle").write_bytes(b"x")
    with pytest.raises(DatasetError, match="extra.pickle"):
        load_dataset(folder)
    (folder / "extra.pickle").unlink()
    (folder / "storage" / "obs.memmap").rename(tmp_path / "elsewhere.memmap")
    (folder / "storage" / "obs.memmap").symlink_to(tmp_path / "elsewhere.memmap")
    with pytest.raises(DatasetError, match=r"storage/obs.memmap \(a symbolic link\)"):
        load_dataset(folder)


def _hung(signum, frame):
    raise AssertionError("loading the dataset blocked on the FIFO")


def test_a_fifo_or_an_unlisted_memmap_is_refused_unopened(tmp_path):
    """`mkfifo storage/zz.memmap` made `beacon train` hang for ever: the checksum opened every *.memmap."""
    folder = _dataset(tmp_path / "d")
    os.mkfifo(folder / "storage" / "zz.memmap")
    previous = signal.signal(signal.SIGALRM, _hung)
    signal.alarm(20)
    try:
        with pytest.raises(DatasetError, match=r"storage/zz.memmap \(not a regular file\)"):
            load_dataset(folder)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    (folder / "storage" / "zz.memmap").unlink()
    (folder / "storage" / "zz.memmap").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"storage/zz.memmap \(not in the manifest\)"):
        load_dataset(folder)


def test_a_manifest_cannot_point_outside_the_folder(tmp_path):
    folder = _dataset(tmp_path / "d")
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["keys"]["../../secret"] = {"shape": [], "dtype": "uint8"}
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="invalid name"):
        load_dataset(folder)


@pytest.mark.parametrize(
    "content, cause",
    [
        (bytes(range(256)) * 4, "is not valid JSON"),
        (b"[1, 2, 3]", "holds a JSON list, not a manifest object"),
        (json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION}).encode(), "lacks or mistypes the field"),
        (json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, "episodes": 1, "steps": "4", "keys": {},
                     "checksum": ""}).encode(), r"field\(s\) steps \(int\)"),
    ],
)  # fmt: skip
def test_bad_manifests_are_dataset_errors_naming_the_file(tmp_path, content, cause):
    folder = _dataset(tmp_path / "d")
    (folder / "manifest.json").write_bytes(content)
    with pytest.raises(DatasetError, match=cause) as err:
        load_dataset(folder)
    assert str(folder / "manifest.json") in str(err.value)


def test_a_crafted_checkpoint_never_runs_its_payload(tmp_path, capsys):
    marker = tmp_path / "pwned"
    torch.save({"format": CHECKPOINT_FORMAT, "format_version": 1, "row": Payload(marker)}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        read_checkpoint(tmp_path / "evil.pt")
    assert cli.main(["eval", "--checkpoint", str(tmp_path / "evil.pt"), "--out", str(tmp_path / "e")]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err and not marker.exists()


def _rewrite(folder, edit_manifest=None, **columns):
    """Replace the stored values of int64 columns and edit the manifest, with a checksum that matches:
    what a crafted (or buggy) writer could hand over."""
    for name, values in columns.items():
        (folder / "storage" / f"{name}.memmap").write_bytes(torch.tensor(values, dtype=torch.int64).numpy().tobytes())
    manifest = json.loads((folder / "manifest.json").read_text())
    (edit_manifest or (lambda m: None))(manifest)
    digest = hashlib.sha256()  # the manifest's checksum: the key files' paths and bytes, in path order
    for path in sorted(folder / "storage" / f"{key}.memmap" for key in manifest["keys"]):
        digest.update(str(path.relative_to(folder)).encode() + path.read_bytes())
    manifest["checksum"] = digest.hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _set(path, value):
    def edit(manifest):
        *parents, last = path
        target = manifest
        for part in parents:
            target = target[part]
        target[last] = value

    return edit


def _zero_width(manifest):
    """Every key [steps, ..., 0] and 10**12 steps: every file holds the 0 bytes it should."""
    manifest["steps"] = 10**12
    for meta in manifest["keys"].values():
        meta["shape"] = [*meta["shape"], 0]


@pytest.mark.parametrize(
    "edit, columns, cause",
    [
        (_set(("keys", "obs", "shape"), [2**32, 2**32]), {}, f"obs.memmap has 32 bytes, {4 * 4 * 2**64} expected"),
        (_set(("keys", "obs", "shape"), [2**63]), {}, f"obs.memmap has 32 bytes, {4 * 4 * 2**63} expected"),
        (_zero_width, {}, "key 'episode' must be one int64 per step, got {'dtype': 'int64', 'shape': [0]}"),
        (_set(("steps",), 0), {}, "records 1 episodes of 0 steps: no data"),
        (_set(("keys", "episode", "dtype"), "float64"), {}, "key 'episode' must be one int64 per step"),
        (None, {"episode": [-7, -7, -7, -7]}, "episode ids do not number the episodes 0, 1, ... in order"),
        (None, {"episode": [0, 0, 10**12, 10**12]}, "episode ids do not number the episodes 0, 1, ... in order"),
        (None, {"step": [-3, -2, -1, 0]}, "step ids do not count 0, 1, ... within each episode"),
        (_set(("episodes",), 1000), {}, "the manifest records 1000 episodes, the steps hold 1"),
        (None, {"source": [0, 0, 7, 0]}, "a step's source is none of"),
        (None, {"round": [0, 1, 1, 1]}, "the round ids are negative or change within an episode"),
        (None, {"round": [-1, -1, -1, -1]}, "the round ids are negative or change within an episode"),
        (_set(("keys", "round", "dtype"), "float64"), {}, "key 'round' must be one int64 per step"),
    ],
)  # fmt: skip
def test_impossible_shapes_counts_and_numbering_are_refused(tmp_path, edit, columns, cause):
    """Each of these gave a traceback (an overflow, an empty batch) or trained as if nothing were wrong."""
    folder = _dataset(tmp_path / "d")
    if edit is _zero_width:
        for path in (folder / "storage").rglob("*.memmap"):
            path.write_bytes(b"")
    _rewrite(folder, edit, **columns)
    with pytest.raises(DatasetError, match=re.escape(cause)):
        load_dataset(folder)


def test_a_deeply_nested_manifest_is_a_dataset_error(tmp_path):
    folder = _dataset(tmp_path / "d")
    (folder / "manifest.json").write_text("[" * 200000 + "]" * 200000)
    with pytest.raises(DatasetError, match="nests its JSON too deeply"):
        load_dataset(folder)


def test_nan_actions_are_refused_before_training(tmp_path, capsys):
    from beacon_rl.data.row_dataset import RowDataset

    episode = TensorDict({"obs": torch.zeros(4, 2), "action": torch.full((4, 2), float("nan"))}, [4])
    write_dataset(tmp_path / "d", [episode], {"domain": "stalk"})
    steps, manifest = load_dataset(tmp_path / "d")
    with pytest.raises(DatasetError, match="action keys of row 'test' hold NaN or infinite values"):
        RowDataset(steps, manifest, "test", ["obs"])


@pytest.mark.parametrize(
    "state, cause",
    [
        ({"format": CHECKPOINT_FORMAT, "format_version": 1}, "lacks or mistypes the checkpoint field(s) row (str)"),
        ({**read_checkpoint(PRETRAINED), "row": ["beacon"]}, "lacks or mistypes the checkpoint field(s) row (str)"),
    ],
)
def test_checkpoints_missing_or_mistyping_fields_are_one_line_errors(tmp_path, capsys, state, cause):
    torch.save(state, tmp_path / "c.pt")
    assert cli.main(["eval", "--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert cause in err and err.count("\n") == 1 and "Traceback" not in err
