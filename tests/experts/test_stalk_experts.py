import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules import get_primers_from_module

from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv, encode_stalk
from beacon_rl.experts.stalk_belief import BeliefStalkExpert, belief_moments
from beacon_rl.experts.stalk_belief_markov import MISS_DEPTH, MarkovianBeliefStalkExpert, end_extents, first_touch
from beacon_rl.experts.stalk_control import insertion_action, move_towards
from beacon_rl.experts.stalk_privileged import PrivilegedStalkExpert
from beacon_rl.experts.stalk_probe import ProbeScript
from beacon_rl.tasks import make_demonstrator
from beacon_rl.transforms.particle_belief import ParticleBelief

N_PARTICLES = 300


def belief_env(k, num_envs, seed=0, expert=None):
    """The stalk env with InitTracker and the particle filter, plus the primer of `expert`'s state if it keeps one."""
    env = StalkAlignEnv(StalkAlignConfig(k=k), num_envs=num_envs, seed=seed)
    primer = get_primers_from_module(expert, warn=False) if expert is not None else None
    return TransformedEnv(env, Compose(InitTracker(), ParticleBelief(N_PARTICLES, seed=seed), *filter(None, [primer])))


def first_episodes(env, expert, max_steps=400):
    """Per-env (success, steps, contacts) of each env's first episode, and every action taken."""
    B = env.batch_size[0]
    primer = get_primers_from_module(expert, warn=False)
    if primer is not None:
        env.append_transform(primer)
    td = env.reset()
    finished = torch.zeros(B, dtype=torch.bool)
    success, steps, contacts = torch.zeros(B, dtype=torch.bool), torch.zeros(B), torch.zeros(B)
    actions = []
    for t in range(1, max_steps + 1):
        td = expert(td)
        actions.append(td["action"].clone())
        td, next_td = env.step_and_maybe_reset(td)
        done = td["next", "done"].reshape(-1) & ~finished
        success = torch.where(done, td["next", "metrics", "success"].reshape(-1), success)
        contacts = torch.where(done, td["next", "contacts"].reshape(-1).float(), contacts)
        steps = torch.where(done, float(t), steps)
        finished |= done
        if finished.all():
            break
        td = next_td
    return success, steps, contacts, torch.stack(actions)


def assert_in_bounds(actions, config):
    low = torch.tensor([-config.max_translation, -config.max_translation, -config.max_rotation, 0.0])
    high = -low
    high[3] = 1.0
    assert (actions >= low - 1e-6).all() and (actions <= high + 1e-6).all()


# ------------------------------------------------------------------ control
def test_move_towards_hand_computed():
    config = StalkAlignConfig()
    pose = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, math.pi / 2]])
    target = torch.tensor([[3.0, 4.0, 0.5], [1.0, 1.5, math.pi / 2 - 0.05]])
    # row 0: world (3, 4) scaled to length 1, turn clipped to 0.1; row 1: world (0, 0.5) is local (0.5, 0)
    expected = torch.tensor([[0.6, 0.8, 0.1], [0.5, 0.0, -0.05]])
    torch.testing.assert_close(move_towards(pose, target, config), expected, atol=1e-6, rtol=0)


def test_insertion_action_deploys_on_the_line_and_goes_to_the_pre_approach_pose_off_it():
    config = StalkAlignConfig()
    centre, phi, radius = torch.zeros(2, 2), torch.zeros(2), torch.ones(2)
    # stalk along x at the origin: the normal facing a gripper below it is +y (theta = pi/2)
    pose = torch.tensor([[0.0, -1.3, math.pi / 2], [2.0, -12.0, math.pi / 2]])
    action = insertion_action(pose, torch.tensor([-1, -1]), centre, phi, radius, config)
    torch.testing.assert_close(action[0], torch.tensor([0.0, 0.0, 0.0, 1.0]))
    # row 1: 2 cm off the line, so it heads for the pre-approach pose (0, -(1 + 5 + 1.5)) = world (-2, 4.5):
    # in the gripper frame (theta = pi/2) that is local (4.5, 2), scaled to length 1
    torch.testing.assert_close(
        action[1], torch.tensor([4.5, 2.0, 0.0, 0.0]) / torch.tensor([math.hypot(4.5, 2.0)] * 3 + [1.0])
    )


def test_belief_moments_hand_computed():
    def state(x, y, phi_deg):
        return encode_stalk(
            torch.tensor([x, y]), torch.tensor(2.0), torch.tensor(math.radians(phi_deg)), torch.tensor(1.0)
        )

    # axis near x (phi = +-10 deg): midpoints 1 cm either side along it, none across; phi spread 10 deg
    states = torch.stack((state(1.0, 0.0, 10.0), state(-1.0, 0.0, -10.0)))[None]
    m = belief_moments(states, torch.tensor([[0.5, 0.5]]))
    torch.testing.assert_close(m["phi"], torch.tensor([0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(m["std_along"], torch.tensor([1.0]))
    torch.testing.assert_close(m["std_across"], torch.tensor([0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(m["std_phi"], torch.tensor([math.radians(10.0)]))
    # across the wrap: 89 deg and -89 deg are 2 deg apart around 90 deg
    wrapped = belief_moments(torch.stack((state(0, 0, 89.0), state(0, 0, -89.0)))[None], torch.tensor([[0.5, 0.5]]))
    assert abs(abs(math.degrees(wrapped["phi"].item())) - 90.0) < 1e-3
    torch.testing.assert_close(wrapped["std_phi"], torch.tensor([math.radians(1.0)]), atol=1e-5, rtol=0)


# --------------------------------------------------------------- privileged
def test_privileged_expert_succeeds_on_hand_placed_scenes():
    config = StalkAlignConfig()
    env = StalkAlignEnv(config, num_envs=4, seed=0)
    env.reset()
    phis = torch.tensor([0.0, 30.0, -60.0, 89.0]).deg2rad()
    truth = encode_stalk(
        torch.tensor([[0.0, 0.0], [2.0, -1.0], [-3.0, 2.0], [0.0, 3.0]]),
        torch.tensor([3.0, 1.0, 2.0, 3.0]),
        phis,
        torch.tensor([2.0, 1.0, 1.5, 2.0]),
    )
    # start poses 11-14 cm away, off the normal and turned away from it
    pose = torch.tensor([[4.0, -12.0, 1.2], [6.0, -10.0, 2.0], [3.0, -8.0, 1.8], [-13.0, 5.0, 0.4]])
    td = env.place(truth, pose)
    expert = PrivilegedStalkExpert(config)
    done = torch.zeros(4, dtype=torch.bool)
    for _ in range(100):
        td = expert(td)
        td = env.step(td)["next"]
        done |= td["done"].reshape(-1)
        if done.all():
            break
    assert done.all()
    assert td["metrics", "success"].all()


def test_privileged_expert_succeeds_on_a_seeded_batch_within_bounds():
    config = StalkAlignConfig(k=1.0)
    env = TransformedEnv(StalkAlignEnv(config, num_envs=32, seed=3), InitTracker())
    success, steps, contacts, actions = first_episodes(env, PrivilegedStalkExpert(config))
    assert success.float().mean() >= 0.95
    assert steps.max() < 60
    assert_in_bounds(actions, config)


def test_privileged_expert_on_the_initial_estimate_fails_at_k1_and_succeeds_at_k01():
    rates = {}
    for k in (0.1, 1.0):
        config = StalkAlignConfig(k=k)
        env = TransformedEnv(StalkAlignEnv(config, num_envs=32, seed=4), InitTracker())
        rates[k] = first_episodes(env, PrivilegedStalkExpert(config, source="estimate"))[0].float().mean()
    assert rates[0.1] >= 0.9 and rates[1.0] <= 0.5


def test_privileged_expert_rejects_an_unknown_source():
    with pytest.raises(ValueError, match="source"):
        PrivilegedStalkExpert(StalkAlignConfig(), source="belief")


# ------------------------------------------------------------------- belief
def test_belief_expert_commits_at_k01_and_probes_at_k1():
    config_tight, config_wide = StalkAlignConfig(k=0.1), StalkAlignConfig(k=1.0)
    tight = first_episodes(belief_env(0.1, 16, seed=5), BeliefStalkExpert(config_tight, seed=5))
    wide = first_episodes(belief_env(1.0, 16, seed=5), BeliefStalkExpert(config_wide, seed=5))
    assert tight[0].float().mean() >= 0.9
    assert tight[1].mean() < 25 and tight[2].mean() <= 2.0  # few steps, few contacts
    assert wide[2].mean() > tight[2].mean() + 3  # probes: more contacts on the same seeds
    assert wide[1].mean() > 2 * tight[1].mean()
    assert_in_bounds(tight[3], config_tight)
    assert_in_bounds(wide[3], config_wide)


def test_belief_expert_is_deterministic_for_a_seed():
    config = StalkAlignConfig(k=1.0)

    def actions(expert_seed):
        expert = BeliefStalkExpert(config, seed=expert_seed)
        env = belief_env(1.0, 6, seed=7, expert=expert)
        td = env.reset()
        out = []
        for _ in range(60):
            td = expert(td)
            out.append(td["action"].clone())
            td = env.step_and_maybe_reset(td)[1]
        return torch.stack(out)

    first = actions(0)
    torch.testing.assert_close(first, actions(0), rtol=0, atol=0)
    assert not torch.equal(first, actions(1))  # the seed draws the slide side and probe order


def test_belief_expert_reinitialises_the_rows_that_start():
    config = StalkAlignConfig(k=1.0)
    expert = BeliefStalkExpert(config, seed=0)
    env = belief_env(1.0, 4, seed=8, expert=expert)
    td = env.reset()
    for _ in range(30):
        td = expert(td)
        td = env.step_and_maybe_reset(td)[1]
    assert (td["expert", "steps"] == 30).all()  # the state at t, carried by the env
    td["is_init"] = torch.tensor([[True], [False], [False], [False]])
    after = expert(td)["next", "expert"]
    assert after["steps"].tolist() == [1, 31, 31, 31]
    assert not after["committed"][0]


def test_the_untimed_commit_rule_reads_the_belief_alone():
    """Both rules need std along < 0.4 cm and across < 1 cm; the angle's std must be under 4 deg (belief) or
    8 deg (belief_untimed); at 300 steps `belief` commits whatever its belief, `belief_untimed` never does."""
    config = StalkAlignConfig(k=1.0)
    timed = make_demonstrator("stalk", "belief", config)
    untimed = make_demonstrator("stalk", "belief_untimed", config)
    # per env two equally weighted particles on one midpoint (std along = across = 0), axes at +-spread:
    # std_phi = spread exactly (test_belief_moments_hand_computed)
    spreads = [3.0, 6.0, 10.0]
    phi = torch.tensor([[math.radians(s), -math.radians(s)] for s in spreads])
    states = encode_stalk(torch.tensor([0.0, 20.0]).expand(3, 2, 2), torch.full((3, 2), 2.0), phi, torch.ones(3, 2))

    def committed(expert, steps):
        td = TensorDict(
            {
                "gripper": torch.tensor([[0.0, 0.0, 0.0, 1.0]]).expand(3, 4),  # far below, facing +y
                "contact": torch.full((3, 1), -1.0),
                "is_init": torch.tensor([[steps == 0]]).expand(3, 1),
                ("particles", "states"): states,
                ("particles", "weights"): torch.full((3, 2), 0.5),
                **{("expert", name): spec.zero((3,)) for name, spec in expert.state_spec.items()},
            },
            batch_size=[3],
        )
        td["expert", "steps"] = torch.full((3,), steps)
        return expert(td)["next", "expert", "committed"].tolist()

    assert committed(timed, steps=0) == [True, False, False]
    assert committed(untimed, steps=0) == [True, True, False]
    assert committed(timed, steps=300) == [True, True, True]
    assert committed(untimed, steps=300) == [True, True, False]
    assert committed(untimed, steps=399) == [True, True, False]


def test_belief_expert_errors():
    config = StalkAlignConfig()
    with pytest.raises(ValueError, match="commit_after"):
        BeliefStalkExpert(config, commit_after=config.max_steps)
    td = belief_env(1.0, 2).reset()
    del td["is_init"]
    with pytest.raises(ValueError, match="InitTracker"):
        BeliefStalkExpert(config)(td)
    td = belief_env(1.0, 2).reset()
    td["is_init"] = torch.tensor([[True], [False]])
    with pytest.raises(ValueError, match="mid-episode"):
        BeliefStalkExpert(config)(td)


# ---------------------------------------------------------- markovian belief
def test_end_extents_and_first_touch_hand_computed():
    # one capsule along the frame axis (dev = 0): midpoint 0.5 along, 2 cm deep, d = 2, r = 1
    states = encode_stalk(torch.tensor([[0.5, 2.0]]), torch.tensor([2.0]), torch.tensor([0.0]), torch.tensor([1.0]))[
        None
    ]
    m = {"w": torch.ones(1, 1), "dev": torch.zeros(1, 1)}
    along, across = torch.tensor([[0.5]]), torch.tensor([[2.0]])
    # +axis end: 0.5 + d/2 + r = 2.5; -axis end: d/2 + r - 0.5 = 1.5
    torch.testing.assert_close(end_extents(along, states, m), torch.tensor([[2.5], [1.5]]))
    # a tip at lateral 0.5 meets the side (2 - r = 1), at 2.0 the end cap 0.5 past the axis end
    # (2 - sqrt(1 - 0.25)), at 3.0 nothing (MISS_DEPTH)
    hits = torch.stack(
        [first_touch(along, across, states, m["dev"], torch.full((2, 1), tip))[0, 0, 0] for tip in (0.5, 2.0, 3.0)]
    )
    torch.testing.assert_close(hits, torch.tensor([1.0, 2.0 - math.sqrt(0.75), MISS_DEPTH]))
    # tilted by dev = 0.1 rad: the side at lateral l is at across - (l - along) * sin(dev) / cos(dev) - r / cos(dev)
    tilted = first_touch(along, across, states, torch.tensor([[0.1]]), torch.tensor([[1.0], [1.0]]))[0, 0, 0]
    expected = 2.0 - 0.5 * math.tan(0.1) - 1.0 / math.cos(0.1)
    assert abs(tilted.item() - expected) < 0.02  # the capsule is sampled at TOUCH_SAMPLES disks


@pytest.mark.slow
def test_markovian_belief_expert_commits_at_k01_and_probes_at_k1():
    config_tight, config_wide = StalkAlignConfig(k=0.1), StalkAlignConfig(k=1.0)
    tight = first_episodes(belief_env(0.1, 16, seed=5), MarkovianBeliefStalkExpert(config_tight))
    wide = first_episodes(belief_env(1.0, 16, seed=5), MarkovianBeliefStalkExpert(config_wide))
    assert tight[0].float().mean() >= 0.9
    assert tight[1].mean() < 25 and tight[2].mean() <= 2.0  # few steps, few contacts
    assert wide[0].float().mean() >= 0.5
    assert wide[2].mean() > tight[2].mean() + 3  # probes: more contacts on the same seeds
    assert wide[1].mean() > 2 * tight[1].mean()
    assert_in_bounds(tight[3], config_tight)
    assert_in_bounds(wide[3], config_wide)


def test_markovian_belief_expert_is_markovian():
    """Its action is a function of the current gripper, contact and belief only: no state, no random draw.

    The same steps fed in another order, as one batch, or twice, give the same actions row by row.
    """
    config = StalkAlignConfig(k=1.0)
    env = belief_env(1.0, 4, seed=7)
    expert = MarkovianBeliefStalkExpert(config)
    td = env.reset()
    steps = []
    for _ in range(40):
        td = expert(td)
        steps.append(td.select("gripper", "contact", "particles", "action").clone())
        td = env.step_and_maybe_reset(td)[1]
    recorded = torch.cat(steps)  # [160]: 40 steps of 4 envs
    shuffled = recorded[torch.randperm(recorded.shape[0], generator=torch.Generator().manual_seed(0))]
    again = MarkovianBeliefStalkExpert(config)(shuffled.exclude("action").clone())
    torch.testing.assert_close(again["action"], shuffled["action"], rtol=0, atol=1e-5)
    assert recorded["action"][:, :2].abs().sum(-1).gt(0).float().mean() > 0.9  # it moves on nearly every step


def test_markovian_belief_expert_needs_the_particle_belief():
    td = TransformedEnv(StalkAlignEnv(StalkAlignConfig(), num_envs=2), InitTracker()).reset()
    with pytest.raises(ValueError, match="ParticleBelief"):
        MarkovianBeliefStalkExpert(StalkAlignConfig())(td)


def test_probe_script_carries_its_phase_in_the_tensordict_and_restarts_on_is_init():
    config = StalkAlignConfig()
    probe, step = ProbeScript(config), config.max_translation
    start = TensorDict(contact=torch.full((2, 1), -1), is_init=torch.ones(2, 1, dtype=torch.bool), batch_size=[2])
    out = probe(start)
    assert out["action"][:, 0].tolist() == [step, step]  # both approach
    # env 0 touches: it backs off by its one approach step; env 1 starts a new episode and approaches again
    td = TensorDict(
        contact=torch.tensor([[1], [-1]]),
        is_init=torch.tensor([[False], [True]]),
        expert=out["next", "expert"],
        batch_size=[2],
    )
    out = probe(td)
    assert out["action"][:, 0].tolist() == [-step, step]
    assert out["next", "expert", "approached"].tolist() == [1, 0] and out["next", "expert", "count"].tolist() == [0, 1]
