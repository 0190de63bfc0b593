"""Keyboard teleop, headless: injected key events drive short episodes; what is recorded, dropped and drawn."""

import os

os.environ["SDL_VIDEODRIVER"] = "dummy"  # before pygame is imported anywhere
os.environ["PYGAME_HIDE_SUPPORT_PROMPT"] = "1"

import numpy as np  # noqa: E402
import pygame  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from beacon_rl.cli import COMMANDS, build_parser, main  # noqa: E402
from beacon_rl.data.dataset_store import load_dataset, write_dataset  # noqa: E402
from beacon_rl.experts.teleop import WINDOW_SIZE, Command, belief_heatmap  # noqa: E402
from beacon_rl.experts.teleop import make_teleop_session as make_session  # noqa: E402
from beacon_rl.tasks import get_task, record_keys  # noqa: E402

PARTICLES = 32


def key_event(name: str, mod: int = 0) -> pygame.event.Event:
    """A KEYDOWN event for the pygame key `name` (to script a session)."""
    return pygame.event.Event(pygame.KEYDOWN, key=pygame.key.key_code(name), mod=mod)


def _stalk(out, **kwargs):
    """A stalk session that keeps every ended episode: these tests drive the recording, not the outcome."""
    kwargs.setdefault("keep_failed", True)
    return make_session(get_task("stalk"), out, seed=kwargs.pop("seed", 0), particles=PARTICLES, **kwargs)


def _screenshot(session, path):
    surface = pygame.Surface(WINDOW_SIZE)
    session.draw(surface)
    pygame.image.save(surface, str(path))
    return np.asarray(Image.open(path).convert("RGB"))


def _assert_not_blank(image):
    colours = np.unique(image.reshape(-1, 3), axis=0)
    assert image.shape == (WINDOW_SIZE[1], WINDOW_SIZE[0], 3)
    assert len(colours) > 20 and image.std() > 10


def test_belief_heatmap_hand_numbers():
    # 2 x 2 cells of 1 cm over [0, 2]^2; row 0 is the top (y in [1, 2])
    centres = torch.tensor([[0.1, 0.1], [0.9, 0.1], [0.9, 1.9], [1.5, 0.5], [5.0, 5.0], [-0.1, 1.0]])
    weights = torch.tensor([0.1, 0.2, 0.3, 0.05, 0.25, 0.1])
    heat = belief_heatmap(centres, weights, torch.tensor([0.0, 0.0]), 1.0, 2)
    assert torch.allclose(heat, torch.tensor([[0.3, 0.0], [0.3, 0.05]], dtype=torch.float64))


def test_stalk_episode_records_the_keys_pressed(tmp_path):
    session = _stalk(tmp_path / "demos")
    assert session.handle_key(pygame.K_z) is None  # unbound keys do nothing
    assert session.handle_key(pygame.K_BACKSPACE) is Command.DISCARD
    assert session.handle_key(pygame.K_ESCAPE) is Command.QUIT
    keys = [("up", 0), ("w", 0), ("q", 0), ("left", 0), ("e", 0), ("down", pygame.KMOD_LSHIFT), ("d", 0), ("space", 0)]
    saved = session.run([key_event(name, mod) for name, mod in keys])
    assert saved == 1 and session.steps == []
    steps, manifest = load_dataset(tmp_path / "demos")
    expected = torch.tensor(
        [
            [1, 0, 0, 0],
            [1, 0, 0, 0],
            [0, 0, 0.1, 0],
            [0, 1, 0, 0],
            [0, 0, -0.1, 0],
            [-0.25, 0, 0, 0],
            [0, -1, 0, 0],
            [0, 0, 0, 1],
        ]
    )
    assert manifest["steps"] == len(keys) and manifest["episodes"] == 1
    assert torch.allclose(steps["action"], expected)
    assert steps["step"].tolist() == list(range(len(keys)))
    assert steps["next", "terminated"][:, 0].tolist() == [False] * (len(keys) - 1) + [True]
    assert manifest["source"] == "human" and manifest["demonstrator"] == "teleop"
    assert (manifest["domain"], manifest["seed"], manifest["k"], manifest["particles"]) == (
        "stalk",
        0,
        "1.0",
        PARTICLES,
    )
    assert manifest["keys"]["particles/states"]["shape"] == [PARTICLES, 6]
    recorded = {k if isinstance(k, str) else tuple(k) for k in steps.keys(True, True)}
    assert set(record_keys("stalk")) <= recorded


def test_discarded_episode_is_not_written_and_a_crash_keeps_finished_ones(tmp_path):
    out = tmp_path / "demos"
    session = _stalk(out)
    session.run([key_event("up"), key_event("up"), key_event("backspace")])
    assert not out.exists() and session.discarded == 1 and session.steps == []

    def crashing_source():
        yield from (key_event("up"), key_event("space"), key_event("up"), key_event("q"))
        raise RuntimeError("simulated crash mid-episode")

    with pytest.raises(RuntimeError, match="simulated crash"):
        session.run(crashing_source())
    assert len(session.steps) == 2  # the running episode, lost with the crash
    steps, manifest = load_dataset(out)
    assert manifest["episodes"] == 1 and manifest["steps"] == 2 and manifest["discarded"] == 1
    assert torch.allclose(steps["action"], torch.tensor([[1.0, 0, 0, 0], [0, 0, 0, 1]]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]  # no .partial / .old left behind

    # a later session appends after the stored episode
    again = _stalk(out, seed=1)
    again.run([key_event("space")])
    steps, manifest = load_dataset(out)
    assert manifest["episodes"] == 2 and steps["episode"].tolist() == [0, 0, 1] and manifest["seed"] == 1


def test_refuses_to_append_to_another_kind_of_dataset(tmp_path):
    scripted = TensorDict({"action": torch.zeros(2, 4)}, [2])
    write_dataset(
        tmp_path / "scripted", [scripted], {"domain": "stalk", "source": "scripted", "k": "1.0", "particles": 32}
    )
    with pytest.raises(ValueError, match="source='scripted'"):
        _stalk(tmp_path / "scripted")
    _stalk(tmp_path / "human").run([key_event("space")])
    with pytest.raises(ValueError, match="k='1.0'.*k='0:1'"):
        _stalk(tmp_path / "human", k="0:1")
    with pytest.raises(ValueError, match="domain='stalk'"):
        make_session(get_task("door"), tmp_path / "human")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not a beacon_rl dataset"):
        _stalk(tmp_path / "other")
    with pytest.raises(ValueError, match="--particles must be >= 1"):
        make_session(get_task("stalk"), tmp_path / "new", particles=0)
    with pytest.raises(ValueError, match="stalk setting"):
        make_session(get_task("door"), tmp_path / "new", k="0.5")


def test_stalk_screenshot_and_hidden_truth(tmp_path):
    session = _stalk(tmp_path / "demos")
    session.run([key_event("up"), key_event("up"), key_event("q")])
    hidden = _screenshot(session, tmp_path / "hidden.png")
    _assert_not_blank(hidden)
    session.view.show_truth = True
    shown = _screenshot(session, tmp_path / "shown.png")
    assert (hidden != shown).any(axis=-1).sum() > 100  # the true stalk appears only with show_truth


def test_door_episode_opens_the_door_and_is_saved(tmp_path):
    session = make_session(get_task("door"), tmp_path / "door", seed=3)
    base = session.env.base_env
    latch_sign, handle_sign = torch.sign(base.thresholds[0]).tolist()
    pressed = []

    def press(name):
        pressed.append(name)
        assert len(pressed) < 200
        return session.step(session.handle_key(pygame.key.key_code(name)))

    def go_to(target):
        while True:
            dx, dy = (torch.tensor(target) - session.td["proprio"][0, :2]).tolist()
            if abs(dx) <= 1.0 and abs(dy) <= 1.0:
                return
            press(("right" if dx > 0 else "left") if abs(dx) > 1.0 else ("up" if dy > 0 else "down"))

    def turn(angle_key, sign):
        while float(session.td[angle_key][0]) * sign < 92.0:
            press("q" if sign > 0 else "e")

    go_to(base.config.latch_pos)
    press("g")
    assert int(session.td["grasp"][0]) == 1 and float(session.td["proprio"][0, 3]) == 1.0
    turn("latch_angle", latch_sign)
    press("g")  # release: the latch holds its angle
    go_to(base.config.handle_pos)
    press("g")
    assert int(session.td["grasp"][0]) == 2
    turn("handle_angle", handle_sign)
    _assert_not_blank(_screenshot(session, tmp_path / "door.png"))
    while session.saved == 0:
        record = press("space")
    assert bool(record["next", "terminated"][0]) and bool(record["next", "metrics", "success"][0])

    steps, manifest = load_dataset(tmp_path / "door")
    assert manifest["steps"] == len(pressed) and manifest["domain"] == "door" and manifest["source"] == "human"
    assert manifest["k"] is None and "particles" not in manifest
    action = steps["action"]
    first_grasp = pressed.index("g")
    assert (action[:first_grasp, 3] == -1).all() and action[first_grasp, 3] == 1  # the grip level follows the toggle
    moves = [i for i, name in enumerate(pressed) if name in ("right", "left", "up", "down")]
    unit = {"right": (2.0, 0.0), "left": (-2.0, 0.0), "up": (0.0, 2.0), "down": (0.0, -2.0)}
    assert torch.equal(action[moves, :2], torch.tensor([unit[pressed[i]] for i in moves]))
    assert (action[[i for i, n in enumerate(pressed) if n == "space"], 4] == 1).all()
    # the successful handle turn told the latch belief its direction
    n = steps["belief"].shape[-1] // 4
    latch = steps["belief"][-1, : 2 * n]
    assert float(latch[n:].sum() if latch_sign > 0 else latch[:n].sum()) > 0.99


def test_cli_lists_keys_and_runs_from_the_event_queue(tmp_path, capsys):
    assert COMMANDS["teleop"] == "beacon_rl.cli.teleop"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["teleop", "--help"])
    text = capsys.readouterr().out
    assert "BACKSPACE" in text and "deploy sensor" in text and "grasp / release" in text
    pygame.display.init()
    for name in ("up", "space", "up", "escape"):  # the real loop reads pygame's event queue
        pygame.event.post(key_event(name))
    argv = ["teleop", "--domain", "stalk", "--out", str(tmp_path / "cli"), "--particles", str(PARTICLES)]
    assert main(argv + ["--keep-failed"]) == 0 and "saved 1 episodes (1 failed)" in capsys.readouterr().out
    steps, manifest = load_dataset(tmp_path / "cli")
    assert manifest["steps"] == 2 and manifest["source"] == "human"


def test_truncated_episode_is_not_saved_and_counts_as_discarded(tmp_path):
    from beacon_rl.envs.stalk_align import StalkAlignConfig
    from beacon_rl.experts.teleop import TeleopSession
    from beacon_rl.tasks import make_recording_env

    env = make_recording_env("stalk", 1, StalkAlignConfig(max_steps=3), seed=0, particles=PARTICLES)
    info = {"seed": 0, "k": "1.0", "particles": PARTICLES}
    session = TeleopSession(env, get_task("stalk"), tmp_path / "demos", info, keep_failed=True)
    session.run([key_event("down")] * 3)
    assert not (tmp_path / "demos").exists() and session.discarded == 1 and "truncated" in session.message
    session.run([key_event("space")])
    _, manifest = load_dataset(tmp_path / "demos")
    assert manifest["episodes"] == 1 and manifest["steps"] == 1 and manifest["discarded"] == 1


def test_a_failed_deploy_is_shown_and_not_stored_unless_keep_failed(tmp_path):
    from beacon_rl.tasks import env_config, make_demonstrator

    out = tmp_path / "demos"
    session = _stalk(out, keep_failed=False)
    session.run([key_event("space")])  # deploy at once: the sensor misses the stalk
    assert session.message.startswith("FAILED (not inserted") and "not saved" in session.message
    assert not out.exists() and (session.saved, session.discarded) == (0, 1)
    expert = make_demonstrator("stalk", "privileged", env_config("stalk", 1.0))  # steers to the hidden truth
    while session.saved == 0:
        session.step(expert(session.td.clone())["action"][0])
    assert session.message.startswith("SUCCESS (inserted")
    _, manifest = load_dataset(out)
    assert (manifest["episodes"], manifest["successful"], manifest["failed"], manifest["discarded"]) == (1, 1, 0, 1)
    keeping = _stalk(out, seed=1)  # --keep-failed: the failure is stored and counted
    keeping.run([key_event("space")])
    steps, manifest = load_dataset(out)
    assert (manifest["episodes"], manifest["successful"], manifest["failed"], manifest["discarded"]) == (2, 1, 1, 1)
    assert not bool(steps["next", "metrics", "success"][-1]) and keeping.message.startswith("FAILED")
