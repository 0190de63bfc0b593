"""`beacon reproduce` end to end on the tiny preset: every row trained and evaluated, results written."""

import dataclasses
import json

import pytest

from beacon_rl.cli import build_parser
from beacon_rl.cli.reproduce import preset_from_args
from beacon_rl.data.dataset_store import read_manifest
from beacon_rl.experiments import reproduce as reproduce_module
from beacon_rl.experiments.reproduce import PRESETS, collect_demos, dagger_rows, preset_rows, publish_videos, reproduce
from beacon_rl.tasks import ROWS
from beacon_rl.tasks.door import METRIC_NAMES as DOOR_METRICS
from beacon_rl.tasks.stalk import METRIC_NAMES as STALK_METRICS

DEMONSTRATOR_KEYS = ("demonstrator_success_rate", "demonstrator_success_ci95", "demonstrator_episodes")
DAGGER_KEYS = ("seeds", "rounds", "episodes_per_round", "steps_per_round", "labels", "minutes", "of_demonstrator")
DAGGER_KEYS += ("vs_bc",)


@pytest.mark.slow
@pytest.mark.parametrize("domain, seeds", [("stalk", 1), ("door", 2)])  # the pooling over seeds on the cheaper domain
def test_tiny_reproduction_writes_every_row_and_the_schema(tmp_path, domain, seeds):
    tiny = dataclasses.replace(PRESETS["tiny"], seeds=seeds)
    reproduce(domain, tmp_path, tiny, seed=0, logger="csv", preset_name="tiny", progress=False)
    results = json.loads((tmp_path / "results.json").read_text())
    rows, metric_keys = preset_rows(domain, tiny), (STALK_METRICS if domain == "stalk" else DOOR_METRICS)
    assert results["domain"] == domain and list(results["rows"]) == list(rows)
    dagger = dagger_rows(domain, tiny)
    assert dagger == (("beacon",) if domain == "stalk" else ("PTHB", "PTHBO", "PTHO"))
    for name in rows:
        m = results["rows"][name]
        assert tuple(m) == (
            *metric_keys,
            "seeds",
            "demonstrator",
            *DEMONSTRATOR_KEYS,
            *(("dagger",) if name in dagger else ()),
        )
        assert [e["seed"] for e in m["seeds"]] == list(range(tiny.seeds))
        assert m["episodes"] == sum(e["episodes"] for e in m["seeds"]) == tiny.seeds * tiny.episodes  # pooled
        pooled = sum(e["success_rate"] * e["episodes"] for e in m["seeds"]) / m["episodes"]
        assert m["success_rate"] == pytest.approx(pooled)
        assert m["demonstrator_episodes"] == tiny.episodes and 0 <= m["demonstrator_success_rate"] <= 1
        for s in range(tiny.seeds):  # one logger run per row and seed, in the reproduction's folder
            assert (tmp_path / "logs" / f"{name}_seed{s}").is_dir()
            if ROWS[name].trained_as is None:
                log = json.loads((tmp_path / "rows" / name / f"seed{s}" / "train" / "selection.json").read_text())
                assert [c["step"] for c in log["candidates"]] == [1, 2]
    for name in dagger:  # DAgger from each seed's selected checkpoint, on the row's test episodes
        d = results["rows"][name]["dagger"]
        bc_metrics = [
            k for k in results["rows"][name] if not k.startswith("demonstrator") and k not in ("seeds", "dagger")
        ]
        assert list(d) == bc_metrics + list(DAGGER_KEYS) and d["rounds"] == tiny.dagger.rounds  # as a row, and more
        assert d["episodes"] == tiny.seeds * tiny.episodes and d["vs_bc"]["episodes"] == d["episodes"]
        assert [e["seed"] for e in d["seeds"]] == list(range(tiny.seeds)) and d["labels"] == sum(
            e["labels"] for e in d["seeds"]
        )
        for e in d["seeds"]:
            assert e["labels"] > 0 and e["minutes"] > 0 and e["validation_success_rate"] is not None
            log = json.loads((tmp_path / "rows" / name / f"seed{e['seed']}" / "dagger" / "dagger.json").read_text())
            assert log["checkpoint"].endswith("selected.pt") and len(log["rounds"]) == tiny.dagger.rounds
    table = (tmp_path / "results.md").read_text()
    assert "## DAgger" in table
    for name in rows:
        assert ROWS[name].label in table and f"n={tiny.seeds * tiny.episodes}" in table
        assert f"({ROWS[name].paper['SR']})" in table  # the paper's figure beside ours
    protocols = ["rows", "rows_at_k1"] if domain == "stalk" else ["rows"]
    assert results["test_k"] == ("0:1" if domain == "stalk" else None)
    for protocol in protocols:  # every row at every protocol, on the same episodes: paired comparisons
        assert list(results[protocol]) == list(rows)
        assert all(len(m["success_per_episode"]) == m["episodes"] for m in results[protocol].values())
    pairs = ("beacon_vs_belief_k1", "beacon_vs_init_estimate") if domain == "stalk" else ("PTHB_vs_PTH", "PTHB_vs_P")
    assert list(results["paired"]) == list(pairs)
    for by_protocol in results["paired"].values():
        assert list(by_protocol) == protocols
        assert all(d["episodes"] == tiny.seeds * tiny.episodes for d in by_protocol.values())
    assert "## Paired comparisons" in table
    if domain == "stalk":
        assert list(results) == ["domain", "test_k", "rows", "rows_at_k1", "paired", "ablation", "entropy"]
        assert all((tmp_path / "logs" / f"{name}_k1_seed0").is_dir() for name in rows)
        assert "SR at k = 1" in table
        assert list(results["ablation"]) == ["0.1", "0.5", "1.0"]
        for entry in results["ablation"].values():
            assert list(entry) == ["steps_mean", "contacts_mean", "episodes", "seeds"]
        assert list(results["entropy"]) == ["beacon_final_mean", "billiard_final_mean"]
        assert (tmp_path / "ablation.png").stat().st_size > 0 and (tmp_path / "entropy.png").stat().st_size > 0
    else:
        assert list(results) == ["domain", "test_k", "rows", "paired"]
        assert (tmp_path / "door_belief.png").stat().st_size > 0
    assert any((tmp_path / "videos").glob("*.gif"))


@pytest.mark.slow
def test_a_rerun_reads_every_evaluation_back(tmp_path, monkeypatch):
    tiny = PRESETS["tiny"]
    first = reproduce("door", tmp_path, tiny, seed=0, logger="none", progress=False)

    def evaluated_again(*args, **kwargs):
        raise AssertionError("a finished evaluation ran again")

    monkeypatch.setattr(reproduce_module, "evaluate_policy", evaluated_again)
    monkeypatch.setattr(reproduce_module, "run_first_episodes", evaluated_again)
    assert reproduce("door", tmp_path, tiny, seed=0, logger="none", progress=False) == first


def test_reproduce_options_are_checked(tmp_path):
    import argparse

    options = dict(quick=True, episodes=None, steps=None, envs=None, stalk_demonstrator=None)
    with pytest.raises(SystemExit):  # counts are checked when parsed
        build_parser().parse_args(["reproduce", "--domain", "stalk", "--out", str(tmp_path), "--demos", "0"])
    name, preset = preset_from_args(argparse.Namespace(demos=3, **options))
    assert name == "quick+overrides" and preset.demos == 3 and preset.training == PRESETS["quick"].training
    assert preset.stalk_demonstrator == "belief_untimed"
    _, steps = preset_from_args(argparse.Namespace(demos=None, **{**options, "steps": 7}))
    assert steps.training == {**PRESETS["quick"].training, "steps": 7}
    _, markov = preset_from_args(argparse.Namespace(demos=None, **{**options, "stalk_demonstrator": "belief_markov"}))
    assert markov.stalk_demonstrator == "belief_markov"
    with pytest.raises(ValueError, match="unknown domain"):
        reproduce("kitchen", tmp_path, PRESETS["tiny"])


def test_the_stalk_demonstrator_option_records_the_belief_sets_only(tmp_path):
    preset = dataclasses.replace(PRESETS["tiny"], stalk_demonstrator="belief_markov")
    folders = collect_demos("stalk", tmp_path, preset, seed=0, progress=False)
    who = {name: read_manifest(folder)["demonstrator"] for name, folder in folders.items()}
    assert who == {
        "stalk_belief_mixed": "belief_markov",
        "stalk_belief_k1": "belief_markov",
        "stalk_privileged": "privileged",
    }


def test_an_evaluation_without_videos_leaves_the_rows_partial_gif_folder_alone(tmp_path):
    writing = tmp_path / ".beacon.partial"  # the row's evaluation that draws its GIFs, running beside this one
    writing.mkdir()
    (writing / "beacon_episode0.gif").write_bytes(b"GIF89a")
    assert publish_videos(ROWS["beacon"], [], tmp_path, config=None) == []
    assert (writing / "beacon_episode0.gif").exists()
