"""Noise schedules against their closed forms, the normalizer, and the diffusion policy's sampling."""

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import beacon_rl
from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.files import UserError
from beacon_rl.modules.diffusion_policy import MAX_HORIZON, DiffusionPolicy, DiffusionPolicyConfig, keyed_blocks
from beacon_rl.modules.noise_schedules import DDIMSchedule, DDPMSchedule, squaredcos_cap_v2_betas
from beacon_rl.modules.normalizer import MinMaxNormalizer
from beacon_rl.seeding import env_keys
from beacon_rl.trainers.checkpoint import load_policy
from beacon_rl.transforms.noise_keys import NOISE_KEY, NOISE_STEP_KEY

TINY = dict(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16)


# ---- schedules ---------------------------------------------------------------------------------
def test_squaredcos_betas_hand_values():
    # f(u) = cos^2((u + 0.008) / 1.008 * pi / 2): f(0) = 0.9998446, f(1/2) = 0.4937668, f(1) ~ 0
    betas = squaredcos_cap_v2_betas(2)
    torch.testing.assert_close(betas, torch.tensor([0.5061564095593623, 0.999], dtype=torch.float64))
    betas4 = squaredcos_cap_v2_betas(4)
    torch.testing.assert_close(
        betas4, torch.tensor([0.1529878386730953, 0.41695808751199426, 0.7078587123971634, 0.999], dtype=torch.float64)
    )


def test_alpha_bar_and_forward_process_closed_form():
    s = DDPMSchedule(2, clip_sample=False)
    torch.testing.assert_close(
        s.alphas_cumprod, torch.tensor([0.49384359044063775, 0.0004938435904406382], dtype=torch.float64)
    )
    x0, eps = torch.tensor([[0.5]]), torch.tensor([[-1.0]])
    xt = s.add_noise(x0, eps, torch.tensor([0]))
    torch.testing.assert_close(xt, torch.tensor([[math.sqrt(0.49384359044063775) * 0.5 - math.sqrt(0.50615640955936)]]))


def test_posterior_mean_and_variance_hand_values():
    s = DDPMSchedule(2, clip_sample=False)
    x0, xt = torch.tensor([[1.0]]), torch.tensor([[2.0]])
    mean, var = s.posterior_mean_variance(x0, xt, 1)
    # mean = sqrt(abar_0) beta_1 / (1 - abar_1) x0 + sqrt(alpha_1) (1 - abar_0) / (1 - abar_1) xt
    torch.testing.assert_close(mean, torch.tensor([[0.7023841868109113 * 1.0 + 0.016013979466122878 * 2.0]]))
    torch.testing.assert_close(var, torch.tensor([[0.5059000886659939]]))
    # at t = 0 the posterior is x_0 itself
    mean0, _ = s.posterior_mean_variance(x0, xt, 0)
    torch.testing.assert_close(mean0, x0)


def test_ddpm_step_predicts_and_clips_x0():
    s = DDPMSchedule(100, clip_sample=True)
    xt, eps = torch.tensor([[3.0, 0.1]]), torch.tensor([[0.0, 0.0]])
    # eps = 0 -> x0_hat = xt / sqrt(abar_t), clipped to [-1, 1]; at t = 0 the step returns x0_hat
    out = s.step(eps, 0, xt)
    torch.testing.assert_close(out, torch.tensor([[1.0, 0.1 / math.sqrt(float(s.alphas_cumprod[0]))]]))


def test_ddim_eta0_all_steps_is_the_deterministic_ode_step():
    s = DDIMSchedule(100, num_inference_steps=100, clip_sample=False, eta=0.0)
    assert s.timesteps() == list(range(99, -1, -1))
    g = torch.Generator().manual_seed(0)
    xt, eps = torch.randn(5, 4, 2, generator=g), torch.randn(5, 4, 2, generator=g)
    for t in (99, 50, 1):
        abar, abar_prev = float(s.alphas_cumprod[t]), float(s.alphas_cumprod[t - 1])
        x0 = (xt - math.sqrt(1 - abar) * eps) / math.sqrt(abar)
        expected = math.sqrt(abar_prev) * x0 + math.sqrt(1 - abar_prev) * eps
        torch.testing.assert_close(s.step(eps, t, xt), expected)
    # last step lands on x0_hat (abar_prev = 1)
    abar = float(s.alphas_cumprod[0])
    torch.testing.assert_close(s.step(eps, 0, xt), (xt - math.sqrt(1 - abar) * eps) / math.sqrt(abar))


def test_ddim_eta1_all_steps_equals_ddpm_ancestral_step():
    ddpm = DDPMSchedule(100, clip_sample=False)
    ddim = DDIMSchedule(100, num_inference_steps=100, clip_sample=False, eta=1.0)
    xt, eps = torch.randn(3, 4, 2), torch.randn(3, 4, 2)
    for t in (80, 10):
        a = ddpm.step(eps, t, xt, torch.Generator().manual_seed(1))
        b = ddim.step(eps, t, xt, torch.Generator().manual_seed(1))
        torch.testing.assert_close(a, b)


def test_ddim_leading_timesteps_and_bad_step_count():
    assert DDIMSchedule(100, 10).timesteps() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    with pytest.raises(ValueError, match="num_inference_steps"):
        DDIMSchedule(100, 0)


# ---- normalizer ----------------------------------------------------------------------------------
def test_minmax_normalizer_hand_values_and_constant_dims():
    n = MinMaxNormalizer(2).fit(torch.tensor([[0.0, 5.0], [2.0, 5.0], [1.0, 5.0]]))
    y = n.normalize(torch.tensor([[0.0, 5.0], [2.0, 5.5], [1.0, 4.0]]))
    # dim 0: [0, 2] -> [-1, 1]; dim 1 is constant at 5: only shifted to 0
    torch.testing.assert_close(y, torch.tensor([[-1.0, 0.0], [1.0, 0.5], [0.0, -1.0]]))
    torch.testing.assert_close(n.unnormalize(y), torch.tensor([[0.0, 5.0], [2.0, 5.5], [1.0, 4.0]]))


def test_unfitted_normalizer_and_wrong_dim_are_clear_errors():
    with pytest.raises(ValueError, match="before fit"):
        MinMaxNormalizer(2).normalize(torch.zeros(1, 2))
    with pytest.raises(ValueError, match="last dim to be 2"):
        MinMaxNormalizer(2).fit(torch.zeros(4, 3))


# ---- policy --------------------------------------------------------------------------------------
def _policy(ds, **overrides):
    cfg = DiffusionPolicyConfig(obs_dim=ds.observation.shape[-1], action_dim=ds.action.shape[-1], **TINY, **overrides)
    policy = DiffusionPolicy(cfg)
    policy.fit_normalizers(ds[torch.arange(len(ds))])
    return policy


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="sampler"):
        DiffusionPolicyConfig(obs_dim=2, action_dim=1, sampler="euler")
    with pytest.raises(ValueError, match="action_low"):
        DiffusionPolicyConfig(obs_dim=2, action_dim=2, action_low=(0.0,), action_high=(1.0,))
    with pytest.raises(ValueError, match="action_horizon"):
        DiffusionPolicyConfig(obs_dim=2, action_dim=2, action_horizon=5)
    for name in ("obs_horizon", "pred_horizon"):  # the fast path's dense convs grow as T_p^2: capped
        with pytest.raises(UserError, match=f"{name} must be in \\[1, {MAX_HORIZON}\\]"):
            DiffusionPolicyConfig(obs_dim=2, action_dim=2, **{name: MAX_HORIZON + 1})
    with pytest.raises(UserError, match="num_inference_steps must be in"):  # whatever the stored sampler
        DiffusionPolicyConfig(obs_dim=2, action_dim=2, num_inference_steps=101)


def test_wrong_observation_window_is_a_clear_error():
    ds = synthetic_row_dataset(episodes=2, steps_per_episode=4)
    policy = _policy(ds)
    with pytest.raises(ValueError, match="observation window"):
        policy(TensorDict(observation=torch.zeros(3, 6), batch_size=[3]))


def test_writes_chunk_and_first_action_deterministically_per_seed():
    ds = synthetic_row_dataset(episodes=2, steps_per_episode=4)
    policy = _policy(ds, sampler="ddim", num_inference_steps=5)
    obs = ds[torch.arange(3)].select("observation")
    a = policy.set_seed(7)(obs.clone())
    b = policy.set_seed(7)(obs.clone())
    c = policy.set_seed(8)(obs.clone())
    assert a["action_chunk"].shape == (3, 4, 3)
    assert torch.equal(a["action"], a["action_chunk"][:, 0])
    assert torch.equal(a["action_chunk"], b["action_chunk"])
    assert not torch.equal(a["action_chunk"], c["action_chunk"])


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_keyed_noise_gives_a_row_the_same_chunk_in_any_query(sampler):
    # rows carrying noise keys: a row's chunk depends on its key and step only, not on the rows queried with it
    ds = synthetic_row_dataset(episodes=4, steps_per_episode=10)
    policy = _policy(ds, sampler=sampler, num_inference_steps=5, num_train_steps=20)
    obs = ds[torch.arange(40)].select("observation")
    obs.set(NOISE_KEY, env_keys(3, 40)[:, None]).set(NOISE_STEP_KEY, torch.arange(40)[:, None] % 7)
    whole = policy(obs.clone())["action_chunk"]
    for rows in (torch.tensor([5]), torch.tensor([31, 2, 17]), torch.arange(20, 40)):
        assert torch.equal(policy(obs[rows].clone())["action_chunk"], whole[rows])
    later = obs.clone().set(NOISE_STEP_KEY, obs[NOISE_STEP_KEY] + 1)
    assert not torch.equal(policy(later)["action_chunk"], whole)  # a new step, new noise
    assert not torch.equal(policy.set_seed(0)(obs.exclude(NOISE_KEY, NOISE_STEP_KEY))["action_chunk"], whole)


def test_fast_path_gives_the_reference_loss_gradients_and_actions():
    ds = synthetic_row_dataset(episodes=2, steps_per_episode=16)
    policy = _policy(ds, sampler="ddim", num_inference_steps=5)
    batch = ds[torch.arange(32)]
    losses, grads, chunks = {}, {}, {}
    for fast in (False, True):
        policy.fast = fast
        policy.zero_grad()
        losses[fast] = policy.loss(batch, torch.Generator().manual_seed(0))
        losses[fast].backward()
        grads[fast] = [p.grad.clone() for p in policy.parameters() if p.grad is not None]
        chunks[fast] = policy.sample_chunk(batch.select("observation"), torch.Generator().manual_seed(1))
    torch.testing.assert_close(losses[True], losses[False])
    assert len(grads[True]) == len(grads[False]) == len(list(policy.parameters()))
    for fast_grad, reference_grad in zip(grads[True], grads[False]):
        torch.testing.assert_close(fast_grad, reference_grad, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(chunks[True], chunks[False], atol=1e-5, rtol=0)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_sampled_actions_lie_in_the_bounds(sampler):
    ds = synthetic_row_dataset(episodes=2, steps_per_episode=16)
    obs = ds[torch.arange(32)].select("observation")
    # untrained network: raw samples go anywhere, the bounds must still hold
    data_policy = _policy(ds, sampler=sampler)
    actions = data_policy.set_seed(0)(obs.clone())["action_chunk"]
    lo, hi = ds.action.amin((0, 1)), ds.action.amax((0, 1))
    assert (actions >= lo).all() and (actions <= hi).all()
    tight = _policy(ds, sampler=sampler, action_low=(-0.1, -0.2, 0.0), action_high=(0.1, 0.0, 0.05))
    actions = tight.set_seed(0)(obs.clone())["action_chunk"]
    assert (actions >= torch.tensor([-0.1, -0.2, 0.0])).all() and (actions <= torch.tensor([0.1, 0.0, 0.05])).all()


@pytest.mark.slow
def test_ddpm_and_ddim_reproduce_both_modes_of_a_bimodal_action():
    torch.manual_seed(0)
    ds = synthetic_row_dataset(episodes=4, steps_per_episode=64, obs_dim=2, action_dim=1, bimodal=True)
    policy = _policy(ds)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(300):
        batch = ds[torch.randint(len(ds), (64,), generator=g)]
        loss = policy.loss(batch, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    obs = TensorDict(observation=torch.zeros(400, 2, 2), batch_size=[400])
    for sampler, steps in (("ddpm", 100), ("ddim", 10)):
        policy.sample_schedule = (
            policy.train_schedule if sampler == "ddpm" else DDIMSchedule(100, steps, clip_sample=True)
        )
        a = policy.sample_chunk(obs, torch.Generator().manual_seed(1))[..., 0, 0]
        high, low = ((a - 0.8).abs() < 0.2).float().mean(), ((a + 0.8).abs() < 0.2).float().mean()
        between = (a.abs() < 0.5).float().mean()
        assert high > 0.25 and low > 0.25, (sampler, high, low)
        assert between < 0.1, (sampler, between)


def test_keyed_blocks_hand_values():
    assert [keyed_blocks(m) for m in (1, 16, 17, 33, 64, 100, 130)] == [
        [16],
        [16],
        [32],
        [64],
        [64],
        [64, 64],
        [64, 64, 16],
    ]


@pytest.mark.parametrize("checkpoint", ["PTHB_door.pt", "beacon_world_stalk.pt"])
@pytest.mark.parametrize("fast", [True, False])
def test_a_row_gets_the_same_floats_in_queries_of_any_size_and_company(checkpoint, fast):
    # the shipped networks, both paths: queries of 1, 3, 17, 64 and 100 rows run in blocks of 16, 32
    # and 64 (and the 100-row query's 36-row rest padded to 64); row 0 sits among different companions
    policy = load_policy(Path(beacon_rl.__file__).parent / "pretrained" / checkpoint)
    policy.fast = fast
    policy.sample_schedule = DDIMSchedule(policy.config.num_train_steps, 2, policy.config.clip_sample)
    generator = torch.Generator().manual_seed(0)
    pool = 160
    obs = TensorDict(
        observation=torch.randn(pool, policy.config.obs_horizon, policy.config.obs_dim, generator=generator),
        batch_size=[pool],
    )
    obs.set(NOISE_KEY, env_keys(5, pool)[:, None]).set(NOISE_STEP_KEY, torch.arange(pool)[:, None] % 11)
    alone = policy(obs[:1].clone())["action_chunk"][0]
    for size, shift in ((3, 0), (17, 40), (64, 90), (100, 7), (17, 3)):
        companions = (torch.randperm(pool - 1, generator=generator)[: size - 1] + 1).tolist()
        rows = torch.tensor(companions[: shift % size] + [0] + companions[shift % size :])
        chunks = policy(obs[rows].clone())["action_chunk"]
        assert torch.equal(chunks[rows == 0][0], alone), (size, shift)
