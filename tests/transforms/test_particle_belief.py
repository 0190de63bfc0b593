"""The stalk particle filter: eq. 1-2 by hand, manifold sampling, recovery, convergence, TorchRL plumbing."""

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import Compose, TransformedEnv

from beacon_rl.envs import StalkAlignConfig, StalkAlignEnv
from beacon_rl.envs.geometry import (
    GripperGeometry,
    capsule_gripper_distance,
    gripper_segments,
    stalk_params,
    stalk_state,
)
from beacon_rl.seeding import env_generators
from beacon_rl.transforms import ParticleBelief, ParticleFilter, contact_log_likelihood
from beacon_rl.transforms.particle_belief import (
    FilterDraws,
    effective_sample_size,
    regularised_bandwidth,
    systematic_resample,
)
from beacon_rl.transforms.resampling import systematic_draw

GEO = GripperGeometry(palm_width=6.0, finger_length=5.0)
AT_ORIGIN = torch.tensor([[0.0, 0.0, 1.0, 0.0]])  # gripper at (0, 0) facing +x: palm x = 0, fingers y = +-3


def _capsule(cx, cy, d, phi, r):
    return stalk_state(torch.tensor([cx, cy, d, phi, r]))


def _gripper(x, y, theta):
    return torch.tensor([[x, y, math.cos(theta), math.sin(theta)]])


def _sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


# particles with known nearest segment and axis distance (sigma_c = 0.1):
HAND_SET = torch.stack(
    [
        _capsule(1.0, 0.0, 0.0, 0.0, 1.0),  # circle touching the palm: d_min = 1 = r, k_hat = 1
        _capsule(1.2, 0.0, 0.0, 0.0, 1.0),  # 0.2 cm clear of the palm: d_min = 1.2
        _capsule(2.5, 2.1, 0.0, 0.0, 1.0),  # 0.1 cm into the left finger (y = 3): d_min = 0.9, k_hat = 0
        _capsule(0.0, 0.0, 2.0, 0.0, 0.5),  # axis (-1, 0)-(1, 0) crosses the palm: d_min = 0
        _capsule(3.0, 0.0, 2.0, 0.0, 0.5),  # axis (2, 0)-(4, 0): 2 cm from the palm, 3 from the fingers
    ]
)
ALPHA = [_sigmoid(0.0), _sigmoid(-2.0), _sigmoid(1.0), _sigmoid(5.0), _sigmoid(-15.0)]
K_HAT = [1, 1, 0, 1, 1]


# the surface (two-sided) contact term 2 sigmoid(-|x|) of the same particles, x = 0, -2, 1, 5, -15
SURFACE = [1.0, 0.238406, 0.537883, 0.013386, 6.1180e-7]


@pytest.mark.parametrize("z", [-1, 0, 1, 2])
def test_likelihood_eq_1_2_by_hand(z):
    eps = 0.1
    expected = [
        1 - a if z < 0 else (a if k == z else a * eps) for a, k in zip(ALPHA, K_HAT)
    ]  # alpha: 0.5, 0.1192, 0.7311, 0.9933, 3.06e-7
    log_lik = contact_log_likelihood(HAND_SET[None], AT_ORIGIN, torch.tensor([z]), GEO, 0.1, eps, surface=False)
    assert log_lik.shape == (1, 5)
    assert torch.allclose(log_lik.exp()[0], torch.tensor(expected), rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("z", [-1, 0, 1, 2])
def test_surface_likelihood_by_hand(z):
    """A contact scores 1 on the surface and falls off both inside (x = 1, 5) and outside; no contact is eq. 1's."""
    eps = 0.1
    expected = [1 - a if z < 0 else (c if k == z else c * eps) for a, c, k in zip(ALPHA, SURFACE, K_HAT)]
    log_lik = contact_log_likelihood(HAND_SET[None], AT_ORIGIN, torch.tensor([z]), GEO, 0.1, eps)
    assert torch.allclose(log_lik.exp()[0], torch.tensor(expected), rtol=1e-4, atol=1e-9)
    if z == 1:  # the particle the palm cuts 0.5 cm into (x = 5) scored 0.99 under eq. 1, above the touching one's 0.5
        assert log_lik[0, 3] < log_lik[0, 0] == 0.0


def test_likelihood_is_batched_per_env_and_handles_epsilon_zero():
    states = HAND_SET.expand(3, 5, 6)
    grippers = torch.cat((AT_ORIGIN, AT_ORIGIN, _gripper(-20.0, 0.0, 0.0)))  # env 2: gripper 20 cm away
    log_lik = contact_log_likelihood(states, grippers, torch.tensor([1, 0, -1]), GEO, 0.1, 0.0, surface=False)
    lik = log_lik.exp()
    assert torch.allclose(lik[0], torch.tensor([ALPHA[0], ALPHA[1], 0.0, ALPHA[3], ALPHA[4]]), rtol=1e-4, atol=1e-9)
    assert torch.allclose(lik[1], torch.tensor([0.0, 0.0, ALPHA[2], 0.0, 0.0]), rtol=1e-4, atol=1e-9)
    assert torch.allclose(lik[2], torch.ones(5), atol=1e-6)
    assert not torch.isnan(log_lik).any()


def _draws(seed: int, rows: int) -> FilterDraws:
    return FilterDraws(env_generators(seed, rows), torch.float32, None)


def test_systematic_resampling_counts():
    weights = torch.tensor([[0.5, 0.25, 0.25, 0.0], [0.0, 0.0, 0.0, 1.0]])
    for seed in range(5):
        idx = systematic_resample(weights, 4, _draws(seed, 2))
        assert idx[0].tolist() == [0, 0, 1, 2]  # one offset per row: exactly N w_i copies when N w_i is whole
        assert idx[1].tolist() == [3, 3, 3, 3]
    assert torch.allclose(effective_sample_size(weights), torch.tensor([1 / 0.375, 1.0]))


def test_systematic_draw_is_the_search_over_its_positions():
    # the O(N) draw against its definition: particle i for every u_j = (offset + j) / num * sum(w) in [cdf_(i-1), cdf_i)
    g = torch.Generator().manual_seed(3)
    for n, num, dtype in [(1000, 1000, torch.float32), (1000, 100, torch.float32), (37, 250, torch.float64)]:
        weights = torch.rand(64, n, generator=g, dtype=dtype) ** 4 * (torch.rand(64, n, generator=g) < 0.7)
        weights[:, n // 2] += 1e-3
        offset = torch.rand(64, generator=g, dtype=dtype)
        cdf = weights.cumsum(-1)
        positions = (offset[:, None] + torch.arange(num, dtype=dtype)) / num * cdf[:, -1:]
        searched = torch.searchsorted(cdf, positions, right=True).clamp(max=n - 1)
        assert torch.equal(systematic_draw(weights, num, offset), searched)


def _truth():
    return _capsule(1.0, -0.5, 2.0, math.radians(80.0), 1.2)


def _touch_sequence():
    """Gripper poses and contacts of straight approaches from several directions until first contact."""
    truth = _truth()[None]
    poses = []
    for angle_deg in (0.0, 180.0, 20.0, 160.0, -15.0, 195.0, 90.0, -90.0):
        a = math.radians(angle_deg)
        heading = torch.tensor([math.cos(a), math.sin(a)])
        for lateral in (-1.5, 1.5):
            start = truth[0, :2] - 9.0 * heading + lateral * torch.tensor([-heading[1], heading[0]])
            for step in range(60):
                xy = start + 0.25 * step * heading
                g = torch.tensor([[xy[0], xy[1], math.cos(a), math.sin(a)]])
                pose = torch.tensor([[xy[0], xy[1], a]])
                dist = capsule_gripper_distance(truth, gripper_segments(pose, GEO))
                d_min, k = dist.min(-1)
                contact = torch.where(d_min <= truth[:, 5], k, -1)
                poses.append((g, contact))
                if contact.item() >= 0:
                    break
    return poses


def test_filter_converges_on_a_known_stalk_and_keeps_the_truth():
    pf = ParticleFilter(400, gripper=GEO)
    gen = _draws(0, 1)
    truth = _truth()[None]
    std = torch.tensor([[1.5, 1.5, 0.5, math.radians(20.0), 0.25]])
    estimate = stalk_state(stalk_params(truth) + torch.tensor([[1.2, -1.0, 0.4, 0.2, 0.15]]))
    states, weights = pf.initial(estimate, std, gen)

    def centre_error(states, weights):
        mean = (weights[..., None] * states).sum(1)
        return (mean[0, :2] - truth[0, :2]).norm().item()

    prior_error = centre_error(states, weights)
    contacts = 0
    for gripper, contact in _touch_sequence():
        states, weights, ess, recovered = pf.update(states, weights, gripper, contact, estimate, std, gen)
        contacts += int(contact.item() >= 0)
        assert torch.isclose(weights.sum(), torch.tensor(1.0), atol=1e-4) and torch.isfinite(weights).all()
        # the truth stays inside the cloud: within 4 sigma of the weighted centre, in each axis
        mean = (weights[..., None] * states).sum(1)
        sd = (weights[..., None] * (states - mean[:, None]).square()).sum(1).sqrt()
        assert ((truth[0, :2] - mean[0, :2]).abs() < 4 * sd[0, :2] + 0.05).all()
    assert contacts == 16
    assert centre_error(states, weights) < prior_error / 4, (prior_error, centre_error(states, weights))


def test_manifold_particles_touch_the_segment_and_keep_the_filter_fed():
    pf = ParticleFilter(200, manifold_fraction=0.25, resample_below=0.0, gripper=GEO)
    gen = _draws(1, 1)
    estimate = _capsule(6.0, 0.0, 2.0, math.radians(90.0), 1.0)[None]  # belief centred 6 cm ahead of the palm
    std = torch.tensor([[0.3, 0.3, 0.1, 0.05, 0.05]])
    states, weights = pf.initial(estimate, std, gen)
    contact = torch.tensor([1])  # yet the palm touches: almost no particle predicts it
    new, new_w, _, recovered = pf.update(states, weights, AT_ORIGIN, contact, estimate, std, gen)
    moved = ~(new == states).all(-1)[0]
    assert moved.sum() == 50
    segments = gripper_segments(torch.tensor([0.0, 0.0, 0.0]), GEO)
    to_palm = capsule_gripper_distance(new[0, moved], segments)[:, 1]
    assert torch.allclose(to_palm, new[0, moved, 5], atol=1e-4)  # their surface just touches the palm
    # mixture weights: the manifold component explains the contact, so it takes nearly all the mass
    assert new_w[0, moved].sum() > 0.99
    assert not recovered.item()  # the belief gave the contact an evidence of ~8e-5 > min_evidence


def test_adversarial_contact_recovers_with_finite_normalised_weights():
    pf = ParticleFilter(100, manifold_fraction=0.0, gripper=GEO)
    gen = _draws(2, 2)
    estimate = _capsule(20.0, 20.0, 4.0, 0.0, 2.0)[None].expand(2, 6)  # every particle ~25 cm away
    std = torch.full((2, 5), 0.1)
    states, weights = pf.initial(estimate, std, gen)
    # env 1: the palm crosses every particle's axis, P(none) ~ sigmoid(-20)
    grippers = torch.cat((AT_ORIGIN, _gripper(20.0, 20.0, 0.0)))
    contact = torch.tensor([1, -1])  # env 0: palm contact nobody predicts; env 1: "none" nobody predicts
    new, new_w, ess, recovered = pf.update(states, weights, grippers, contact, estimate, std, gen)
    assert recovered.tolist() == [True, True]
    assert torch.isfinite(new).all() and torch.isfinite(new_w).all()
    assert torch.allclose(new_w.sum(-1), torch.ones(2), atol=1e-5)
    assert torch.isfinite(ess).all()
    # env 0 was re-seeded on the palm's contact manifold
    to_palm = capsule_gripper_distance(new[0], gripper_segments(torch.tensor([0.0, 0.0, 0.0]), GEO))[:, 1]
    assert torch.allclose(to_palm, new[0, :, 5], atol=1e-3)


PRIOR_STD = torch.tensor([[2.5, 2.5, 0.5, math.radians(25.0), 0.25]])  # StalkAlignConfig's, k = 1


def test_spread_floor_is_the_prior_shrunk_to_the_sensor_width():
    floor = ParticleFilter(10, sigma_c=0.1).spread_floor(torch.cat((PRIOR_STD, torch.zeros(1, 5))))
    # shrink = 0.1 / 2.5 = 0.04: (0.1, 0.1, 0.02, 2 * 0.04 * 25 deg, the same, 0.01); a zero prior has a zero floor
    pair = 2 * 0.04 * math.radians(25.0)
    torch.testing.assert_close(floor[0], torch.tensor([0.1, 0.1, 0.02, pair, pair, 0.01]))
    assert floor[1].abs().max() == 0


def _collapsed_cloud(n, copies_of, jitter, gen):
    """n particles: copies of the given states plus Gaussian jitter (cm and encoding units)."""
    states = copies_of.repeat(n // copies_of.shape[0], 1)
    return (states + jitter * torch.randn(states.shape, generator=gen))[None]


def test_a_collapsed_cloud_is_detected_and_recovered_though_its_ess_is_full():
    # the reported failure: N = 200 holding 4 distinct particles with centre std 0.005 cm, 1 cm off the truth,
    # entropy at the floor; the gripper is far away ("none" for every particle): uniform weights, ESS = N
    pf, gen = ParticleFilter(200, gripper=GEO), torch.Generator().manual_seed(0)
    truth = _truth()
    four = torch.stack([truth + torch.tensor([1.0 + 0.006 * (i % 2), 0.006 * (i // 2), 0, 0, 0, 0]) for i in range(4)])
    states = _collapsed_cloud(200, four, 1e-4, gen)
    weights = torch.full((1, 200), 1 / 200)
    far, none = _gripper(-30.0, 0.0, 0.0), torch.tensor([-1])
    new, new_w, ess, recovered = pf.update(states, weights, far, none, truth[None], PRIOR_STD, _draws(0, 1))
    assert ess.item() == pytest.approx(200, rel=1e-4)
    assert recovered.item()
    spread = (new_w[..., None] * (new - (new_w[..., None] * new).sum(1, keepdim=True)).square()).sum(1).sqrt()
    assert spread[0, :2].min() > 1.0  # re-drawn from the prior (std 2.5 cm)


def test_a_narrow_cloud_is_roughened_at_the_floor():
    # copies of two states 0.6 floor apart in c_x (so not collapsed), all mass on 20 of them (ESS 20):
    # resampling jitters every coordinate by roughening x floor, even those in which the cloud has no spread at all
    pf = ParticleFilter(400, gripper=GEO, roughening=0.1)
    floor = pf.spread_floor(PRIOR_STD)[0]
    truth = _truth()
    pair = torch.stack((truth, truth + torch.tensor([0.6 * floor[0].item(), 0, 0, 0, 0, 0])))
    states = pair.repeat(200, 1)[None]
    weights = torch.zeros(1, 400).index_fill_(1, torch.arange(20), 1 / 20)
    far, none = _gripper(-30.0, 0.0, 0.0), torch.tensor([-1])
    new, _, ess, recovered = pf.update(states, weights, far, none, truth[None], PRIOR_STD, _draws(1, 1))
    assert ess.item() == pytest.approx(20, rel=1e-4) and not recovered.item()
    jitter = new.std(1)[0, [1, 2, 5]]  # c_y, d, r: every resampled particle sits at one of the two states
    torch.testing.assert_close(jitter, 0.1 * floor[[1, 2, 5]], rtol=0.15, atol=0)


def test_the_default_roughening_is_half_the_regularised_bandwidth():
    # h = (4 / ((d + 2) N))^(1 / (d + 4)) / 2 with d = 5: N = 1000 -> (4 / 7000)^(1/9) / 2 = 0.436177 / 2
    assert regularised_bandwidth(1000) == pytest.approx(0.218088, abs=1e-6)
    assert regularised_bandwidth(200) == pytest.approx(0.260793, abs=1e-6)
    assert ParticleFilter(5000).roughening_scale == pytest.approx(0.182377, abs=1e-6)
    assert ParticleFilter(1000, roughening=0.1).roughening_scale == 0.1


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"likelihood": "one-sided"}, "likelihood"),
        ({"repeat_tolerance": -1.0}, "repeat_tolerance"),
        ({"num_particles": 0}, "num_particles"),
        ({"sigma_c": 0.0}, "sigma_c"),
        ({"sigma_c": -1.0}, "sigma_c"),
        ({"epsilon": 1.5}, "epsilon"),
        ({"epsilon": -0.1}, "epsilon"),
        ({"manifold_fraction": 2.0}, "manifold_fraction"),
        ({"resample_below": -0.5}, "resample_below"),
        ({"roughening": -1.0}, "roughening"),
        ({"collapse_below": 1.5}, "collapse_below"),
        ({"min_evidence": 1.0}, "min_evidence"),
    ],
)
def test_bad_parameters_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ParticleBelief(**kwargs)


def _env(batch, n=64, seed=0, k=1.0, max_steps=400):
    base = StalkAlignEnv(StalkAlignConfig(k=k, max_steps=max_steps), num_envs=batch, seed=seed)
    return TransformedEnv(base, Compose(ParticleBelief(n, gripper=base.config.gripper, seed=seed)))


def test_partial_reset_changes_only_the_reset_env():
    env = _env(4)
    td = env.reset()
    before = td.get(("particles", "states")).clone()
    td.set("_reset", torch.tensor([[False], [True], [False], [False]]))
    after = env.reset(td).get(("particles", "states"))
    assert torch.equal(after[[0, 2, 3]], before[[0, 2, 3]])
    assert not torch.equal(after[1], before[1])


def test_reset_hook_masks_the_rows_itself():
    # called directly (no EnvBase to restore the other rows), only the "_reset" row is redrawn
    belief = ParticleBelief(16, gripper=GEO, seed=0)
    estimate = _capsule(0.0, 0.0, 2.0, 0.0, 1.0).expand(3, 6)
    prior = TensorDict({"prior": {"estimate": estimate, "std": torch.full((3, 5), 0.5)}}, batch_size=[3])
    first = belief._reset(None, prior.clone())
    first.set(("belief_info", "ess"), torch.tensor([[3.0], [4.0], [5.0]]))
    first.set("_reset", torch.tensor([[False], [True], [False]]))
    second = belief._reset(first, prior.clone())
    states, old = second.get(("particles", "states")), first.get(("particles", "states"))
    assert torch.equal(states[[0, 2]], old[[0, 2]])
    assert not torch.equal(states[1], old[1])
    assert second.get(("belief_info", "ess")).flatten().tolist() == [3.0, 16.0, 5.0]


BELIEF_KEYS = [("particles", "states"), ("particles", "weights"), ("belief_info", "ess"), ("belief_info", "recovered")]


@pytest.mark.parametrize("batch", [2, None])
def test_forward_refilters_a_recorded_rollout_to_the_same_beliefs(batch):
    # [B, T] with 5-step episodes auto-reset inside 12 steps, or one env's episode [T]
    env = _env(batch or 1, n=48, seed=5, max_steps=5)
    actions = _probe_actions(1, batch or 1)[0]
    recorded = env.rollout(12, lambda td: td.set("action", actions), break_when_any_done=False)
    recorded = recorded if batch else recorded[0]
    assert recorded.get(("next", "done")).any() and recorded.get(("next", "contact")).ge(0).any()
    offline = recorded.exclude(*BELIEF_KEYS, *[("next", *k) for k in BELIEF_KEYS])
    out = ParticleBelief(48, gripper=env.base_env.config.gripper, seed=5)(offline)
    for key in BELIEF_KEYS:
        torch.testing.assert_close(out.get(key), recorded.get(key))
        torch.testing.assert_close(out.get(("next", *key)), recorded.get(("next", *key)))


def _probe_actions(steps, batch):
    return [torch.tensor([[0.8, 0.3 * ((t % 5) - 2), 0.0, 0.0]]).expand(batch, 4) for t in range(steps)]


def _rollout(seed):
    env = _env(2, seed=seed)
    td = env.reset()
    clouds = [td.get(("particles", "states")).clone()]
    for action in _probe_actions(12, 2):
        td.set("action", action)
        td = env.step(td)["next"].clone()
        clouds.append(td.get(("particles", "states")))
    return torch.stack(clouds)


def test_same_seed_same_particles():
    assert torch.equal(_rollout(3), _rollout(3))
    assert not torch.equal(_rollout(3), _rollout(4))


def test_transform_writes_declared_keys_each_step():
    env = _env(3, n=32)
    forward = TensorDictModule(
        lambda g: torch.tensor([0.8, 0.0, 0.0, 0.0]).expand(g.shape[0], 4), ["gripper"], ["action"]
    )
    td = env.rollout(15, forward)
    for key, shape in [
        (("next", "particles", "states"), (3, 15, 32, 6)),
        (("next", "particles", "weights"), (3, 15, 32)),
        (("next", "belief_info", "ess"), (3, 15, 1)),
        (("next", "belief_info", "recovered"), (3, 15, 1)),
    ]:
        assert td.get(key).shape == shape
    w = td.get(("next", "particles", "weights"))
    assert torch.allclose(w.sum(-1), torch.ones(3, 15), atol=1e-4)
    assert td.get(("next", "contact")).ge(0).any()  # the probe touched the stalk at least once


def test_a_filter_rows_draws_do_not_depend_on_its_batch():
    from beacon_rl.tasks import env_config, make_recording_env

    config, seeds, filter_seeds = env_config("stalk", 1.0), [3, 4, 5], [30, 40, 50]
    batch = make_recording_env("stalk", 3, config, seeds, filter_seed=filter_seeds, particles=64)
    alone = make_recording_env("stalk", 1, config, seeds[1:2], filter_seed=filter_seeds[1:2], particles=64)
    forward = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    runs = [
        env.rollout(12, lambda td: td.set("action", forward.expand(*td.batch_size, 4)), break_when_any_done=False)
        for env in (batch, alone)
    ]
    cloud = ("next", "particles")
    for key in ("states", "weights"):  # at every step
        assert torch.equal(runs[0][1][cloud][key], runs[1][0][cloud][key])
    assert (runs[1][0]["next", "contact"] >= 0).any()  # the palm touched: manifold draws ran
    assert not torch.equal(runs[0][0][cloud]["states"], runs[0][1][cloud]["states"])


def test_a_batch_mates_auto_reset_leaves_a_rows_filter_alone():
    # TorchRL's auto-reset hands the transform "_reset" alone (no beliefs): only the reset row may draw,
    # or the row beside it gets another stream from then on. The batch-mate deploys at once (it ends and
    # resets after step 0); the shared episode must get bit-identical particles at every step.
    def run(batch):
        base = StalkAlignEnv(StalkAlignConfig(), num_envs=batch, seed=[3, 4][:batch])
        env = TransformedEnv(base, ParticleBelief(32, gripper=base.config.gripper, seed=[21, 22][:batch]))
        td, clouds = env.reset(), []
        for t, action in enumerate(_probe_actions(8, batch)):
            action = action.clone()
            action[1:, 3] = float(t == 0)  # row 1 deploys at step 0
            td.set("action", action)
            stepped, td = env.step_and_maybe_reset(td)
            clouds.append(stepped.get("next").select("particles", "contact")[0])
        return torch.stack(clouds)

    alone, beside = run(1), run(2)
    for key in ("states", "weights"):
        assert torch.equal(alone.get(("particles", key)), beside.get(("particles", key)))
    assert (alone.get("contact") >= 0).any()  # the shared episode touched: its manifold draws ran


@pytest.mark.parametrize("tolerance, repeated_is_new_evidence", [(1e-2, False), (0.0, True)])
def test_a_repeated_observation_is_evidence_once(tolerance, repeated_is_new_evidence):
    # the gripper stands still: step 1 takes its reading in, step 2 repeats it (same pose, same contact label)
    base = StalkAlignEnv(StalkAlignConfig(), num_envs=3, seed=0)
    env = TransformedEnv(base, ParticleBelief(200, gripper=base.config.gripper, seed=0, repeat_tolerance=tolerance))
    td = env.reset()
    assert torch.isnan(td["belief_info", "evidence_gripper"]).all()
    assert (td["belief_info", "evidence_contact"] == -2).all()
    td.set("action", env.action_spec.zero())
    first = env.step(td)["next"]
    assert torch.equal(first["belief_info", "evidence_gripper"], first["gripper"])
    second = env.step(first.clone().set("action", env.action_spec.zero()))["next"]
    same = torch.equal(second["particles", "weights"], first["particles", "weights"]) and torch.equal(
        second["particles", "states"], first["particles", "states"]
    )
    assert same != repeated_is_new_evidence


def test_repeated_rows_keep_their_belief_and_the_others_update_as_alone():
    pf = ParticleFilter(300, gripper=GEO)
    truth = _truth()
    states = torch.stack(
        [truth + 0.3 * torch.randn(300, 6, generator=torch.Generator().manual_seed(i)) for i in range(3)]
    )
    states[..., 3:5] = torch.nn.functional.normalize(states[..., 3:5], dim=-1)
    states[..., [2, 5]] = states[..., [2, 5]].abs()
    weights = torch.full((3, 300), 1 / 300)
    grippers, contact = AT_ORIGIN.expand(3, 4), torch.tensor([1, 1, -1])
    est, std = truth[None].expand(3, 6), PRIOR_STD.expand(3, 5)
    repeated = torch.tensor([False, True, False])
    new = pf.update(states, weights, grippers, contact, est, std, _draws(5, 3), repeated)
    assert torch.equal(new[0][1], states[1]) and torch.equal(new[1][1], weights[1])
    alone = pf.update(states[[0, 2]], weights[[0, 2]], grippers[[0, 2]], contact[[0, 2]], est[[0, 2]], std[[0, 2]],
                      _draws(5, 3).rows(torch.tensor([0, 2])))  # fmt: skip
    for got, want in zip(new, alone):
        assert torch.equal(got[[0, 2]], want)
    assert pf.repeated(grippers, contact, grippers + 0.005, contact).all()
    assert not pf.repeated(grippers, contact, grippers + 0.02, contact).any()
    assert not pf.repeated(grippers, contact, torch.full_like(grippers, math.nan), contact).any()
