"""The `beacon` command: one subcommand per module, each exposing HELP, add_arguments and run.

One error contract for every command:
- a user error (a bad argument, a bad file, a mismatch: argparse's errors and beacon_rl.files.UserError,
  DatasetError included) prints `beacon <command>: error: <cause>` on one line to stderr and exits 2;
  `--debug` (or BEACON_DEBUG=1) shows its traceback instead;
- Ctrl-C prints one line and exits 130; datasets and checkpoints are swapped in whole, so the last
  good one stays on disk;
- any other exception is a bug and keeps its traceback.

Every command keeps freed memory in its process's heap (heap.keep_freed_memory; BEACON_HEAP_SLACK_MB=0
leaves glibc's defaults): importing beacon_rl never does.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading

from tqdm import tqdm

from beacon_rl.files import UserError
from beacon_rl.heap import keep_freed_memory

# subcommand -> module with `HELP: str`, `add_arguments(parser)` and `run(args) -> int | None`
COMMANDS = {
    "demo": "beacon_rl.cli.demo",
    "collect": "beacon_rl.cli.collect",
    "teleop": "beacon_rl.cli.teleop",
    "train": "beacon_rl.cli.train",
    "dagger": "beacon_rl.cli.dagger",
    "eval": "beacon_rl.cli.eval",
    "reproduce": "beacon_rl.cli.reproduce",
    "export": "beacon_rl.cli.export",
}
USER_ERROR, INTERRUPTED = 2, 130


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (`beacon <command>: error: ...`), no usage block."""

    def error(self, message: str):
        self.exit(USER_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="beacon", description="BEACON: belief-conditioned imitation learning")
    debug_help = "show the traceback of an error (also BEACON_DEBUG=1)"
    parser.add_argument("--debug", action="store_true", help=debug_help)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        cmd = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(cmd)
        cmd.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=debug_help)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; `argv` None: the program itself (sys.argv), which after the command ignores Ctrl-C:
    what is left is the interpreter's shutdown (atexit hooks, imports libraries make there), and an
    interrupt there only garbled a finished run (rc 130 and no message, or a traceback)."""
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # the command's choice for its process (heap.py): the filter's temporaries stay mapped
    debug = args.debug or os.environ.get("BEACON_DEBUG", "") not in ("", "0")
    # tqdm's default lock is a multiprocessing one: a run killed while a bar was shown left "leaked semaphore
    # objects" warnings; the bars live in this process only
    tqdm.set_lock(threading.RLock())
    try:
        code = int(args._run(args) or 0)
        if argv is None:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        return code
    except UserError as err:
        if debug:
            raise
        cause = " ".join(str(err).split())  # one line, whatever the message holds
        print(f"beacon {args.command}: error: {cause}", file=sys.stderr)
        return USER_ERROR
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"beacon {args.command}: interrupted (what was written before is intact)", file=sys.stderr)
        return INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
