"""Episode GIFs: the status bar's text on crafted episodes, and the held final frame that shows the outcome."""

import torch
from PIL import Image
from tensordict import TensorDict

from beacon_rl.envs.latched_door import LatchedDoorConfig
from beacon_rl.experiments.episode_videos import (
    FONT_PX,
    HOLD_SECONDS,
    annotated_frames,
    outcome_line,
    save_episode_gif,
    save_gif,
    status_line,
)


def _outcome(T, terminated, truncated, **metrics):
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = terminated or truncated
    flag = lambda v: torch.zeros(T, 1, dtype=torch.bool).index_fill_(0, torch.tensor([T - 1]), v)  # noqa: E731
    values = {k: torch.full((T, 1), v) for k, v in metrics.items()}
    return {"done": done, "terminated": flag(terminated), "truncated": flag(truncated), "metrics": values}


def stalk_episode(terminated=True, truncated=False, **metrics):
    T = 3
    return TensorDict(
        {
            "contact": torch.tensor([[-1], [1], [2]]),
            "belief_info": {"entropy": torch.tensor([[2.0], [1.5], [-0.25]])},
            "next": _outcome(T, terminated, truncated, **metrics),
        },
        [T],
    )


def door_episode(terminated=True):
    T = 4
    flags = lambda *rows: torch.tensor(rows)[:, None]  # noqa: E731
    return TensorDict(
        {
            "proprio": torch.tensor([[-10.0, 0, 0, 0], [0, 8, 0, 1], [0, -8, 20, 1], [0, -8, 85, 1]]),
            "grasp": flags(0, 1, 2, 2),
            "attempt_H": flags(False, False, True, False),
            "o_H": flags(False, False, False, False),
            "attempt_D": flags(False, False, False, True),
            "o_D": flags(False, False, False, True),
            "latch_angle": torch.zeros(T, 1),
            "handle_angle": torch.tensor([[0.0], [0.0], [20.0], [85.0]]),
            "truth": {"thresholds": torch.tensor([[70.0, 80.0]]).expand(T, 2)},
            "belief": torch.full((T, 24), 1 / 12),
            "belief_info": {"entropy": torch.tensor([[4.97], [4.97], [4.5], [4.0]])},
            "next": _outcome(T, terminated, not terminated, success=terminated, n_grasp=2),
        },
        [T],
    )


def test_stalk_status_names_the_step_contact_and_entropy():
    episode = stalk_episode(success=False, inserted=True, dist_cm=2.34, align_deg=20.0)
    assert status_line(episode, "stalk", 0) == "step 0 | contact: none | belief entropy 2.00 nats"
    assert status_line(episode, "stalk", 1) == "step 1 | contact: palm | belief entropy 1.50 nats"
    assert status_line(episode, "stalk", 2) == "step 2 | contact: right finger | belief entropy -0.25 nats"


def test_stalk_outcome_says_why_the_episode_ended():
    metrics = {"dist_cm": 1.04, "align_deg": 7.96}
    assert outcome_line(stalk_episode(success=True, inserted=True, **metrics), "stalk") == (
        "success after 3 steps: dist 1.0 cm, align 8.0\N{DEGREE SIGN}",
        True,
    )
    missed = stalk_episode(success=False, inserted=True, dist_cm=2.34, align_deg=20.0)
    assert outcome_line(missed, "stalk") == ("missed after 3 steps: dist 2.3 cm, align 20.0\N{DEGREE SIGN}", False)
    off = stalk_episode(success=False, inserted=False, dist_cm=5.0, align_deg=3.0)
    assert outcome_line(off, "stalk")[0] == "off the stalk after 3 steps: dist 5.0 cm, align 3.0\N{DEGREE SIGN}"
    cap = stalk_episode(terminated=False, truncated=True, success=False, inserted=False, dist_cm=9.0, align_deg=3.0)
    assert outcome_line(cap, "stalk") == ("truncated at 3 steps: never deployed", False)
    running = stalk_episode(terminated=False, success=False, inserted=False, dist_cm=9.0, align_deg=3.0)
    assert outcome_line(running, "stalk") == ("not finished after 3 steps", False)


def test_door_status_and_outcome():
    episode = door_episode()
    assert status_line(episode, "door", 0) == "step 0 | holds nothing | belief entropy 4.97 nats"
    assert status_line(episode, "door", 2) == "step 2 | holds the handle, handle turn failed | belief entropy 4.50 nats"
    assert status_line(episode, "door", 3) == "step 3 | holds the handle, pull worked | belief entropy 4.00 nats"
    assert outcome_line(episode, "door") == ("door opened after 4 steps, 2 grasps", True)
    assert outcome_line(door_episode(terminated=False), "door") == (
        "truncated at 4 steps: the door is still closed",
        False,
    )


def test_the_gif_ends_on_the_outcome_held_for_hold_seconds(tmp_path):
    episode = door_episode()
    path = save_episode_gif(episode, "door", LatchedDoorConfig(), tmp_path / "door.gif", size=128, fps=10)
    gif = Image.open(path)
    assert gif.n_frames == episode.shape[0] + 1  # every step, then the held outcome
    durations = []
    for i in range(gif.n_frames):
        gif.seek(i)
        durations.append(gif.info["duration"])
    assert durations == [100] * episode.shape[0] + [round(1000 * HOLD_SECONDS)]
    assert gif.size[0] == 2 * 128 and gif.size[1] > 128 + 2 * FONT_PX  # scene + belief panel, below the status bar


def test_held_frame_repeats_the_last_scene_with_the_outcome_in_the_bar():
    episode = stalk_episode(success=True, inserted=True, dist_cm=1.0, align_deg=5.0)
    frames = [torch.full((64, 64, 3), 40 * t, dtype=torch.uint8).numpy() for t in range(3)]
    out = annotated_frames(frames, episode, "stalk")
    assert len(out) == 4
    bar = out[0].shape[0] - 64
    assert (out[3][bar:] == frames[2]).all() and (out[3][bar:] == out[2][bar:]).all()
    assert (out[3][:bar] != out[2][:bar]).any()  # the second line now names the outcome


def test_save_gif_holds_the_last_frame(tmp_path):
    frames = [torch.full((8, 8, 3), 60 * t, dtype=torch.uint8).numpy() for t in range(3)]
    gif = Image.open(save_gif(frames, tmp_path / "x.gif", fps=5, hold=2.0))
    durations = []
    for i in range(gif.n_frames):
        gif.seek(i)
        durations.append(gif.info["duration"])
    assert durations == [200, 200, 2000]
