"""`beacon export`: a shipped checkpoint (beacon_rl/pretrained/NAME.pt) written from a run's checkpoint.

The file holds what evaluation needs (trainers.checkpoint.export_policy) and its provenance: the source
path as given, its SHA-256, the step, how the run chose it (experiments.dagger.selection_rule: a DAgger
run's, or training's) and the git commit of the code. The same source, name and commit give the same bytes:
shipped files are exported, never edited.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import subprocess
from pathlib import Path

from beacon_rl.experiments.dagger import selection_rule
from beacon_rl.experiments.showcase import PRETRAINED
from beacon_rl.trainers.checkpoint import export_policy, read_checkpoint

HELP = (
    "write a shipped checkpoint (evaluation-only, with its provenance) from a run's selected.pt / best.pt / latest.pt"
    " or a DAgger run's last round_R/latest.pt"
)


def shipped_name(text: str) -> str:
    """A shipped checkpoint's name: letters, digits, '_' and '-' (the file is NAME.pt)."""
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_-]*", text):
        raise argparse.ArgumentTypeError(f"a name is letters, digits, '_' and '-' (NAME.pt is written), got {text!r}")
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "checkpoint", help="a run's selected.pt, best.pt or latest.pt (`beacon train`, `beacon reproduce`)"
    )
    parser.add_argument("--name", required=True, type=shipped_name, help="the shipped name: writes NAME.pt")
    parser.add_argument(
        "--dir", default=str(PRETRAINED), help="folder to write NAME.pt into (default: the shipped one)"
    )


def git_commit(folder: Path) -> str | None:
    """The commit checked out where the code lives (None outside a git work tree)."""
    try:
        done = subprocess.run(["git", "-C", str(folder), "rev-parse", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def run(args: argparse.Namespace) -> int:
    source = Path(args.checkpoint)
    state = read_checkpoint(source)
    provenance = {
        "source": str(source),
        "source_sha256": hashlib.sha256(source.read_bytes()).hexdigest(),
        "step": int(state["step"]),
        "selection": selection_rule(source, state),
        "commit": git_commit(Path(__file__).resolve().parent),
    }
    dst = export_policy(source, Path(args.dir) / f"{args.name}.pt", provenance)
    print(f"wrote {dst}: row {state['row']}, step {provenance['step']}, {provenance['selection']}")
    return 0
