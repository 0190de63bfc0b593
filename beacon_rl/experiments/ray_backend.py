"""`beacon reproduce --backend ray`: a reproduction's stages as Ray tasks, on this machine or a cluster.

The stages are reproduce.reproduction_stages, the local backend's own: each demonstration set, each
(row, seed) training and evaluation, each demonstrator, ablation and billiard run is one task, given
the ObjectRefs of the stages it takes outputs from, so Ray runs it once they are done. The backend only
schedules; what a stage computes and writes is the local backend's, so for the same seeds
results.json is the same.

Faults: the stages write whole files through renames (datasets, checkpoints, JSON, GIFs) and resume
what they find (a dataset with its manifest, latest.pt, selection.json), so a task whose worker dies is
rerun by Ray (`max_retries`) from what the dead one left, and a rerun of the command reuses what is
done. Each task prints into DIR/logs/STAGE.log (one header line per attempt: host, pid); the driver
prints a progress line (per kind: done / running / pending) whenever it changes. The (row, seed)
logger runs are opened in the tasks and closed at each task's end: CSV files are the local backend's;
with wandb a (row, seed) is two runs of its name in the reproduction's group, its training and its
evaluation.

On a cluster, every node needs beacon_rl[ray] installed and the reproduction folder at the same path
(a shared file system): the tasks read and write it there.
"""

from __future__ import annotations

import datetime
import os
import socket
import sys
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

from beacon_rl.files import UserError

if TYPE_CHECKING:  # reproduce (torch, torchrl) is imported by the tasks, not by the progress actor
    from beacon_rl.experiments.reproduce import Stage

KINDS = ("demos", "train", "eval", "rows")  # the progress line's columns, in the reproduction's order


def import_ray():
    """The ray module, or a one-line user error naming the extra that installs it."""
    try:
        import ray
    except ImportError as err:
        raise UserError("--backend ray needs Ray, which is not installed: pip install 'beacon_rl[ray]'") from err
    return ray


class ProgressBoard:
    """A Ray actor: the names of the stages whose tasks have started (a retried one starts again)."""

    def __init__(self):
        self.started = set()

    def start(self, name: str) -> None:
        self.started.add(name)

    def names(self) -> set[str]:
        return self.started


@contextmanager
def printing_into(path):
    """Everything this process prints (print, tqdm, logging, C libraries: file descriptors 1 and 2)
    appended to `path` while inside."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    with open(path, "a") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            for fd, original in zip((1, 2), saved):
                os.dup2(original, fd)
                os.close(original)


def run_stage(stage: Stage, board, *needed):
    """A task's body: one stage on the outputs of the stages it needs, printing into its log."""
    from beacon_rl.experiments.reproduce import close_runs

    board.start.remote(stage.name)
    with printing_into(stage.log):
        when = datetime.datetime.now().isoformat(timespec="seconds")
        print(f"--- {stage.name}: attempt started {when} on {socket.gethostname()}, pid {os.getpid()}", flush=True)
        try:
            output = stage.run(list(needed))
        except BaseException:
            traceback.print_exc()
            raise
        finally:
            close_runs()  # no logger run outlives its task in a worker that goes on to others
        print(f"--- {stage.name}: done", flush=True)
    return output


def progress_line(stages: list[Stage], done: set[str], started: set[str], elapsed: float) -> str:
    """One line: per kind of stage, how many are done, running (started, not done) and pending."""
    parts = []
    for kind in KINDS:
        names = [s.name for s in stages if s.kind == kind]
        if names:
            n_done = sum(n in done for n in names)
            n_running = sum(n in started and n not in done for n in names)
            parts.append(f"{kind} {n_done} done, {n_running} running, {len(names) - n_done - n_running} pending")
    return f"[ray {elapsed:.0f} s] " + " | ".join(parts)


def check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """A HOST:PORT (or ray://HOST:PORT) address must accept a TCP connection before any work: ray.init
    keeps retrying a dead one for minutes. None (a local instance) and "auto" are not checked."""
    if address is None or address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UserError(f"--address must be auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as err:
        raise UserError(
            f"--address {address}: nothing answers there ({err.strerror or err}); start the head with "
            f"`ray start --head --port={port}`"
        ) from err


@dataclass(frozen=True)
class RayBackend:
    """Runs a reproduction's stages as Ray tasks of `cpus_per_task` CPUs each (and as many torch threads).
    address: None starts a Ray instance on this machine, sized to it; "auto" or HOST:PORT joins a running
    cluster. A process that already called ray.init is used as it is (its own runtime_env)."""

    address: str | None = None
    cpus_per_task: int = 1
    max_retries: int = 3
    poll_s: float = 10.0

    def __post_init__(self):
        import_ray()  # before any work: a missing extra or a dead address is the user's to fix
        check_reachable(self.address)

    def __call__(self, stages: list[Stage]) -> dict:
        ray = import_ray()
        own = not ray.is_initialized()
        if own:
            env = {"env_vars": {"OMP_NUM_THREADS": str(self.cpus_per_task)}}
            local = {"include_dashboard": False} if self.address is None else {}
            try:
                ray.init(address=self.address, runtime_env=env, **local)
            except ConnectionError as err:
                raise UserError(
                    f"--address {self.address}: no Ray cluster to join ({err}); a head started with token "
                    "authentication also needs RAY_AUTH_MODE=token and its token here"
                ) from err
        try:
            return self._run(ray, stages)
        finally:
            if own:
                ray.shutdown()

    def _run(self, ray, stages: list[Stage]) -> dict:
        task = ray.remote(run_stage).options(num_cpus=self.cpus_per_task, max_retries=self.max_retries)
        board = ray.remote(num_cpus=0)(ProgressBoard).remote()
        refs = {}
        for stage in stages:
            refs[stage.name] = task.remote(stage, board, *[refs[name] for name in stage.needs()])
        names = {ref: name for name, ref in refs.items()}
        logs = {stage.name: stage.log for stage in stages}
        pending, outputs, started, last = list(names), {}, set(), None
        asked, started_at = board.names.remote(), time.perf_counter()
        while True:
            if ray.wait([asked], timeout=0)[0]:  # the board's answer, never waited for
                started, asked = ray.get(asked), board.names.remote()
            line = progress_line(stages, set(outputs), started, time.perf_counter() - started_at)
            if line != last:
                print(line, flush=True)
                last = line
            if not pending:
                return outputs
            ready, pending = ray.wait(pending, num_returns=1, timeout=self.poll_s)
            if ready and pending:
                more, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
                ready += more
            for ref in ready:
                try:
                    outputs[names[ref]] = ray.get(ref)  # or a stage's error, raised here
                except ray.exceptions.RayTaskError as err:
                    for other in pending:
                        ray.cancel(other)
                    print(f"stage {names[ref]} failed; its log: {logs[names[ref]]}", file=sys.stderr)
                    raise (err.cause if isinstance(err.cause, UserError) else err) from None
