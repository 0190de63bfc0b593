"""StalkAlignEnv: specs, contact labels vs pymunk and geometry, blocking, metrics by hand, resets, seeds, gym."""

import math

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from beacon_rl.envs import STALK_ALIGN_GYM_ID, StalkAlignConfig, StalkAlignEnv, render_stalk
from beacon_rl.envs.geometry import capsule_axis, capsule_gripper_distance, gripper_segments
from beacon_rl.envs.stalk_align import PymunkContact, stalk_clearance


def stalk(cx, cy, d, phi_deg, r):
    phi = math.radians(phi_deg)
    return torch.tensor([cx, cy, d, math.cos(2 * phi), math.sin(2 * phi), r])


def act(env, dx=0.0, dy=0.0, dth=0.0, e=0.0):
    action = torch.tensor([dx, dy, dth, e]).expand(*env.batch_size, 4).clone()
    return env.step(TensorDict({"action": action}, batch_size=env.batch_size))["next"]


def rollout(env, seed, steps=30):
    env.set_seed(seed)
    actions = torch.rand(steps, *env.batch_size, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    actions[..., 3] = 0.0
    td = env.reset()
    out = []
    for a in actions:
        td["action"] = a
        td = env.step(td)
        out.append(td["next"].clone())
        td = td["next"]
    return torch.stack(out)


@pytest.mark.parametrize("batch", [1, 8])
def test_check_env_specs(batch):
    check_env_specs(StalkAlignEnv(num_envs=batch, seed=0), seed=0)


# gripper at the origin facing +x: palm x = 0, y in [-3, 3]; fingers y = +-3, x in [0, 5]
CONTACT_SCENES = [
    ("palm, exactly at the surface", stalk(1.0, 0.0, 2.0, 90, 1.0), 1),
    ("left finger from outside", stalk(2.5, 4.0, 2.0, 0, 1.0), 0),
    ("left finger from inside the U", stalk(2.5, 1.5, 1.0, 0, 1.5), 0),
    ("right finger from outside", stalk(2.5, -4.0, 2.0, 0, 1.0), 2),
    ("corner: finger nearer (0.5) than palm (0.8)", stalk(0.8, 2.5, 0.0, 0, 1.0), 0),
    ("far", stalk(20.0, 0.0, 2.0, 30, 1.5), -1),
    ("gap of 0.01 cm in front of the palm", stalk(1.01, 0.0, 2.0, 90, 1.0), -1),
]


@pytest.mark.parametrize("name,state,expected", CONTACT_SCENES, ids=[s[0] for s in CONTACT_SCENES])
def test_contact_labels_on_hand_built_poses(name, state, expected):
    env = StalkAlignEnv(num_envs=1, seed=0)
    pose = torch.zeros(3)
    obs = env.place(truth_state=state[None], pose=pose[None])
    segments = gripper_segments(pose, env.config.gripper)
    axis = torch.stack(capsule_axis(state.double())).numpy()
    assert obs["contact"].item() == expected
    assert (
        PymunkContact(env.config.contact_tolerance).label(axis, state[5].item(), segments.double().numpy()) == expected
    )


def test_contact_matches_pymunk_and_geometry_on_random_near_poses():
    """Broad-phase + pymunk == direct pymunk == nearest segment by geometry, for gaps around zero.

    The radius of each random stalk is set so that its smallest gap is delta in
    [-tol/2, 2 tol] (the env never penetrates deeper); a quarter of the rows stay far.
    """
    g = torch.Generator().manual_seed(0)
    B, tol = 400, StalkAlignConfig().contact_tolerance
    env = StalkAlignEnv(num_envs=B, seed=0)
    phi = torch.rand(B, generator=g) * math.pi
    truth = torch.cat(
        (
            torch.rand(B, 2, generator=g) * 8 - 4,
            torch.rand(B, 1, generator=g) * 2,
            torch.cos(2 * phi)[:, None],
            torch.sin(2 * phi)[:, None],
            torch.zeros(B, 1),
        ),
        dim=1,
    )
    pose = torch.cat((torch.rand(B, 2, generator=g) * 4 - 2, torch.rand(B, 1, generator=g) * 2 * math.pi), dim=1)
    segments = gripper_segments(pose, env.config.gripper)
    dist = capsule_gripper_distance(truth, segments)
    delta = torch.rand(B, generator=g) * 2.5 * tol - 0.5 * tol
    delta[: B // 4] = 0.5
    truth[:, 5] = dist.amin(-1) - delta
    keep = truth[:, 5] > 0.05
    truth, pose, segments, dist = truth[keep], pose[keep], segments[keep], dist[keep]
    env = StalkAlignEnv(num_envs=len(truth), seed=0)
    labels = env.place(truth_state=truth, pose=pose)["contact"][:, 0]
    probe = PymunkContact(tol)
    axes = torch.stack(capsule_axis(truth.double()), dim=1).numpy()
    direct = torch.tensor([probe.label(a, s[5].item(), q) for a, s, q in zip(axes, truth, segments.double().numpy())])
    gap = dist - truth[:, 5:6]
    touching = gap.amin(-1) <= tol
    assert (labels == direct).all()
    assert ((labels != -1) == touching).all()
    # nearest segment; at the shared palm/finger corner both are nearest up to float32 noise
    chosen = gap.gather(1, labels.clamp_min(0)[:, None])[:, 0]
    assert (chosen[touching] - gap.amin(-1)[touching] < 1e-5).all()
    assert set(labels.tolist()) == {-1, 0, 1, 2}


def test_move_into_stalk_stops_at_surface():
    env = StalkAlignEnv(num_envs=1, seed=0)
    env.reset()
    truth = stalk(3.3, 0.0, 2.0, 90, 1.0)  # surface at x = 2.3 in front of the palm
    env.place(truth_state=truth[None], pose=torch.zeros(1, 3))
    xs = []
    for _ in range(5):
        obs = act(env, dx=1.0)
        xs.append(obs["gripper"][0, 0].item())
    assert xs[:2] == pytest.approx([1.0, 2.0], abs=1e-6)
    assert xs[2] == pytest.approx(2.3, abs=1e-3) and xs[2] <= 2.3 + 1e-6
    assert xs[3:] == pytest.approx([xs[2]] * 2, abs=1e-4)
    clearance = stalk_clearance(truth, env._pose[0], env.config.gripper).min().item()
    assert -1e-5 <= clearance < 1e-3
    assert obs["contact"].item() == 1 and obs["contacts"].item() == 1


def test_random_motion_never_penetrates():
    g = torch.Generator().manual_seed(2)
    B = 64
    env = StalkAlignEnv(num_envs=B, seed=3)
    env.reset()
    env.place(truth_state=stalk(4.0, 0.0, 2.0, 90, 1.5).expand(B, 6), pose=torch.zeros(B, 3))
    worst = math.inf
    touched = 0
    for _ in range(40):
        a = torch.rand(B, 4, generator=g) * 2 - 1
        a[:, 0] = a[:, 0].abs()  # push towards the stalk
        a[:, 2] *= 0.1
        a[:, 3] = 0
        obs = env.step(TensorDict({"action": a}, batch_size=[B]))["next"]
        worst = min(worst, stalk_clearance(env._truth, env._pose, env.config.gripper).min().item())
        touched += (obs["contact"] != -1).sum().item()
    assert worst >= -1e-5
    assert touched > 0


# gripper at the origin facing +x; (state, dist by hand, align by hand, inserted, success)
METRIC_SCENES = [
    (stalk(3.0, 0.5, 2.0, 80, 1.0), 0.5, 10.0, True, True),  # u . axis = cos 80 deg -> asin = 10 deg
    (stalk(3.0, 0.5, 2.0, 60, 1.0), 0.5, 30.0, True, False),  # misaligned
    (stalk(6.3, 1.6, 1.4, 90, 1.0), 1.6, 0.0, True, False),  # ray end (6, 0) is 0.95 < r from the axis; off-centre 1.6
    (stalk(9.0, 0.0, 2.0, 90, 1.0), 0.0, 0.0, False, False),  # surface at 8 cm, sensor reaches 6
]


@pytest.mark.parametrize("state,dist,align,inserted,success", METRIC_SCENES)
def test_metrics_on_hand_built_poses(state, dist, align, inserted, success):
    env = StalkAlignEnv(num_envs=1, seed=0)
    env.reset()
    before = env.place(truth_state=state[None], pose=torch.zeros(1, 3))
    assert before["contact"].item() == -1
    assert not before["metrics", "deployed"].item() and not before["metrics", "inserted"].item()
    obs = act(env, e=1.0)
    assert obs["metrics", "dist_cm"].item() == pytest.approx(dist, abs=1e-5)
    assert obs["metrics", "align_deg"].item() == pytest.approx(align, abs=1e-3)
    assert obs["metrics", "deployed"].item()
    assert obs["metrics", "inserted"].item() == inserted
    assert obs["metrics", "success"].item() == success
    assert obs["reward"].item() == float(success)
    assert obs["terminated"].item() and obs["done"].item() and not obs["truncated"].item()


def test_truncation_at_max_steps():
    env = StalkAlignEnv(StalkAlignConfig(max_steps=3), num_envs=2, seed=0)
    td = env.rollout(10, lambda td: td.set("action", torch.zeros(2, 4)))
    assert td.shape == (2, 3)
    assert td["next", "truncated"][:, -1].all() and not td["next", "terminated"].any()


def test_start_pose_from_estimate():
    """k = 0: 10 cm from the centre along the normal with y <= 0, facing the centre."""
    env = StalkAlignEnv(StalkAlignConfig(k=0.0), num_envs=256, seed=0)
    obs = env.reset()
    truth, g = obs["truth", "state"], obs["gripper"]
    phi = 0.5 * torch.atan2(truth[:, 4], truth[:, 3])
    rel = g[:, :2] - truth[:, :2]
    assert torch.allclose(rel.norm(dim=-1), torch.full((256,), 10.0), atol=1e-4)
    assert torch.allclose(rel[:, 0] * torch.cos(phi) + rel[:, 1] * torch.sin(phi), torch.zeros(256), atol=1e-4)
    assert (rel[:, 1] <= 1e-5).all()
    assert torch.allclose(g[:, 2:], -rel / 10.0, atol=1e-4)
    assert (obs["contact"] == -1).all()


def test_partial_reset_changes_only_masked_row():
    env = StalkAlignEnv(StalkAlignConfig(k=(0.0, 1.0)), num_envs=4, seed=0)
    td = env.reset()
    td = act(env, dx=0.5, dth=0.05)
    mask = torch.tensor([[False], [True], [False], [False]])
    new = env.reset(td.clone().set("_reset", mask))
    for key in ["gripper", ("truth", "state"), ("prior", "estimate"), ("prior", "k")]:
        same = (new[key] == td[key]).all(-1)
        assert same.tolist() == [True, False, True, True], key
    assert (env._steps == torch.tensor([1, 0, 1, 1])).all()


def test_same_seed_same_rollout_and_different_seed_differs():
    env = StalkAlignEnv(num_envs=3)
    a, b, c = rollout(env, 7), rollout(env, 7), rollout(env, 8)
    assert (a == b).all()
    assert not torch.equal(a["truth", "state"], c["truth", "state"])
    assert not torch.equal(a["gripper"], c["gripper"])


def test_k_zero_estimate_is_truth():
    obs = StalkAlignEnv(StalkAlignConfig(k=0.0), num_envs=16, seed=0).reset()
    assert torch.equal(obs["prior", "estimate"], obs["truth", "state"])
    assert (obs["prior", "std"] == 0).all() and (obs["prior", "k"] == 0).all()


def test_k_scales_the_estimate_noise():
    prior_std = torch.tensor(StalkAlignConfig().prior_std)
    obs = StalkAlignEnv(StalkAlignConfig(k=0.5), num_envs=4000, seed=0).reset()
    assert torch.allclose(obs["prior", "std"], 0.5 * prior_std.expand(4000, 5))
    err = obs["prior", "estimate"][:, :2] - obs["truth", "state"][:, :2]
    assert err.std(0).tolist() == pytest.approx([1.25, 1.25], rel=0.06)


def test_k_range_drawn_per_episode():
    env = StalkAlignEnv(StalkAlignConfig(k=(0.2, 0.9)), num_envs=8, seed=0)
    k1 = env.reset()["prior", "k"]
    k2 = env.reset()["prior", "k"]
    assert ((k1 >= 0.2) & (k1 <= 0.9)).all() and ((k2 >= 0.2) & (k2 <= 0.9)).all()
    assert not torch.equal(k1, k2) and k1.unique().numel() == 8
    assert torch.allclose(env.reset()["prior", "std"][:, 0:1] / 2.5, env._k)


def test_gymnasium_env_passes_check_env():
    env = gymnasium.make(STALK_ALIGN_GYM_ID)
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert obs["gripper"].dtype == np.float32 and obs["gripper"].shape == (4,)
    assert obs["contact"].dtype == np.int64 and "truth_state" in info
    obs, reward, terminated, truncated, info = env.step(np.array([0, 0, 0, 1], dtype=np.float32))
    assert terminated and isinstance(reward, float) and "success" in info["metrics"]


def test_render_highlights_touching_segment_and_draws_particles():
    env = StalkAlignEnv(num_envs=1, seed=0)
    env.reset()
    env.place(truth_state=stalk(1.0, 0.0, 2.0, 90, 1.0)[None], pose=torch.zeros(1, 3))
    frame = env.render(0)
    assert frame.shape == (400, 400, 3) and frame.dtype == np.uint8
    red = (frame[..., 0] > 200) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
    assert red.sum() > 50
    particles = stalk(0.0, 5.0, 2.0, 0, 1.0).expand(20, 6)
    td = TensorDict({"particles": {"states": particles, "weights": torch.full((20,), 0.05)}}, batch_size=[])
    with_particles = env.render(0, td[None])
    assert (with_particles != frame).any(-1).sum() > 50
    plain = render_stalk(torch.zeros(3), stalk(20.0, 0.0, 2.0, 0, 1.0), contact=-1)
    assert not ((plain[..., 0] > 200) & (plain[..., 1] < 60)).any()


@pytest.mark.parametrize(
    "make,match",
    [
        (lambda: StalkAlignConfig(k=1.5), "k must lie in"),
        (lambda: StalkAlignConfig(k=-0.1), "k must lie in"),
        (lambda: StalkAlignConfig(k=(0.8, 0.2)), "lo > hi"),
        (lambda: StalkAlignEnv(num_envs=0), "num_envs must be >= 1"),
        (lambda: StalkAlignConfig(radius_range=(2.0, 1.0)), "radius_range"),
    ],
)
def test_bad_config_raises(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.parametrize(
    "action,match",
    [(torch.zeros(2, 3), "action must have shape"), (torch.tensor([[0.0, float("nan"), 0, 0]] * 2), "NaN")],
)
def test_bad_action_raises(action, match):
    env = StalkAlignEnv(num_envs=2, seed=0)
    env.reset()
    with pytest.raises(ValueError, match=match):
        env.step(TensorDict({"action": action}, batch_size=[2]))
