"""`beacon reproduce --backend ray`: the local backend's stages as Ray tasks, the same results, faults."""

import json
import os
import sys
from pathlib import Path

import ray

from beacon_rl.cli import main
from beacon_rl.experiments.ray_backend import RayBackend, check_reachable, progress_line
from beacon_rl.experiments.reproduce import PRESETS, Stage, reproduce, run_in_order

HERE = Path(__file__).parent


def _stage(name, kind="eval", fn=None, inputs=None, **kwargs):
    return Stage(name, kind, fn, kwargs, Path(f"{name}.log"), inputs or {})


def test_a_stage_takes_the_outputs_it_names_in_order():
    joined = _stage("c", fn=lambda x, ys, z: (x, ys, z), inputs={"x": "a", "ys": ("b", "a")}, z=3)
    assert joined.needs() == ["a", "b", "a"]
    assert joined.run([1, 2, 1]) == (1, [2, 1], 3)
    stages = [_stage("a", fn=lambda: 1), _stage("b", fn=lambda a: a + 1, inputs={"a": "a"}), joined]
    assert run_in_order(stages) == {"a": 1, "b": 2, "c": (1, [2, 1], 3)}


def test_the_progress_line_counts_done_running_and_pending_per_kind():
    kinds = {"d1": "demos", "d2": "demos", "t1": "train", "t2": "train", "t3": "train", "e1": "eval"}
    stages = [_stage(name, kind) for name, kind in kinds.items()]
    line = progress_line(stages, done={"d1", "d2", "t1"}, started={"d1", "d2", "t1", "t2", "e1"}, elapsed=12.4)
    assert line == (
        "[ray 12 s] demos 2 done, 0 running, 0 pending | train 1 done, 1 running, 1 pending"
        " | eval 0 done, 1 running, 0 pending"
    )


def test_backend_ray_without_ray_installed_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` meets on the plain install
    out = tmp_path / "run"
    assert main(["reproduce", "--domain", "door", "--out", str(out), "--backend", "ray"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'beacon_rl[ray]'" in err
    assert not out.exists()  # refused before any work
    assert main(["reproduce", "--domain", "door", "--out", str(out), "--address", "auto"]) == 2
    assert "--address only apply with --backend ray" in capsys.readouterr().err


def test_an_address_where_nothing_listens_is_a_one_line_error_before_any_work(tmp_path, capsys):
    import socket

    with socket.socket() as probe:  # a port that was free a moment ago: nothing listens on it now
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    out = tmp_path / "run"
    argv = ["reproduce", "--domain", "door", "--out", str(out), "--backend", "ray", "--address", f"127.0.0.1:{port}"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--address 127.0.0.1:{port}: nothing answers there" in err
    assert not out.exists()
    assert main([*argv[:-1], "no-port"]) == 2
    assert "--address must be auto or HOST:PORT, got 'no-port'" in capsys.readouterr().err
    with socket.socket() as head:  # something listening passes the check
        head.bind(("127.0.0.1", 0))
        head.listen()
        check_reachable(f"127.0.0.1:{head.getsockname()[1]}")


def _timeless(results: dict) -> dict:
    """results.json without the DAgger entries' minutes (a wall time), which are checked to be there."""
    results = json.loads(json.dumps(results))
    for entry in (m["dagger"] for m in results["rows"].values() if "dagger" in m):
        assert entry.pop("minutes") == sum(seed.pop("minutes") for seed in entry["seeds"]) > 0
    return results


def _timeless_table(markdown: str) -> str:
    """results.md without the DAgger table's last column (its minutes)."""
    head, dagger = markdown.split("## DAgger")
    return head + "\n".join(line.rsplit("|", 2)[0] for line in dagger.splitlines())


def _files(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_ray_backend_survives_a_killed_worker_writes_the_local_results_and_reuses_a_finished_run(tmp_path, capsys):
    marker = tmp_path / "killed"  # the worker_process_setup_hook kills the first training to fit twice, once
    env = {"OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE), "BEACON_TEST_KILL_MARKER": str(marker)}
    hook = "ray_worker_faults.kill_once_mid_training"
    ray.init(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": env, "worker_process_setup_hook": hook})
    try:  # the local reference runs while two workers start (and import beacon_rl) on the other core
        warming = [ray.remote(lambda: os.getpid()).remote() for _ in range(2)]  # noqa: F841
        tiny = PRESETS["tiny"]
        local = reproduce("door", tmp_path / "local", tiny, preset_name="tiny", progress=False)
        out = tmp_path / "ray"
        results = reproduce("door", out, tiny, preset_name="tiny", progress=False, backend=RayBackend(poll_s=1))
        assert marker.exists()  # a worker died mid-training
        assert results == json.loads((out / "results.json").read_text())
        assert _timeless(results) == _timeless(local)  # the same but for how long DAgger took
        ray_md, local_md = ((folder / "results.md").read_text() for folder in (out, tmp_path / "local"))
        assert _timeless_table(ray_md) == _timeless_table(local_md)
        last_progress = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[ray")][-1]
        assert last_progress.endswith(
            "demos 2 done, 0 running, 0 pending | train 8 done, 0 running, 0 pending"
            " | eval 10 done, 0 running, 0 pending | rows 8 done, 0 running, 0 pending"
        )  # train: 5 rows and 3 DAgger runs; eval: theirs and 2 demonstrators; rows: 5 rows and 3 DAgger entries
        logs = {p.stem: p.read_text() for p in (out / "logs").glob("*.log")}
        assert len(logs) == 2 + 8 + 10 + 8
        assert all(
            [line for line in text.splitlines() if line.startswith("--- ")][-1].endswith(": done")
            for text in logs.values()
        )
        retried = [name for name, text in logs.items() if text.count("attempt started") == 2]
        assert len(retried) == 1 and retried[0].startswith("train_")
        assert all(text.count("attempt started") == 1 for name, text in logs.items() if name not in retried)
        row = retried[0].removeprefix("train_").removesuffix("_seed0")
        selection = json.loads((out / "rows" / row / "seed0" / "train" / "selection.json").read_text())
        assert [c["step"] for c in selection["candidates"]] == [1, 2]  # resumed: each candidate validated once
        for name in local["rows"]:  # each (row, seed)'s logger run, in the reproduction's logs
            assert (out / "logs" / f"{name}_seed0" / "texts").is_dir()

        done = {k: v for k, v in _files(out).items() if k.startswith("demos/") or "/train/" in k}
        rerun = reproduce("door", out, tiny, preset_name="tiny", progress=False, backend=RayBackend(poll_s=1))
        assert rerun == results
        assert {k: v for k, v in _files(out).items() if k in done} == done  # demos and trainings reused, untouched
    finally:
        ray.shutdown()
