"""The stalk's re-planning events: a touch on this step, False at reset, only for the envs that touched."""

import torch
from torchrl.envs.utils import check_env_specs

from beacon_rl.tasks import env_config, make_recording_env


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
