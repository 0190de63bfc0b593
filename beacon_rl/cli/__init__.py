"""The `beacon` command: one subcommand per module, each exposing HELP, add_arguments and run."""

from __future__ import annotations

import argparse
import importlib

# subcommand -> module with `HELP: str`, `add_arguments(parser)` and `run(args) -> int | None`
COMMANDS = {
    "demo": "beacon_rl.cli.demo",
    "collect": "beacon_rl.cli.collect",
    "teleop": "beacon_rl.cli.teleop",
    "train": "beacon_rl.cli.train",
    "eval": "beacon_rl.cli.eval",
    "reproduce": "beacon_rl.cli.reproduce",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="beacon", description="BEACON: belief-conditioned imitation learning")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        cmd = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
