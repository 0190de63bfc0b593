"""`beacon demo --probe` (stalk): the belief sharpens as the scripted probe's contacts accumulate."""

import argparse
import re

from beacon_rl.experiments.filter_probe import probe_stalk


def test_stalk_probe_demo_entropy_and_error_fall(tmp_path, capsys):
    assert probe_stalk(argparse.Namespace(envs=4, seed=0, out=str(tmp_path))) == 0
    out = capsys.readouterr().out
    pattern = r"{}:\s+mean entropy (-?[\d.]+), centre error mean [\d.]+ cm, median ([\d.]+) cm"
    start = [float(v) for v in re.search(pattern.format("start"), out).groups()]
    end = [float(v) for v in re.search(pattern.format("end"), out).groups()]
    assert end[0] < start[0] - 3.0  # nats
    assert end[1] < 0.5 * start[1]  # median centre error, cm
    assert (tmp_path / "stalk_probe.png").stat().st_size > 10_000
