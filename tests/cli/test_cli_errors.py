"""The command line's contract: one-line user errors (exit 2), Ctrl-C (exit 130), nothing lost or half-written.

Every refusal here happens before any work: the commands that would compute are replaced by
functions that fail the test if called.
"""

import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from beacon_rl import cli
from beacon_rl.cli import eval as eval_cli
from beacon_rl.data.dataset_store import load_dataset, write_dataset
from beacon_rl.experiments import collect as collect_module
from beacon_rl.files import to_json, write_json
from beacon_rl.tasks import get_task

PRETRAINED = Path(cli.__file__).resolve().parents[1] / "pretrained" / "beacon_world_stalk.pt"  # a DDPM policy
COLLECT = ["collect", "--domain", "stalk", "--demonstrator", "privileged", "--episodes", "2", "--envs", "2"]
COLLECT += ["--particles", "16"]


def _no_work(*args, **kwargs):
    raise AssertionError("the command computed before refusing its input")


@pytest.fixture
def no_episodes(monkeypatch):
    """collect and eval fail the test if they run an episode."""
    monkeypatch.setattr(collect_module, "make_recording_env", _no_work)
    monkeypatch.setattr(eval_cli, "evaluate_policy", _no_work)


def _one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"beacon {command}: error: "), err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    "argv, cause",
    [
        (COLLECT + ["--episodes", "0", "--out", "x"], "--episodes: must be >= 1, got 0"),
        (COLLECT + ["--k", "1.5", "--out", "x"], "--k: k must be a number in [0, 1]"),
        (COLLECT + ["--k", "abc", "--out", "x"], "'abc'"),
        (COLLECT + ["--k", "1:0", "--out", "x"], "LO <= HI"),
        (COLLECT + ["--particles", "0", "--out", "x"], "--particles: must be >= 1"),
        (COLLECT + ["--envs", "0", "--out", "x"], "--envs: must be >= 1"),
        (COLLECT + ["--seed", "-1", "--out", "x"], "--seed: must be >= 0, got -1"),
        (["train", "--data", "d", "--row", "beacon", "--out", "r", "--lr", "-1"], "--lr: must be > 0"),
        (["train", "--data", "d", "--row", "beacon", "--out", "r", "--seed", "-1"], "--seed: must be >= 0"),
        (["train", "--data", "d", "--row", "beacon", "--out", "r", "--steps", "2.5"], "expected an integer"),
        (["train", "--data", "d", "--row", "beacon", "--out", "r", "--eval-every", "-1"], "--eval-every: must be >= 0"),
        (["eval", "--checkpoint", "c.pt", "--out", "e", "--seed", "-1"], "--seed: must be >= 0"),
        (["dagger", "--data", "d", "--row", "PTHB", "--out", "r", "--rounds", "0"], "--rounds: must be >= 1"),
        (["reproduce", "--domain", "stalk", "--out", "r", "--seed", "-1"], "--seed: must be >= 0"),
    ],
)
def test_bad_numbers_fail_when_parsed_in_one_line(argv, cause, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    assert cause in _one_line_error(capsys, argv[0])


@pytest.mark.parametrize(
    "argv, cause",
    [
        (["train", "--data", "d", "--row", "nope", "--out", "r"], "unknown row 'nope'"),
        (["train", "--data", "d", "--row", "beacon", "--out", "r", "--eval-episodes", "3"],
         "add --eval-every STEPS"),
        (COLLECT[:3] + ["--demonstrator", "wizard", "--episodes", "1", "--out", "x"], "no demonstrator 'wizard'"),
        (["collect", "--domain", "door", "--demonstrator", "belief", "--episodes", "1", "--particles", "9"]
         + ["--out", "x"], "--particles sets the stalk's particle filter"),
        (["eval", "--checkpoint", str(PRETRAINED), "--out", "e", "--workers", "3", "--envs", "2"],
         "--workers 3 must divide --envs 2"),
        (["eval", "--checkpoint", str(PRETRAINED), "--out", "e", "--inference-steps", "5"],
         "samples with ddpm (add --sampler ddim)"),
        (["eval", "--checkpoint", "missing.pt", "--out", "e"], "no checkpoint at missing.pt"),
    ],
)  # fmt: skip
def test_user_errors_are_one_line_and_exit_2(argv, cause, capsys, tmp_path, monkeypatch, no_episodes):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    assert cause in _one_line_error(capsys, argv[0])
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize(
    "flags, cause",
    [
        (["--pred-horizon", "1000"], "(the longest episode of the dataset), got 1000"),
        (["--obs-horizon", "1000"], "(the longest episode of the dataset), got 1000"),
        (["--action-horizon", "5"], "action_horizon must be in [1, pred_horizon=4], got 5"),
        (["--num-inference-steps", "100000"], "num_inference_steps must be in [1, num_train_steps=100]"),
        (["--warmup-steps", "100"], "warmup_steps 100 is longer than the run (steps 2)"),
    ],
)
def test_train_refuses_horizons_and_step_counts_out_of_bounds(flags, cause, stalk_dataset, tmp_path, capsys):
    """A T_p of 1000 on a dataset of short episodes took 23.5 GB and was OOM-killed, leaving config.json."""
    argv = ["train", "--data", str(stalk_dataset[0]), "--row", "privileged", "--out", str(tmp_path / "run")]
    assert cli.main([*argv, "--steps", "2", "--logger", "none", "--no-progress", *flags]) == 2
    assert cause in _one_line_error(capsys, "train")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "flags, cause",
    [
        (["--action-horizon", "9"], "action_horizon must be in [1, pred_horizon=4], got 9"),
        (["--sampler", "ddim", "--inference-steps", "100000"], "num_inference_steps must be in [1, num_train_steps"),
    ],
)
def test_eval_refuses_horizons_and_step_counts_out_of_bounds(flags, cause, tmp_path, capsys, no_episodes):
    argv = ["eval", "--checkpoint", str(PRETRAINED), "--out", str(tmp_path / "e"), "--logger", "none"]
    assert cli.main([*argv, *flags]) == 2
    assert cause in _one_line_error(capsys, "eval")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("display", [None, ":99"])  # none at all; one no X server answers (SDL goes offscreen)
def test_teleop_without_a_display_is_one_line(display, tmp_path, capsys, monkeypatch):
    """It printed an SDL error, then waited for keys for ever in an offscreen window."""
    from beacon_rl.experts import teleop

    monkeypatch.delenv("SDL_VIDEODRIVER", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if display is None:
        monkeypatch.delenv("DISPLAY", raising=False)
    else:
        monkeypatch.setenv("DISPLAY", display)
    monkeypatch.setattr(teleop.TeleopSession, "run", _no_work)
    assert cli.main(["teleop", "--domain", "stalk", "--particles", "16", "--out", str(tmp_path / "h")]) == 2
    assert "no display to open the teleop window on" in _one_line_error(capsys, "teleop")
    assert list(tmp_path.iterdir()) == []


def test_debug_shows_the_traceback(monkeypatch):
    argv = ["train", "--data", "d", "--row", "nope", "--out", "r"]
    with pytest.raises(ValueError, match="unknown row"):
        cli.main(["--debug", *argv])
    monkeypatch.setenv("BEACON_DEBUG", "1")
    with pytest.raises(ValueError, match="unknown row"):
        cli.main(argv)


def test_the_beacon_executable_prints_one_line(tmp_path):
    """The installed entry point itself, as a user runs it."""
    beacon = Path(sys.executable).with_name("beacon")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("BEACON_DEBUG", None)
    run = subprocess.run(
        [str(beacon), "collect", "--domain", "stalk", "--demonstrator", "belief", "--episodes", "1", "--k", "abc"]
        + ["--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
        env=env,
    )
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert run.stderr.startswith("beacon collect: error: argument --k:") and "Traceback" not in run.stderr


LATE_CTRL_C = """
import atexit, os, signal, sys, time
from beacon_rl.cli import main

def late_interrupt():  # Ctrl-C while the interpreter shuts down, the dataset complete
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.5)

atexit.register(late_interrupt)
sys.argv = ["beacon", *sys.argv[1:]]
sys.exit(main())
"""
AS_IN_A_TERMINAL = {"preexec_fn": lambda: signal.signal(signal.SIGINT, signal.SIG_DFL), "text": True}


def test_a_late_ctrl_c_after_collect_is_ignored(tmp_path):
    """A Ctrl-C in the shutdown after a complete dataset gave rc 130 and no message: TorchRL's storage had
    put its own SIGINT handler in place."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    argv = [sys.executable, "-c", LATE_CTRL_C, *COLLECT, "--out", str(tmp_path / "d"), "--no-progress"]
    run = subprocess.run(argv, capture_output=True, env=env, **AS_IN_A_TERMINAL)
    assert run.returncode == 0 and run.stderr == "", run.stderr[-2000:]
    assert load_dataset(tmp_path / "d")[1]["episodes"] == 2


def test_a_killed_collect_leaves_no_semaphore_warning(tmp_path):
    """Killed while its bar ran, collect left "resource_tracker: ... leaked semaphore objects" (tqdm's lock)."""
    beacon = Path(sys.executable).with_name("beacon")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    argv = [str(beacon), *COLLECT, "--episodes", "400", "--out", str(tmp_path / "d")]
    process = subprocess.Popen(argv, stderr=subprocess.PIPE, env=env, **AS_IN_A_TERMINAL)
    err = ""
    while "collect stalk/privileged" not in err:  # the bar is up: episodes are running
        err += process.stderr.read(1)
        assert process.poll() is None, err
    process.terminate()
    err = process.stderr.read()
    assert process.wait() == -signal.SIGTERM
    assert "leaked semaphore" not in err, err[-2000:]
    assert not (tmp_path / "d").exists()


# ---- data loss and wrong writes -----------------------------------------------------------------------


def test_collect_never_touches_a_folder_that_is_not_a_dataset(tmp_path, capsys, monkeypatch, no_episodes):
    user = tmp_path / "userdir"
    user.mkdir()
    (user / "thesis.txt").write_text("x")
    assert cli.main(COLLECT + ["--out", str(user), "--overwrite"]) == 2
    assert "holds files that are not a beacon_rl dataset" in _one_line_error(capsys, "collect")
    assert (user / "thesis.txt").read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["userdir"]

    afile = tmp_path / "afile"
    afile.write_text("y")
    assert cli.main(COLLECT + ["--out", str(afile)]) == 2
    assert "is a file, not a folder" in _one_line_error(capsys, "collect")
    assert afile.read_text() == "y" and sorted(p.name for p in tmp_path.iterdir()) == ["afile", "userdir"]

    monkeypatch.chdir(user)
    assert cli.main(COLLECT + ["--out", "."]) == 2
    assert "working directory" in _one_line_error(capsys, "collect")
    assert [p.name for p in user.iterdir()] == ["thesis.txt"]


def _episode(length):
    return TensorDict({"obs": torch.arange(length, dtype=torch.float32)[:, None]}, [length])


def test_a_run_folder_is_ours_only_when_every_file_in_it_is_one_we_write(tmp_path, capsys, stalk_dataset, no_episodes):
    """A user's config.json (with a "row") beside thesis.tex was taken for a run: overwritten and written beside."""
    user = tmp_path / "thesis"
    user.mkdir()
    (user / "config.json").write_text('{"row": "beacon"}')
    (user / "thesis.tex").write_text("x")
    train = ["train", "--data", str(stalk_dataset[0]), "--row", "privileged", "--steps", "2", "--logger", "none"]
    for argv, command in ((train, "train"), (["eval", "--checkpoint", str(PRETRAINED)], "eval")):
        assert cli.main([*argv, "--out", str(user)]) == 2
        assert "holds files that are not a beacon_rl run" in _one_line_error(capsys, command)
    (user / "thesis.tex").unlink()  # config.json alone, without our format marker, is not ours either
    assert cli.main([*argv, "--out", str(user)]) == 2
    _one_line_error(capsys, "eval")
    assert sorted(p.name for p in user.iterdir()) == ["config.json"]


def test_what_train_and_eval_write_is_a_run_of_ours(tmp_path):
    from beacon_rl.cli.outputs import RUN_FORMAT, is_run_folder

    run = tmp_path / "run"
    for name in (
        "latest.pt",
        "best.pt",
        "latest.pt.tmp",
        "beacon_seed0/scalars/loss.csv",
        "eval/metrics.json",
        "eval/videos/beacon_episode0.gif",
        "eval/eval_beacon/texts/hparams0.txt",
        "videos/step500/beacon_episode0.gif",
        "beacon_seed0/scalars/rollout/success_rate.csv",
        "beacon_seed0/texts/rollout_video0500.txt",
        "wandb/run-1/x.log",
    ):
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        (run / name).write_text("")
    for folder in (run, run / "eval"):
        write_json(folder / "config.json", {"format": RUN_FORMAT, "row": "beacon"})
    assert is_run_folder(run)
    (run / "eval" / "notes.md").write_text("mine")  # a user's file in the nested eval folder
    assert not is_run_folder(run)


def test_demo_refuses_a_folder_of_someone_elses_pictures(tmp_path, capsys, monkeypatch):
    from beacon_rl.experiments import filter_probe

    monkeypatch.setattr(filter_probe, "probe_stalk", _no_work)
    (tmp_path / "holiday.png").write_bytes(b"png")
    assert cli.main(["demo", "--probe", "--out", str(tmp_path)]) == 2
    assert "holds files that are not a beacon_rl demo output" in _one_line_error(capsys, "demo")
    assert [p.name for p in tmp_path.iterdir()] == ["holiday.png"]


def test_replacing_a_dataset_keeps_other_folders_and_files(tmp_path):
    out = tmp_path / "demos"
    write_dataset(out, [_episode(3)], {"domain": "stalk"})
    for sibling in ("demos.old", "demos.partial"):  # someone else's folders with our suffixes
        (tmp_path / sibling).mkdir()
        (tmp_path / sibling / "keep.txt").write_text(sibling)
    write_dataset(out, [_episode(5)], {"domain": "stalk"})
    assert load_dataset(out)[1]["steps"] == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos", "demos.old", "demos.partial"]
    assert (tmp_path / "demos.old" / "keep.txt").read_text() == "demos.old"
    (out / "notes.txt").write_text("mine")  # a dataset folder with a user's file in it is not replaced
    with pytest.raises(ValueError, match="not a beacon_rl dataset"):
        write_dataset(out, [_episode(2)], {"domain": "stalk"})
    assert (out / "notes.txt").read_text() == "mine"


def test_ctrl_c_while_writing_keeps_the_last_good_dataset(tmp_path, monkeypatch, capsys):
    from beacon_rl.cli import collect as collect_cli

    out = tmp_path / "demos"
    write_dataset(out, [_episode(3)], {"domain": "stalk"})
    monkeypatch.setattr(
        collect_cli,
        "collect",
        lambda domain, demonstrator, episodes, seed, folder, **kwargs: write_dataset(folder, [_episode(7)], {}),
    )
    real_replace = os.replace

    def interrupted_replace(src, dst):  # Ctrl-C between retiring the old folder and moving the new one in
        if Path(src).name.startswith("demos.partial"):
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", interrupted_replace)
    assert cli.main(COLLECT + ["--out", str(out), "--overwrite"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("beacon collect: interrupted")
    assert load_dataset(out)[1]["steps"] == 3 and sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


@pytest.fixture
def collect_writes(monkeypatch):
    """`beacon collect` writes 7 steps at once, without running episodes."""
    from beacon_rl.cli import collect as collect_cli

    def write(domain, demonstrator, episodes, seed, folder, **kwargs):
        return write_dataset(folder, [_episode(7)], {})

    monkeypatch.setattr(collect_cli, "collect", write)


@pytest.mark.parametrize("how", ["short of space", "ENOSPC"])
def test_a_full_disk_while_collecting_is_one_line_and_keeps_the_last_dataset(
    how, tmp_path, capsys, monkeypatch, collect_writes
):
    """A full disk ended `collect --overwrite` with SIGBUS (memmap writes) and left d.partial-* behind."""
    import shutil

    from beacon_rl.data import dataset_store

    out = tmp_path / "demos"
    write_dataset(out, [_episode(3)], {"domain": "stalk"})
    if how == "short of space":  # what the writer would meet: refused before the first memmap byte
        monkeypatch.setattr(shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(10**9, 10**9 - 4096, 4096))
    else:  # the disk fills up while the buffer is dumped

        def full(self, path):
            (Path(path) / "storage").mkdir()
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(dataset_store.TensorDictReplayBuffer, "dumps", full)
    assert cli.main(COLLECT + ["--out", str(out), "--overwrite"]) == 2
    err = _one_line_error(capsys, "collect")
    assert ("MiB needed, 0.0 MiB free" if how == "short of space" else "No space left on device") in err
    assert load_dataset(out)[1]["steps"] == 3 and sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


def test_two_collects_into_one_folder_never_replace_each_other_silently(tmp_path, capsys, monkeypatch):
    """Both exited 0 and the second dataset silently replaced the first."""
    out = tmp_path / "demos"
    demonstrators = get_task("stalk").demonstrators
    real = demonstrators["privileged"]

    def meanwhile(config, seed):  # another collect into --out finishes while this one runs
        if not out.exists():
            write_dataset(out, [_episode(3)], {"domain": "stalk"})
        return real(config, seed)

    monkeypatch.setitem(demonstrators, "privileged", meanwhile)
    assert cli.main(COLLECT + ["--out", str(out), "--no-progress"]) == 2
    assert "was written by another process while this one ran" in _one_line_error(capsys, "collect")
    assert load_dataset(out)[1]["steps"] == 3 and sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


def test_eval_checks_its_output_before_evaluating(tmp_path, capsys, no_episodes):
    afile = tmp_path / "metrics"
    afile.write_text("z")
    base = ["eval", "--checkpoint", str(PRETRAINED), "--episodes", "2", "--envs", "2", "--logger", "none"]
    assert cli.main(base + ["--out", str(afile)]) == 2
    assert "is a file" in _one_line_error(capsys, "eval")
    assert cli.main(base + ["--out", str(afile / "run")]) == 2
    assert "cannot be created" in _one_line_error(capsys, "eval")
    assert afile.read_text() == "z"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_eval_refuses_a_read_only_folder_before_evaluating(tmp_path, capsys, no_episodes):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        assert cli.main(["eval", "--checkpoint", str(PRETRAINED), "--out", str(locked / "run")]) == 2
        assert "cannot be written" in _one_line_error(capsys, "eval")
    finally:
        locked.chmod(0o755)


# ---- train: resume below the checkpoint, strict JSON --------------------------------------------------


@pytest.fixture
def synthetic_train(tmp_path, synthetic_row):
    out = tmp_path / "run"
    argv = ["train", "--data", str(tmp_path), "--row", "synthetic", "--out", str(out), "--batch-size", "8"]
    return out, argv + ["--down-dims", "16", "32", "--logger", "none", "--no-progress"]


def test_resume_below_the_checkpoint_step_is_refused_and_changes_nothing(synthetic_train, capsys):
    out, argv = synthetic_train
    assert cli.main(argv + ["--steps", "4"]) == 0
    before = {name: (out / name).read_bytes() for name in ("latest.pt", "config.json")}
    capsys.readouterr()
    assert cli.main(argv + ["--steps", "2", "--resume"]) == 2
    assert "is at step 4, past --steps 2" in _one_line_error(capsys, "train")
    assert {name: (out / name).read_bytes() for name in before} == before


def _strict_load(text):
    def refuse(name):
        raise AssertionError(f"{name} is not strict JSON")

    return json.loads(text, parse_constant=refuse)


def test_a_run_that_never_validated_writes_strict_json_and_names_no_best(synthetic_train, capsys):
    out, argv = synthetic_train
    assert cli.main(argv + ["--steps", "4", "--val-every", "4", "--stop-at", "2"]) == 0
    summary = _strict_load((out / "train_summary.json").read_text())
    assert summary["best_val_loss"] is None and summary["best"] is None and not (out / "best.pt").exists()
    assert _strict_load(capsys.readouterr().out) == summary
    _strict_load((out / "config.json").read_text())


def test_strict_json_writes_null_for_nan_and_infinity(tmp_path):
    value = {"a": float("nan"), "b": [float("inf"), 1.5], "c": (-float("inf"),)}
    assert to_json(value, indent=None) == '{"a": null, "b": [null, 1.5], "c": [null]}'
    assert _strict_load(write_json(tmp_path / "x.json", value).read_text()) == {
        "a": None,
        "b": [None, 1.5],
        "c": [None],
    }


def test_ctrl_c_while_saving_a_checkpoint_keeps_the_last_good_one(synthetic_train, capsys, monkeypatch):
    out, argv = synthetic_train
    argv += ["--steps", "4", "--checkpoint-every", "2", "--val-every", "2"]
    assert cli.main(argv + ["--stop-at", "2"]) == 0
    before = {name: (out / name).read_bytes() for name in ("latest.pt", "best.pt")}

    def interrupted_save(obj, f):  # half a file, then Ctrl-C
        f.write(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted_save)
    capsys.readouterr()
    assert cli.main(argv + ["--resume"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("beacon train: interrupted")
    assert {name: (out / name).read_bytes() for name in before} == before


@pytest.mark.parametrize("target", ["config.json", "best.pt"])
def test_a_full_disk_while_training_is_one_line_and_leaves_no_temporary_file(
    target, synthetic_train, capsys, monkeypatch
):
    """An OSError traceback, and an empty config.json.tmp left behind."""
    import pathlib

    out, argv = synthetic_train

    def full(*args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    if target == "config.json":
        real = pathlib.Path.write_text
        monkeypatch.setattr(
            pathlib.Path, "write_text", lambda p, *a, **k: full() if p.name.endswith(".tmp") else real(p, *a, **k)
        )
    else:
        monkeypatch.setattr(torch, "save", lambda obj, f: (f.write(b"half"), full()))
    assert cli.main(argv + ["--steps", "2"]) == 2
    assert f"cannot write {out / target}: No space left on device" in _one_line_error(capsys, "train")
    assert not list(out.rglob("*.tmp")) and not (out / target).exists()


def test_collect_help_lists_every_registered_demonstrator(capsys):
    with pytest.raises(SystemExit):
        cli.main(["collect", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert all(name in text for domain in ("stalk", "door") for name in get_task(domain).demonstrators)
    assert "belief | oracle (door)" in text


def test_eval_refuses_a_policy_trained_on_another_version_of_the_rows_inputs(tmp_path, capsys):
    from beacon_rl.trainers.checkpoint import read_checkpoint, save_checkpoint

    state = read_checkpoint(PRETRAINED)  # 27 belief + gripper numbers; init_estimate reads fewer
    state["row"] = "init_estimate"
    save_checkpoint(tmp_path / "renamed.pt", state)
    argv = ["eval", "--checkpoint", str(tmp_path / "renamed.pt"), "--episodes", "2", "--envs", "2", "--particles", "16"]
    assert cli.main([*argv, "--out", str(tmp_path / "e"), "--logger", "none", "--no-progress"]) == 2
    assert "row 'init_estimate' gives" in _one_line_error(capsys, "eval")
