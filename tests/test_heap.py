"""The heap setting (heap.py) is the caller's: importing beacon_rl leaves glibc's malloc alone, the `beacon` command
applies it, and rollout worker processes apply what their parent applied."""

import os
import subprocess
import sys
import textwrap

from beacon_rl.heap import keep_freed_memory

# mallopt as looked up through ctypes (its "ctypes.dlsym" audit event) while importing the library, then in the CLI
CHECK = textwrap.dedent(
    """
    import sys
    looked_up = []
    sys.addaudithook(lambda event, args: looked_up.append(args[1]) if event == "ctypes.dlsym" else None)
    import beacon_rl, beacon_rl.cli, beacon_rl.experiments.evaluate, beacon_rl.experiments.collect
    from beacon_rl.heap import applied_megabytes
    print("import", "mallopt" in looked_up, applied_megabytes())
    code = beacon_rl.cli.main(["eval", "--checkpoint", "missing.pt", "--out", sys.argv[1]])
    print("cli", code, "mallopt" in looked_up, applied_megabytes())
    """
)


def test_importing_beacon_rl_leaves_malloc_alone_and_the_cli_sets_it(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("BEACON_HEAP_SLACK_MB", "BEACON_DEBUG")}
    run = subprocess.run(
        [sys.executable, "-c", CHECK, str(tmp_path / "run")],
        capture_output=True,
        text=True,
        env={**env, "OMP_NUM_THREADS": "1"},
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    applied = "True 32" if sys.platform.startswith("linux") else "False 0"
    assert run.stdout.splitlines() == ["import False 0", f"cli 2 {applied}"]


def test_heap_slack_is_set_on_linux_and_can_be_left_alone():
    assert keep_freed_memory(0) is False
    assert keep_freed_memory() is sys.platform.startswith("linux")
