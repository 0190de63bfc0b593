"""The belief-reading door demonstrator: how far it turns, when it switches direction, and that it opens doors."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from beacon_rl.envs.latched_door import HANDLE, LATCH, NONE, LatchedDoorConfig, past_threshold
from beacon_rl.experiments.rollouts import first_episodes
from beacon_rl.experts.door_belief import BeliefDoorExpert
from beacon_rl.experts.door_oracle import OracleDoorExpert
from beacon_rl.tasks import make_recording_env
from beacon_rl.tasks.stats import episode_outcomes

CONFIG = LatchedDoorConfig()
H = 6  # bins per direction with the default 12: inner edges 60, 65, ..., 85, outer edges 65, ..., 90


def _obs(
    held, latch_belief, handle_belief=None, latch=0.0, handle=0.0, ee=None, closed=None, is_init=False, after=None
):
    """An observation; `after`: the expert's output at the previous step, whose state it carries on."""
    b = len(held)
    uniform = torch.full((b, 2 * H), 1 / (2 * H))
    held_t = torch.tensor(held)
    parts = {LATCH: CONFIG.latch_pos, HANDLE: CONFIG.handle_pos, NONE: (-12.0, 0.0)}
    xy = torch.tensor([parts[h] for h in held]) if ee is None else torch.tensor(ee)
    closed_t = (held_t != NONE).float() if closed is None else torch.tensor(closed)
    return TensorDict(
        {
            "proprio": torch.cat((xy, torch.zeros(b, 1), closed_t[:, None]), -1),
            "grasp": held_t[:, None],
            "latch_angle": torch.full((b, 1), latch),
            "handle_angle": torch.full((b, 1), handle),
            "belief": torch.cat((latch_belief, uniform if handle_belief is None else handle_belief), -1),
            "attempt_H": torch.zeros(b, 1, dtype=torch.bool),
            "is_init": torch.full((b, 1), is_init),
            **({} if after is None else {"expert": after["next", "expert"]}),
        },
        [b],
    )


def _side(ccw: float, b: int = 1) -> torch.Tensor:
    """A part belief with probability `ccw` spread evenly on the CCW bins, the rest on the CW bins."""
    return torch.cat((torch.full((b, H), (1 - ccw) / H), torch.full((b, H), ccw / H)), -1)


def test_cover_is_the_outer_edge_of_the_farthest_bin_with_mass():
    expert = BeliefDoorExpert(CONFIG)
    belief = torch.zeros(3, 2 * H)
    belief[0, H + 0], belief[0, H + 2] = 0.5, 0.5  # CCW [60, 65) and [70, 75): turn to 75
    belief[1, H - 1], belief[1, H + 5] = 0.5, 0.5  # CW [-65, -60) and CCW [85, 90); CW side: 65
    belief[2, :H] = 1 / H  # nothing CCW: the whole range, 90
    cover = expert.cover(belief, torch.tensor([1.0, -1.0, 1.0]))
    assert cover.tolist() == [75.0, 65.0, 90.0]


def test_turns_the_latch_the_more_likely_way_a_margin_past_the_mass():
    expert = BeliefDoorExpert(CONFIG, seed=0, handle_first=0.0)
    td = expert(_obs([LATCH, LATCH, LATCH], torch.cat((_side(0.2), _side(0.8), _side(0.8))), latch=0.0, is_init=True))
    # most likely CW / CCW: full rotation steps of 7.5 deg; the grip stays closed on the latch
    assert td["action"][:, 2].tolist() == [-7.5, 7.5, 7.5] and td["action"][:, 3].tolist() == [1.0, 1.0, 1.0]
    td = expert(_obs([LATCH], _side(0.8), latch=92.0, is_init=True))
    assert td["action"][0, 2].item() == 3.0  # the last 3 degrees to 95: the cover (90) and the 5 degree margin


def test_a_failed_attempt_switches_direction_and_a_tie_keeps_it():
    expert = BeliefDoorExpert(CONFIG, seed=0, handle_first=0.0)
    td = expert(_obs([LATCH], _side(0.8), is_init=True))  # commits to CCW
    # a tie (e.g. one failure on each side) keeps the committed direction
    td = expert(_obs([LATCH], _side(0.5), latch=30.0, after=td))
    assert td["action"][0, 2].item() == 7.5
    # latch at +95, a failed handle turn: P(CCW) = 0.05 / 0.55; the expert releases the handle and heads back
    td = expert(_obs([HANDLE], _side(0.05 / 0.55), latch=95.0, after=td))
    assert td["action"][0, 3].item() == -1.0 and td["action"][0, 1].item() == 2.0  # open, move up towards the latch
    assert expert(_obs([LATCH], _side(0.05 / 0.55), latch=95.0, after=td))["action"][0, 2].item() == -7.5


def test_handle_turn_pull_and_approach():
    expert = BeliefDoorExpert(CONFIG, seed=0, handle_first=0.0)
    latch_ccw = _side(1.0)
    td = expert(
        _obs(
            [HANDLE, HANDLE, NONE, NONE],
            latch_ccw.expand(4, -1),
            _side(1.0, 4),
            latch=95.0,
            handle=89.5,
            ee=[CONFIG.handle_pos, CONFIG.handle_pos, (-12.0, 0.0), (9.0, -7.5)],
            closed=[1.0, 1.0, 0.0, 0.0],
            is_init=True,
        )
    )
    # short of the cover (90): turn on towards 95 (cover + margin), no pull yet
    assert td["action"][0, 2].item() == 5.5 and td["action"][0, 4].item() == 0.0
    # env 2 is free and far from the handle: open gripper, full-speed step towards it
    assert td["action"][2].tolist() == [2.0, -2.0, 0.0, -1.0, 0.0]
    # env 3 is 1.8 cm from the handle, within reach: it steps onto the handle first (closing there, not at the radius)
    assert td["action"][3].tolist() == [-1.0, 1.5, 0.0, -1.0, 0.0]
    td = expert(_obs([HANDLE], latch_ccw, _side(1.0), latch=95.0, handle=90.0, is_init=True))
    assert td["action"][0].tolist() == [0.0, 0.0, 5.0, 1.0, 1.0]  # past the cover: pull while turning on
    td = expert(_obs([HANDLE], latch_ccw, _side(1.0), latch=95.0, handle=95.0, after=td))
    assert td["action"][0].tolist() == [0.0, 0.0, 0.0, 1.0, 1.0]  # the margin reached: hold and pull


def test_handle_first_tries_the_handle_once_then_sets_the_latch():
    expert = BeliefDoorExpert(CONFIG, seed=0, handle_first=1.0)
    td = expert(_obs([NONE], _side(0.5), is_init=True))
    assert td["action"][0, 1].item() == -2.0  # from (-12, 0) down towards the handle, not up to the latch
    td = expert(_obs([HANDLE], _side(0.5), after=td))
    assert td["action"][0, 2].abs().item() == 7.5 and td["action"][0, 4].item() == 0.0  # one try, no pull
    tried = _obs([HANDLE], _side(0.5), after=td)
    tried["attempt_H"][:] = True  # the try happened (it failed: the latch is at 0)
    td = expert(tried)
    assert td["action"][0, 3].item() == -1.0 and td["action"][0, 1].item() == 2.0  # release, up to the latch
    assert expert(_obs([NONE], _side(0.5), ee=[CONFIG.handle_pos], after=td))["action"][0, 1].item() == 2.0  # done


def test_is_init_redraws_the_tie_break():
    expert = BeliefDoorExpert(CONFIG, seed=1, handle_first=0.0)
    firsts = []
    for _ in range(8):
        firsts.append(expert(_obs([LATCH] * 16, _side(0.5, 16), is_init=True))["action"][:, 2].sign())
    draws = torch.stack(firsts)
    assert set(draws.unique().tolist()) == {-1.0, 1.0} and not (draws == draws[0]).all()


def test_opens_at_least_95_percent_of_a_seeded_batch():
    env = make_recording_env("door", 64, CONFIG, seed=123)
    with torch.no_grad():
        episodes = first_episodes(env, BeliefDoorExpert(CONFIG, seed=7))
    metrics = episode_outcomes(episodes).get("metrics")
    assert len(episodes) == 64
    assert metrics["success"].float().mean() >= 0.95
    assert metrics["steps"].max() < CONFIG.max_steps


def test_the_state_lives_in_the_tensordict_and_only_reset_rows_redraw_it():
    expert = BeliefDoorExpert(CONFIG, seed=3)
    env = make_recording_env("door", 6, CONFIG, seed=0).append_transform(expert.make_tensordict_primer())
    td = env.reset()
    assert (td["expert", "latch_dir"] == 0).all()  # the primer's placeholder; the policy draws at is_init
    td, td_next = env.step_and_maybe_reset(expert(td))
    directions = td_next["expert", "latch_dir"].clone()
    assert set(directions.tolist()) <= {-1.0, 1.0} and torch.equal(td["next", "expert", "latch_dir"], directions)
    reset = torch.tensor([True, False, True, False, False, False])
    after = env.reset(td_next.set("_reset", reset[:, None]))
    assert after["is_init"][:, 0].tolist() == reset.tolist()
    assert (after["expert", "latch_dir"][reset] == 0).all() and torch.equal(
        after["expert", "latch_dir"][~reset], directions[~reset]
    )
    with pytest.raises(ValueError, match="make_tensordict_primer"):
        expert(after.exclude("expert"))  # mid-episode rows need their state


def _run(env, td, expert, on_step=None):
    """Steps every env's first episode to its end; returns success [B] (on_step sees each ("next") td)."""
    b = env.batch_size[0]
    env.append_transform(expert.make_tensordict_primer())  # td (reset before) starts without it: all is_init
    done, success = torch.zeros(b, dtype=torch.bool), torch.zeros(b, dtype=torch.bool)
    with torch.no_grad():
        for _ in range(CONFIG.max_steps):
            td = env.step(expert(td))
            if on_step is not None:
                on_step(td["next"], ~done)
            new = td["next", "done"][:, 0] & ~done
            success |= new & td["next", "metrics", "success"][:, 0]
            done |= new
            if done.all():
                break
            td = step_mdp(td)
    assert done.all()
    return success


def test_opens_99_percent_of_200_doors_from_randomized_initial_conditions():
    """Margins and recovery: the end effector anywhere, the gripper closed on nothing or open, the latch
    already turned anywhere in its range; the demonstrator still opens the doors."""
    env = make_recording_env("door", 200, CONFIG, seed=11)
    base, gen = env.base_env, torch.Generator().manual_seed(5)
    td = env.reset()
    base.ee = (torch.rand(200, 2, generator=gen) * 2 - 1) * CONFIG.workspace
    base.gripper_closed = torch.rand(200, generator=gen) < 0.5
    base.latch_angle = (torch.rand(200, generator=gen) * 2 - 1) * CONFIG.part_limit
    td.update(base._observation().select("proprio", "latch_angle"))
    assert _run(env, td, BeliefDoorExpert(CONFIG, seed=3)).float().mean() >= 0.99


def test_oracle_belief_is_one_hot_on_the_thresholds_fine_bin():
    oracle = OracleDoorExpert(CONFIG)  # 0.5 degree bins: 60 per direction
    belief = oracle.certain_belief(torch.tensor([[60.0, -90.0], [72.3, -60.2]]))
    assert belief.shape == (2, 240) and (belief.sum(-1) == 2).all()
    # CCW 60 -> bin 60 (first CCW bin); CW 90 -> bin 0 (farthest CW); 72.3 -> 60 + 24; -60.2 -> 59 - 0
    assert belief.nonzero()[:, 1].tolist() == [60, 120 + 0, 84, 120 + 59]
    cover = oracle.expert.cover(belief[:, :120], torch.tensor([1.0, 1.0]))
    assert cover.tolist() == [60.5, 72.5]  # the threshold rounded up to the bin's outer edge


def test_oracle_margin_defaults_to_the_widest_the_part_limit_allows():
    """The oracle's targets move with each door's thresholds, so it keeps the widest margin that stays
    inside the part limit: 100 - 90 = 10 degrees here, while the belief demonstrator keeps 5."""
    assert OracleDoorExpert(CONFIG).expert.margin == CONFIG.part_limit - CONFIG.threshold_max == 10.0
    assert OracleDoorExpert(CONFIG, margin=2.0).expert.margin == 2.0
    assert BeliefDoorExpert(CONFIG).margin == 5.0


def _failed_attempts(counts):
    """A step hook counting failed attempts, and those that a locked part explains (not a slip)."""

    def check(nxt, live):
        thresholds = nxt["truth", "thresholds"]
        latch_open = past_threshold(nxt["latch_angle"][:, 0], thresholds[:, 0])
        handle_open = past_threshold(nxt["handle_angle"][:, 0], thresholds[:, 1])
        failed_h = nxt["attempt_H"][:, 0] & ~nxt["o_H"][:, 0] & live
        failed_d = nxt["attempt_D"][:, 0] & ~nxt["o_D"][:, 0] & live
        counts["failed"] += int(failed_h.sum() + failed_d.sum())
        counts["not_a_slip"] += int((failed_h & ~latch_open).sum() + (failed_d & ~(latch_open & handle_open)).sum())

    return check


def test_oracle_fails_an_attempt_only_through_a_slip():
    """Every failed handle turn happens with the latch unlocked, every failed pull with both parts unlocked."""
    for expert, slips_only in ((OracleDoorExpert(CONFIG), True), (BeliefDoorExpert(CONFIG, seed=3), False)):
        env = make_recording_env("door", 100, CONFIG, seed=21)
        counts = {"failed": 0, "not_a_slip": 0}
        assert _run(env, env.reset(), expert, _failed_attempts(counts)).all()
        if slips_only:
            assert counts["failed"] > 0 and counts["not_a_slip"] == 0  # slips happen (eps = 0.1), nothing else
        else:
            assert counts["not_a_slip"] > 0  # the belief reader explores: its failures are evidence


def test_scripted_policies_are_registered_and_unknown_names_are_clear():
    from beacon_rl.envs.stalk_align import StalkAlignConfig
    from beacon_rl.experts.billiard import BilliardSearch
    from beacon_rl.experts.door_probe import DoorProbe
    from beacon_rl.experts.stalk_probe import ProbeScript
    from beacon_rl.files import UserError
    from beacon_rl.tasks import get_task, make_scripted_policy

    scripted = [(d, name) for d in ("door", "stalk") for name in sorted(get_task(d).scripted_policies)]
    assert scripted == [("door", "probe"), ("stalk", "billiard"), ("stalk", "probe")]
    stalk = StalkAlignConfig()
    billiard = make_scripted_policy("stalk", "billiard", stalk, seed=3)
    assert isinstance(billiard, BilliardSearch) and billiard.speed == stalk.max_translation
    assert isinstance(make_scripted_policy("stalk", "probe", stalk), ProbeScript)
    assert isinstance(make_scripted_policy("door", "probe", CONFIG), DoorProbe)
    with pytest.raises(UserError, match="no scripted policy 'billiard' for domain 'door'; known: probe"):
        make_scripted_policy("door", "billiard", CONFIG)
