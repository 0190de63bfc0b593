"""The output folders the commands write, so that `check_output_folder` knows a folder of ours from a user's.

A run folder (`beacon train`, `beacon eval`) is ours when its config.json carries RUN_FORMAT and every
other file in it is one of the files they write; a demo folder when it holds only what the showcase
and the probes write; a DAgger run (`beacon dagger`) when its dagger.json carries experiments.dagger.FORMAT and it
holds only that, its aggregated dataset data/ and its rounds' run folders round_N/. A folder with a user's file in it is refused, never written into.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from beacon_rl.data.dataset_store import is_dataset_folder
from beacon_rl.experiments.dagger import FORMAT as DAGGER_FORMAT
from beacon_rl.files import holds_only

RUN_FORMAT = "beacon_rl.run"  # the "format" field of a run's config.json
_RUN_FILES = ("config.json", "metrics.json", "train_summary.json", "latest.pt", "best.pt", "selected.pt")
_RUN_FILES += ("selection.json",)
# + their temporary names, the GIFs of eval --videos, the CSV logger's folder (its experiment name) and wandb's
RUN_PATTERNS = (*_RUN_FILES, *(f"{name}.tmp" for name in _RUN_FILES), "videos/*.gif")
RUN_PATTERNS += ("*/scalars/*.csv", "*/texts/*.txt", "wandb/*")
DEMO_PATTERNS = ("metrics.json", "metrics.json.tmp", "*_episode*.gif", "stalk_probe.png", "door_belief.png")
DEMO_PATTERNS += ("door_frame.png",)

is_run_folder = holds_only(RUN_PATTERNS, marker=("config.json", RUN_FORMAT))
is_demo_folder = holds_only(DEMO_PATTERNS)

_is_round_folder = holds_only(RUN_PATTERNS)  # train_row's files, without `beacon train`'s config.json
_DAGGER_ENTRY = re.compile(r"dagger\.json(\.tmp)?|data|data\.(partial|old)-[0-9a-f]{8}|round_[0-9]+")


def is_dagger_folder(folder: Path) -> bool:
    """A `beacon dagger` run folder and nothing else (a write cut short leaves data.partial-* beside data/)."""
    try:
        marked = json.loads((folder / "dagger.json").read_text()).get("format") == DAGGER_FORMAT
    except (OSError, ValueError, AttributeError):
        return False
    for entry in folder.iterdir():
        if entry.is_symlink() or not _DAGGER_ENTRY.fullmatch(entry.name):
            return False
        if entry.name == "data" and not is_dataset_folder(entry):
            return False
        if entry.name.startswith("round_") and not (entry.is_dir() and _is_round_folder(entry)):
            return False
    return marked
