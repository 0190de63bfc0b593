"""The stalk's re-planning events: a touch on this step, False at reset, only for the envs that touched."""

import ast
from pathlib import Path

import torch
from torchrl.envs.utils import check_env_specs

import beacon_rl
from beacon_rl.tasks import env_config, get_task, make_recording_env
from beacon_rl.transforms.contact_events import REPLAN_EVENT_KEY, ContactEvents
from beacon_rl.transforms.door_features import DoorEvents


def test_a_touch_is_an_event_for_the_env_that_touched_only():
    env = make_recording_env("stalk", 2, env_config("stalk", 0.1), 0, particles=16)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert not td["replan_event"].any()
    # both grippers face their stalk: env 0 pushes forward into it until it touches, env 1 stays put
    events, contacts = [], []
    for _ in range(40):
        action = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
        td = env.step(td.set("action", action))["next"]
        events.append(td["replan_event"][:, 0].clone())
        contacts.append(td["contact"][:, 0].clone())
    events, contacts = torch.stack(events), torch.stack(contacts)
    assert torch.equal(events, contacts >= 0)
    assert events[:, 0].any() and not events[:, 1].any()


def test_the_event_key_is_spelled_once_in_the_package():
    """Both domains' event transforms write the one constant, and the tasks hand that constant on."""
    literals = [
        path.name
        for path in Path(beacon_rl.__file__).parent.rglob("*.py")
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Constant) and node.value == "replan_event"
    ]
    assert literals == ["contact_events.py"]
    assert ContactEvents().out_key == DoorEvents().out_key == REPLAN_EVENT_KEY
    assert get_task("stalk").event_key == get_task("door").event_key == REPLAN_EVENT_KEY
