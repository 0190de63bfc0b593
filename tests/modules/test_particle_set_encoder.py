"""Particle-set encoder: systematic draw, set invariances, end-to-end gradients, shape vs moments, `beacon train`."""

import math

import pytest
import torch
from tensordict import TensorDict

from beacon_rl import cli
from beacon_rl.data.dataset_store import write_dataset
from beacon_rl.modules import ParticleSetEncoder
from beacon_rl.modules.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from beacon_rl.tasks import get_row
from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint
from beacon_rl.transforms.resampling import systematic_draw

STATES, WEIGHTS = ("particles", "states"), ("particles", "weights")
TINY_UNET = dict(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16)


def _sets(b=4, t=2, n=50, obs_dim=5, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    weights = torch.rand(b, t, n, generator=g)
    return TensorDict(
        {
            "observation": torch.randn(b, t, obs_dim, generator=g),
            STATES: torch.randn(b, t, n, 6, generator=g),
            WEIGHTS: weights / weights.sum(-1, keepdim=True),
        },
        batch_size=[b],
    )


def _encoder(td, **kwargs) -> ParticleSetEncoder:
    torch.manual_seed(0)
    encoder = ParticleSetEncoder(obs_dim=td["observation"].shape[-1], obs_horizon=td["observation"].shape[1], **kwargs)
    encoder.fit(td)
    return encoder.eval()


def test_systematic_draw_hand_values():
    # cdf = [0.5, 0.5, 0.75, 1.0]; positions (0.5 + j) / 4 = 0.125, 0.375, 0.625, 0.875
    weights = torch.tensor([0.5, 0.0, 0.25, 0.25])
    assert systematic_draw(weights, 4, torch.tensor(0.5)).tolist() == [0, 0, 2, 3]
    # unnormalized weights: positions scale with the total (2.0): same draw
    assert systematic_draw(2 * weights, 4, torch.tensor(0.5)).tolist() == [0, 0, 2, 3]
    # a last position at the total (offset ~ 1) falls back to the last particle of positive weight
    assert systematic_draw(torch.tensor([0.0, 0.0, 0.25, 0.0]), 3, torch.tensor(1.0)).tolist() == [2, 2, 2]


def test_zero_weight_particles_are_never_drawn():
    g = torch.Generator().manual_seed(1)
    weights = torch.rand(500, 40, generator=g) * (torch.rand(500, 40, generator=g) < 0.3)
    weights[:, 7] += 1e-3  # every set has positive sum
    index = systematic_draw(weights, 128, torch.rand(500, generator=g))
    assert bool((weights.gather(-1, index) > 0).all())
    # the draw follows the weights: counts within 1 of K * w_i (systematic resampling)
    counts = torch.zeros_like(weights).scatter_add_(-1, index, torch.ones_like(index, dtype=weights.dtype))
    assert bool(((counts - 128 * weights / weights.sum(-1, keepdim=True)).abs() < 1 + 1e-4).all())


def test_output_is_invariant_to_particle_order():
    td = _sets()
    encoder = _encoder(td, num_particles=None)
    perm = torch.randperm(td[WEIGHTS].shape[-1], generator=torch.Generator().manual_seed(2))
    shuffled = td.clone()
    shuffled[STATES], shuffled[WEIGHTS] = td[STATES][:, :, perm], td[WEIGHTS][:, :, perm]
    with torch.no_grad():
        out, out_shuffled = encoder(td), encoder(shuffled)
    assert out.shape == (4, 2 * (5 + 128))
    torch.testing.assert_close(out_shuffled, out, atol=1e-5, rtol=1e-5)
    # the latent does depend on the particles (a guard against an encoder that ignores them)
    moved = td.clone()
    moved[STATES] = td[STATES] + 0.5
    assert not torch.allclose(encoder(moved), out, atol=1e-3)


@pytest.mark.parametrize("num_particles", [None, 16])
def test_zero_weight_particles_do_not_change_the_output(num_particles):
    td = _sets()
    encoder = _encoder(td, num_particles=num_particles)
    padded = td.clone()
    # zero-weight particles far outside the training range, appended and interleaved
    extra = 1e3 * torch.randn(4, 2, 30, 6, generator=torch.Generator().manual_seed(3))
    padded[STATES] = torch.cat([td[STATES], extra], 2)
    padded[WEIGHTS] = torch.cat([td[WEIGHTS], torch.zeros(4, 2, 30)], 2)
    with torch.no_grad():
        torch.testing.assert_close(encoder(padded), encoder(td), atol=1e-5, rtol=1e-5)
    if num_particles is not None:  # interleaved: the draw differs, but never lands on a zero-weight particle
        order = torch.randperm(80, generator=torch.Generator().manual_seed(4))
        index = encoder.draw(padded[WEIGHTS][:, :, order])
        assert bool((padded[WEIGHTS][:, :, order].gather(-1, index) > 0).all())


def test_subsampling_is_deterministic_in_eval_and_random_in_training():
    td = _sets()
    encoder = _encoder(td, num_particles=8)
    with torch.no_grad():
        assert torch.equal(encoder(td), encoder(td))
        encoder.train()
        assert not torch.equal(encoder(td), encoder(td))


def test_bad_particle_inputs_are_clear_errors():
    td = _sets()
    encoder = _encoder(td)
    with pytest.raises(ValueError, match=r"\[b, T_o=2, N, 6\]"):
        encoder(td.set(STATES, td[STATES][..., :5]))
    td = _sets()
    td[WEIGHTS] = torch.zeros(4, 2, 50)
    with pytest.raises(ValueError, match="positive sum"):
        encoder(td)
    with pytest.raises(ValueError, match="num_particles"):
        ParticleSetEncoder(obs_dim=5, obs_horizon=2, num_particles=0)


def test_diffusion_loss_reaches_every_encoder_parameter():
    td = _sets(b=8)
    td["action"] = torch.rand(8, 4, 4) * 2 - 1
    policy = DiffusionPolicy(DiffusionPolicyConfig(obs_dim=5, action_dim=4, condition="particle_set", **TINY_UNET))
    policy.fit_normalizers(td)
    assert isinstance(policy.condition_encoder, ParticleSetEncoder)
    assert policy.in_keys == ["observation", STATES, WEIGHTS]
    policy.loss(td, torch.Generator().manual_seed(0)).backward()
    for name, p in policy.condition_encoder.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def _gaussian_summary(states, weights):
    mean = (weights[..., None] * states).sum(-2)
    centered = states - mean[..., None, :]
    return mean, torch.einsum("bn,bni,bnj->bij", weights, centered, centered)


def _same_moments_clouds(num_sets: int, n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted clouds [2 * num_sets, n, 6] that all have the same weighted mean and covariance:
    label 0 Gaussian, label 1 two clusters along the first axis. Each set is mapped affinely (its
    shape kept) onto one target mean and covariance, so their Gaussian summaries are identical."""
    raw_gauss = torch.randn(num_sets, n, 6, generator=g)
    raw_bimodal = torch.randn(num_sets, n, 6, generator=g)
    side = torch.randint(0, 2, (num_sets, n), generator=g) * 2.0 - 1
    raw_bimodal[..., 0] = side + 0.15 * raw_bimodal[..., 0]
    raw = torch.cat([raw_gauss, raw_bimodal]).double()
    weights = (torch.rand(2 * num_sets, n, generator=g) + 0.5).double()
    weights = weights / weights.sum(-1, keepdim=True)
    mean, cov = _gaussian_summary(raw, weights)
    whitened = torch.linalg.solve_triangular(torch.linalg.cholesky(cov), (raw - mean[:, None]).mT, upper=False).mT
    target_g = torch.Generator().manual_seed(7)  # the same target for every call
    a = torch.randn(6, 6, generator=target_g).double() * 0.3 + torch.eye(6).double()
    target_chol = torch.linalg.cholesky(a @ a.mT)
    states = whitened @ target_chol.mT + torch.randn(6, generator=target_g).double()
    labels = torch.cat([torch.zeros(num_sets), torch.ones(num_sets)]).long()
    return states.float(), weights.float(), labels


@pytest.mark.slow
def test_latent_separates_clouds_whose_gaussian_summaries_are_equal():
    g = torch.Generator().manual_seed(0)
    states, weights, labels = _same_moments_clouds(256, 64, g)
    test_states, test_weights, test_labels = _same_moments_clouds(64, 64, g)
    mean, cov = _gaussian_summary(test_states.double(), test_weights.double())
    torch.testing.assert_close(mean, mean[:1].expand_as(mean), atol=1e-4, rtol=0)  # the 27D summaries agree
    torch.testing.assert_close(cov, cov[:1].expand_as(cov), atol=1e-4, rtol=0)

    def window(s, w):
        return TensorDict(
            {"observation": torch.zeros(s.shape[0], 1, 5), STATES: s[:, None], WEIGHTS: w[:, None]},
            batch_size=[s.shape[0]],
        )

    train = window(states, weights)
    torch.manual_seed(0)
    encoder = ParticleSetEncoder(obs_dim=5, obs_horizon=1, latent_dim=16, num_particles=None)
    encoder.fit(train)
    probe = torch.nn.Linear(encoder.out_dim, 2)
    opt = torch.optim.Adam([*encoder.parameters(), *probe.parameters()], lr=3e-3)
    pick_g = torch.Generator().manual_seed(1)
    for _ in range(300):  # a plateau of ~100 steps, then the shape feature is found
        pick = torch.randint(labels.numel(), (64,), generator=pick_g)
        loss = torch.nn.functional.cross_entropy(probe(encoder(train[pick])), labels[pick])
        opt.zero_grad()
        loss.backward()
        opt.step()
    encoder.eval()
    with torch.no_grad():
        accuracy = (probe(encoder(window(test_states, test_weights))).argmax(-1) == test_labels).float().mean()
    assert accuracy >= 0.95


def _stalk_episode(steps: int, n: int, g: torch.Generator) -> TensorDict:
    weights = torch.rand(steps, n, generator=g)
    return TensorDict(
        {
            "gripper": torch.randn(steps, 4, generator=g),
            "contact": torch.randint(0, 4, (steps, 1), generator=g),
            STATES: torch.randn(steps, n, 6, generator=g),
            WEIGHTS: weights / weights.sum(-1, keepdim=True),
            "belief": torch.randn(steps, 27, generator=g),
            ("prior", "estimate"): torch.randn(steps, 6, generator=g),
            ("truth", "state"): torch.randn(steps, 6, generator=g),
            "action": torch.rand(steps, 4, generator=g) * 2 - 1,
        },
        batch_size=[steps],
    )


def test_beacon_train_belief_transformer_end_to_end(tmp_path):
    g = torch.Generator().manual_seed(0)
    data, out = tmp_path / "demos", tmp_path / "run"
    write_dataset(
        data,
        [_stalk_episode(12, 40, g) for _ in range(4)],
        {"domain": "stalk", "demonstrator": "belief", "seed": 0, "k": "0:1"},
    )
    assert get_row("belief_transformer").condition == "particle_set"
    argv = [
        "train",
        "--data",
        str(data),
        "--row",
        "belief_transformer",
        "--out",
        str(out),
        "--steps",
        "3",
        "--batch-size",
        "8",
        "--val-every",
        "3",
        "--down-dims",
        "16",
        "32",
        "--logger",
        "none",
        "--no-progress",
    ]
    assert cli.main(argv) == 0
    state = read_checkpoint(out / "latest.pt")
    assert state["policy_config"]["condition"] == "particle_set" and state["step"] == 3
    policy = load_policy(out / "latest.pt", row="belief_transformer", sampler="ddim", num_inference_steps=2)
    assert isinstance(policy.condition_encoder, ParticleSetEncoder)
    assert policy.condition_encoder.state_normalizer.fitted
    w = torch.rand(3, 2, 40, generator=g)
    td = TensorDict(
        {
            "observation": torch.randn(3, 2, 5, generator=g),
            STATES: torch.randn(3, 2, 40, 6, generator=g),
            WEIGHTS: w / w.sum(-1, keepdim=True),
        },
        batch_size=[3],
    )
    action = policy.set_seed(0)(td)["action"]
    assert action.shape == (3, 4) and bool(torch.isfinite(action).all())


def _moved(td: TensorDict, shift=(3.0, -2.0), turn=0.7) -> TensorDict:
    """The same scene with the world moved: every gripper and particle translated by `shift` and turned by `turn`."""
    from beacon_rl.transforms.gripper_frame import frame_map

    # the frame of a gripper at the origin with heading -turn: R(turn) on (x, y), R(2 turn) on the angle pair
    a, _ = frame_map(torch.tensor([0.0, 0.0, math.cos(turn), -math.sin(turn)]))
    moved = td.clone()
    states = (a @ td[STATES][..., None])[..., 0]
    states[..., :2] += torch.tensor(shift)
    moved[STATES] = states
    obs = td["observation"].clone()
    xy = (a[:2, :2] @ obs[..., :2, None])[..., 0] + torch.tensor(shift)
    heading = torch.atan2(obs[..., 3], obs[..., 2]) + turn
    moved["observation"] = torch.cat((xy, heading.cos()[..., None], heading.sin()[..., None], obs[..., 4:]), -1)
    return moved


def test_in_the_gripper_frame_the_latent_is_the_same_wherever_the_scene_is():
    td = _sets(n=30)
    td["observation"][..., 2:4] = torch.nn.functional.normalize(td["observation"][..., 2:4], dim=-1)  # a gripper pose
    td[STATES][..., 3:5] = torch.nn.functional.normalize(td[STATES][..., 3:5], dim=-1)
    moved = _moved(td)
    for gripper_frame, same in ((True, True), (False, False)):
        encoder = _encoder(td, num_particles=None, gripper_frame=gripper_frame)
        a, b = encoder._particles(td)[0], encoder._particles(moved)[0]
        assert torch.allclose(a, b, atol=1e-4) is same
