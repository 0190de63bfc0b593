"""A reproduction's evaluations are kept with the key they were computed under and read back on a rerun."""

from pathlib import Path

import torch
from tensordict import TensorDict

from beacon_rl.experiments.evaluate import Evaluation
from beacon_rl.experiments.reproduce import Stage
from beacon_rl.experiments.stored_outputs import stored_output


def _evaluation():
    episode = TensorDict({"a": torch.arange(3.0), "next": {"b": torch.ones(3, 2)}}, batch_size=[3])
    return Evaluation({"success_rate": 0.5, "success_ci95": (0.1, 0.9)}, [episode], [])


def test_an_output_is_read_back_under_its_key_and_computed_again_under_another(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return _evaluation()

    path = tmp_path / "stages" / "eval.pt"
    first = stored_output(path, {"seed": 0}, compute)
    again = stored_output(path, {"seed": 0}, compute)
    assert len(calls) == 1 and isinstance(again, Evaluation)
    assert again.metrics == {"success_rate": 0.5, "success_ci95": [0.1, 0.9]}  # tuples come back as lists
    assert (again.episodes[0] == first.episodes[0]).all() and again.episodes[0].batch_size == torch.Size([3])
    stored_output(path, {"seed": 1}, compute)
    assert len(calls) == 2
    assert not list(path.parent.glob(".*partial"))


def test_a_stage_key_holds_its_settings_and_the_bytes_of_the_checkpoint_it_reads(tmp_path):
    checkpoint = tmp_path / "selected.pt"
    checkpoint.write_bytes(b"weights")
    stage = Stage("eval_x", "eval", dict, {"seed": 0, "out": tmp_path, "progress": False}, Path("x.log"))
    key = stage.key([checkpoint])
    assert key["settings"] == {"seed": 0}  # where the run is and its progress bars do not change an output
    checkpoint.write_bytes(b"retrained")
    assert stage.key([checkpoint]) != key
