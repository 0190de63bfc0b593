"""The output folders the commands write, so that `check_output_folder` knows a folder of ours from a user's.

A run folder (`beacon train`, `beacon eval`) is ours when its config.json carries RUN_FORMAT and every
other file in it is one of the files they write; a demo folder when it holds only what the showcase
and the probes write. A folder with a user's file in it is refused, never written into.
"""

from __future__ import annotations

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
