"""Loading a shared dataset or checkpoint never runs code; broken manifests are DatasetErrors naming the file."""

import builtins
import json
import pickle

import pytest
import torch
from tensordict import TensorDict

from beacon_rl import cli
from beacon_rl.data.dataset_store import FORMAT, FORMAT_VERSION, DatasetError, load_dataset, write_dataset
from beacon_rl.trainers.checkpoint import FORMAT as CHECKPOINT_FORMAT
from beacon_rl.trainers.checkpoint import read_checkpoint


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
    # the legacy prefetch.pkl alone (older folders hold one) is never opened: the folder loads
    for name in ("storage/other.pickle", "storage/particles/other.pickle"):
        (folder / name).unlink()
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
    with pytest.raises(DatasetError, match="storage/obs.memmap"):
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
