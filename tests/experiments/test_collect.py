"""`beacon collect`: recorded datasets round-trip, reproduce byte for byte, feed every row, and fail clearly."""

import json

import pytest
import torch

import beacon_rl.experiments.collect as collect_module
from beacon_rl.cli import main
from beacon_rl.data.dataset_store import DatasetError, load_dataset
from beacon_rl.data.row_dataset import RowDataset, load_row_dataset
from beacon_rl.envs.latched_door import LatchedDoorConfig
from beacon_rl.experiments.collect import collect
from beacon_rl.tasks import DOOR_ROWS, STALK_ROWS, door, get_row, parse_k

PARTICLES = 16
# Table 1 input sizes (docs/design.md): gripper 4 + contact 1 + belief
STALK_SIZES = {
    "init_estimate": 11,
    "belief_k1": 32,
    "beacon": 32,
    "beacon_world": 32,
    "belief_transformer": 5,
    "privileged": 11,
    "privileged_on_init_estimate": 11,
    "beacon_paper_likelihood": 32,
}


def _door(path, seed=0, episodes=6, envs=3, **kw):
    return collect("door", "belief", episodes, seed, path, envs=envs, progress=False, **kw)


def test_door_round_trip_and_manifest(door_dataset):
    path, manifest = door_dataset
    steps, loaded = load_dataset(path)
    assert loaded == manifest
    assert (manifest["domain"], manifest["demonstrator"], manifest["source"], manifest["seed"]) == (
        "door",
        "belief",
        "scripted",
        0,
    )
    assert manifest["episodes"] == 6 and manifest["episodes_run"] == 6 + manifest["discarded"]
    assert manifest["keys"]["belief"] == {"shape": [24], "dtype": "float32"}
    assert manifest["keys"]["truth/thresholds"]["shape"] == [2]
    assert steps.shape[0] == manifest["steps"] and steps["episode"].unique().tolist() == list(range(6))


def test_each_stored_episode_is_one_whole_first_episode(door_dataset):
    steps, _ = load_dataset(door_dataset[0])
    for e in range(6):
        ep = steps[steps["episode"] == e]
        n = ep.shape[0]
        assert ep["step"].tolist() == list(range(n))
        # the env's own step counter: starts at a reset (1 after the first step) and never restarts
        assert ep["next", "metrics", "steps"][:, 0].tolist() == list(range(1, n + 1))
        assert ep["next", "done"][:, 0].tolist() == [False] * (n - 1) + [True]
        assert bool(ep["next", "metrics", "success"][-1])
        assert (ep["truth", "thresholds"] == ep["truth", "thresholds"][0]).all()  # one door per episode


def test_windows_never_cross_episodes(door_dataset):
    steps, manifest = load_dataset(door_dataset[0])
    ds = RowDataset(steps, manifest, "episode-ids", observation_keys=["episode"], obs_horizon=3, pred_horizon=5)
    sample = ds[torch.arange(len(ds))]
    episode = steps["episode"].float()
    assert (sample["observation"][..., 0] == episode[:, None]).all()
    starts = steps["step"] == 0
    assert (sample["observation"][starts] == sample["observation"][starts][:, :1]).all()  # first obs repeated
    last = torch.cat((episode[1:] != episode[:-1], torch.tensor([True])))
    assert (sample["action"][last] == steps["action"][last][:, None]).all()  # last action repeated


def test_same_seed_same_bytes_other_seed_other_bytes(door_dataset, tmp_path):
    _, manifest = door_dataset
    again = _door(tmp_path / "again")
    other = _door(tmp_path / "other", seed=1)
    assert again["checksum"] == manifest["checksum"]
    assert other["checksum"] != manifest["checksum"]


def test_every_door_row_reads_its_observation_size(door_dataset):
    for row in DOOR_ROWS:
        ds = load_row_dataset(door_dataset[0], get_row(row))
        sample = ds[torch.tensor([0, len(ds) - 1])]
        assert sample["observation"].shape == (2, 2, door.observation_size(row)), row
        assert sample["action"].shape == (2, 4, 5)


def test_every_stalk_row_reads_its_observation_size(stalk_dataset):
    path, manifest = stalk_dataset
    assert manifest["k"] == "0:1" and manifest["particles"] == PARTICLES
    assert set(STALK_SIZES) == set(STALK_ROWS)
    for row in STALK_ROWS:
        ds = load_row_dataset(path, get_row(row))
        sample = ds[torch.tensor([0, len(ds) - 1])]
        assert sample["observation"].shape == (2, 2, STALK_SIZES[row]), row
        assert sample["action"].shape == (2, 4, 4)
        for key in get_row(row).window_keys:
            assert sample[key].shape[:3] == (2, 2, PARTICLES)
    steps, _ = load_dataset(path)
    k = steps["prior", "k"][:, 0]
    assert ((k >= 0) & (k <= 1)).all() and k.unique().numel() > 1  # one k per episode, drawn from [0, 1]


def test_failed_episodes_are_discarded_and_counted(tmp_path, monkeypatch):
    # 70 steps is too short for some doors (the expert needs ~90 on average): some episodes fail
    monkeypatch.setattr(collect_module, "env_config", lambda domain, k=None: LatchedDoorConfig(max_steps=70))
    kept = _door(tmp_path / "kept", episodes=8, envs=8)
    steps, _ = load_dataset(tmp_path / "kept")
    last = steps[torch.cat((steps["episode"][1:] != steps["episode"][:-1], torch.tensor([True])))]
    assert kept["episodes"] == 8 and last["next", "metrics", "success"].all()
    assert kept["discarded"] > 0 and kept["episodes_run"] == 8 + kept["discarded"]
    assert kept["expert"]["success_rate"] == pytest.approx(8 / kept["episodes_run"])

    every = _door(tmp_path / "all", episodes=8, envs=8, keep_failed=True)
    steps, _ = load_dataset(tmp_path / "all")
    last = steps[torch.cat((steps["episode"][1:] != steps["episode"][:-1], torch.tensor([True])))]
    assert every["discarded"] == 0 and every["episodes_run"] == 8
    assert int((~last["next", "metrics", "success"]).sum()) == round(8 * (1 - every["expert"]["success_rate"])) > 0


def test_cli_prints_the_expert_statistics(tmp_path, capsys):
    out = tmp_path / "cli"
    assert (
        main(
            [
                "collect",
                "--domain",
                "door",
                "--demonstrator",
                "belief",
                "--episodes",
                "2",
                "--envs",
                "2",
                "--seed",
                "3",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    printed = captured.out
    assert "door/belief: success 100.0% over 2 episodes" in printed and "mean n_grasp" in printed
    assert "ep/s" not in captured.err  # --no-progress: no bar
    assert json.loads((out / "manifest.json").read_text())["episodes"] == 2


def test_bad_requests_fail_before_running(tmp_path, door_dataset):
    with pytest.raises(ValueError, match="no demonstrator 'privileged' for domain 'door'"):
        collect("door", "privileged", 2, 0, tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="k .* is a stalk setting"):
        collect("door", "belief", 2, 0, tmp_path / "x", k="0:1", progress=False)
    with pytest.raises(ValueError, match="range LO:HI"):
        parse_k("0:half", "stalk")
    with pytest.raises(ValueError, match="already holds a dataset; pass --overwrite"):
        _door(door_dataset[0])
    assert parse_k("0:1", "stalk") == (0.0, 1.0) and parse_k("0.5", "stalk") == 0.5


def test_broken_datasets_give_clear_errors(tmp_path):
    path = tmp_path / "d"
    _door(path, episodes=2, envs=2)
    with pytest.raises(DatasetError, match="belongs to the stalk domain"):
        load_row_dataset(path, get_row("beacon"))
    with pytest.raises(DatasetError, match="does not exist"):
        load_row_dataset(tmp_path / "missing", get_row("PTHB"))
    memmap = path / "storage" / "belief.memmap"
    data = bytearray(memmap.read_bytes())
    data[5] ^= 0xFF
    memmap.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="checksum"):
        load_row_dataset(path, get_row("PTHB"))
    memmap.write_bytes(bytes(data[:-4]))
    with pytest.raises(DatasetError, match="truncated or corrupted: storage/belief.memmap"):
        load_row_dataset(path, get_row("PTHB"))
    manifest = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**manifest, "format": "other"}))
    with pytest.raises(DatasetError, match="has format 'other'"):
        load_row_dataset(path, get_row("PTHB"))
    (path / "manifest.json").unlink()
    with pytest.raises(DatasetError, match="no manifest.json"):
        load_row_dataset(path, get_row("PTHB"))


def test_every_registered_demonstrator_builds_for_its_domain():
    from beacon_rl.tasks import env_config, get_task, make_demonstrator

    stalk, door = get_task("stalk"), get_task("door")
    assert sorted(stalk.demonstrators) == ["belief", "belief_markov", "belief_untimed", "privileged"]
    assert sorted(door.demonstrators) == ["belief", "oracle"]
    for task in (stalk, door):
        for name in task.demonstrators:
            policy = make_demonstrator(task.name, name, env_config(task.name), seed=0)
            assert "action" in policy.out_keys, (task.name, name)
