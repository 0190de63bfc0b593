"""Dataset folders: round trip, padding of windows at episode ends, clear errors for broken folders."""

import hashlib
import json
import logging
import os
import stat

import pytest
import torch
from tensordict import TensorDict

from beacon_rl.data.dataset_store import (
    DEMONSTRATION,
    RELABELLED,
    DatasetError,
    destination_state,
    load_dataset,
    read_manifest,
    write_dataset,
)
from beacon_rl.data.row_dataset import RowDataset


def _episode(length, offset):
    t = torch.arange(length, dtype=torch.float32) + offset
    return TensorDict(
        {
            "obs": torch.stack([t, -t], -1),
            "contact": torch.full((length, 1), -1, dtype=torch.int64),
            "action": t[:, None].repeat(1, 2),
            ("particles", "states"): t[:, None, None].expand(length, 3, 6).clone(),
        },
        [length],
    )


INFO = {"domain": "stalk", "demonstrator": "synthetic", "seed": 0, "k": "1.0", "discarded": 0}


def test_round_trip_and_manifest(tmp_path):
    manifest = write_dataset(tmp_path / "d", [_episode(3, 0), _episode(5, 100)], INFO)
    steps, loaded = load_dataset(tmp_path / "d")
    assert loaded == manifest and manifest["episodes"] == 2 and manifest["steps"] == 8
    assert manifest["keys"]["particles/states"] == {"shape": [3, 6], "dtype": "float32"}
    assert steps["episode"].tolist() == [0, 0, 0, 1, 1, 1, 1, 1]
    assert steps["step"].tolist() == [0, 1, 2, 0, 1, 2, 3, 4]
    assert torch.equal(steps["obs"][3], torch.tensor([100.0, -100.0]))


def test_same_episodes_give_byte_identical_storage(tmp_path):
    a = write_dataset(tmp_path / "a", [_episode(4, 0)], INFO)
    b = write_dataset(tmp_path / "b", [_episode(4, 0)], INFO)
    assert a["checksum"] == b["checksum"]


def test_append_keeps_earlier_episodes(tmp_path):
    write_dataset(tmp_path / "d", [_episode(3, 0)], {**INFO, "discarded": 1})
    manifest = write_dataset(tmp_path / "d", [_episode(2, 50)], {**INFO, "discarded": 2}, append=True)
    steps, _ = load_dataset(tmp_path / "d")
    assert manifest["episodes"] == 2 and manifest["discarded"] == 3
    assert steps["episode"].tolist() == [0, 0, 0, 1, 1]
    assert not (tmp_path / "d.partial").exists() and not (tmp_path / "d.old").exists()


def test_each_step_says_its_round_and_source_and_the_manifest_counts_them(tmp_path):
    """Demonstrations are round 0 by default; a relabelled episode of round 1 keeps its per-step sources."""
    write_dataset(tmp_path / "d", [_episode(3, 0)], INFO)
    relabelled = _episode(4, 10)
    relabelled["round"] = torch.ones(4, dtype=torch.int64)
    relabelled["source"] = torch.tensor([DEMONSTRATION, RELABELLED, RELABELLED, DEMONSTRATION])
    manifest = write_dataset(tmp_path / "d", [relabelled], INFO, append=True)
    steps, _ = load_dataset(tmp_path / "d")
    assert steps["round"].tolist() == [0, 0, 0, 1, 1, 1, 1]
    assert steps["source"].tolist() == [0, 0, 0, 0, 1, 1, 0]
    assert manifest["format_version"] == 2 and manifest["rounds"] == [
        {"round": 0, "episodes": 1, "demonstration_steps": 3, "relabelled_steps": 0},
        {"round": 1, "episodes": 1, "demonstration_steps": 2, "relabelled_steps": 2},
    ]


def _as_version_1(folder):
    """Rewrite a dataset as format version 1 wrote it: no round or source keys, the checksum without them."""
    manifest = json.loads((folder / "manifest.json").read_text())
    for name in ("round", "source"):
        (folder / "storage" / f"{name}.memmap").unlink()
        del manifest["keys"][name]
    del manifest["rounds"]
    manifest["format_version"] = 1
    digest = hashlib.sha256()
    for path in sorted(folder / "storage" / f"{key}.memmap" for key in manifest["keys"]):
        digest.update(str(path.relative_to(folder)).encode() + path.read_bytes())
    manifest["checksum"] = digest.hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


def test_a_version_1_dataset_loads_as_round_0_demonstrations_and_appends_as_version_2(tmp_path):
    write_dataset(tmp_path / "d", [_episode(3, 0), _episode(2, 5)], INFO)
    _as_version_1(tmp_path / "d")
    steps, manifest = load_dataset(tmp_path / "d")
    assert manifest["format_version"] == 1 and "rounds" not in manifest  # the manifest as stored
    assert steps["round"].tolist() == [0] * 5 and steps["source"].tolist() == [DEMONSTRATION] * 5
    appended = write_dataset(tmp_path / "d", [_episode(1, 9)], INFO, append=True)
    assert appended["format_version"] == 2 and appended["rounds"][0]["demonstration_steps"] == 6
    assert load_dataset(tmp_path / "d")[0]["obs"][:, 0].tolist() == [0.0, 1.0, 2.0, 5.0, 6.0, 9.0]


def test_appending_a_key_of_another_dtype_is_refused(tmp_path):
    write_dataset(tmp_path / "d", [_episode(3, 0)], INFO)
    other = _episode(2, 0)
    other["contact"] = other["contact"].float()
    with pytest.raises(DatasetError, match="store contact with other dtypes"):
        write_dataset(tmp_path / "d", [other], INFO, append=True)


def test_missing_folder_and_manifest(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no manifest.json"):
        load_dataset(tmp_path / "empty")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DatasetError, match="afile is a file, not a dataset folder"):
        load_dataset(tmp_path / "afile")


def test_wrong_format_version(tmp_path):
    write_dataset(tmp_path / "d", [_episode(3, 0)], INFO)
    path = tmp_path / "d" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["format_version"] = 99
    path.write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="version 99"):
        read_manifest(tmp_path / "d")


def test_corrupted_and_truncated_storage(tmp_path):
    write_dataset(tmp_path / "d", [_episode(6, 0)], INFO)
    memmap = tmp_path / "d" / "storage" / "obs.memmap"
    data = bytearray(memmap.read_bytes())
    data[0] ^= 0xFF
    memmap.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="checksum"):
        load_dataset(tmp_path / "d")
    memmap.write_bytes(bytes(data[:8]))
    with pytest.raises(DatasetError, match="truncated"):
        load_dataset(tmp_path / "d", verify=False)


def test_windows_pad_and_never_cross_episodes(tmp_path):
    write_dataset(tmp_path / "d", [_episode(3, 0), _episode(5, 100)], INFO)
    steps, manifest = load_dataset(tmp_path / "d")
    ds = RowDataset(steps, manifest, "test", ["obs", "contact"], [("particles", "states")], 2, 4)
    assert len(ds) == 8 and ds.observation_dim == 3 and ds.action_dim == 2
    s = ds[torch.tensor([0, 2, 3, 7])]
    # episode start: the first observation repeated
    assert s["observation"][0, :, 0].tolist() == [0.0, 0.0]
    assert s["observation"][2, :, 0].tolist() == [100.0, 100.0]
    # episode end: the last action repeated, never the next episode's
    assert s["action"][1, :, 0].tolist() == [2.0, 2.0, 2.0, 2.0]
    assert s["action"][3, :, 0].tolist() == [104.0, 104.0, 104.0, 104.0]
    assert s["action"][2, :, 0].tolist() == [100.0, 101.0, 102.0, 103.0]
    assert s["particles", "states"].shape == (4, 2, 3, 6)
    assert s["particles", "states"][3, :, 0, 0].tolist() == [103.0, 104.0]


def test_row_needs_its_keys(tmp_path):
    write_dataset(tmp_path / "d", [_episode(3, 0)], INFO)
    steps, manifest = load_dataset(tmp_path / "d")
    with pytest.raises(DatasetError, match="belief"):
        RowDataset(steps, manifest, "beacon", ["obs", "belief"])


def test_a_dataset_folder_gets_the_users_umask(tmp_path):
    """Every collect made its folder drwx------ (tempfile.mkdtemp's mode)."""
    umask = os.umask(0o027)
    try:
        write_dataset(tmp_path / "d", [_episode(3, 0)], INFO)
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o750


def test_a_write_that_another_one_overtook_is_refused(tmp_path):
    seen = destination_state(tmp_path / "d")  # absent when this writer checked it
    write_dataset(tmp_path / "d", [_episode(3, 0)], INFO)  # another writer, meanwhile
    with pytest.raises(DatasetError, match="written by another process"):
        write_dataset(tmp_path / "d", [_episode(5, 0)], INFO, seen=seen)
    assert load_dataset(tmp_path / "d")[1]["steps"] == 3 and [p.name for p in tmp_path.iterdir()] == ["d"]


def test_writing_a_dataset_logs_nothing(tmp_path):
    """TorchRL logged a coloured "Initialized LazyMemmapStorage" line on every collect (its handler
    writes to the stdout it found at import, so the record itself is what the test watches)."""
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    torchrl_log = logging.getLogger("torchrl")
    torchrl_log.addHandler(handler)
    try:
        write_dataset(tmp_path / "d", [_episode(3, 0)], INFO)
    finally:
        torchrl_log.removeHandler(handler)
    assert [r.getMessage() for r in records] == []
