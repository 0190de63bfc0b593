"""CategoricalBelief: eq. 3-4 (with the fixed o = 0 likelihood) against hand-computed posteriors."""

import math

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv, past_threshold
from beacon_rl.tasks import make_recording_env
from beacon_rl.transforms import CategoricalBelief

T, F = torch.tensor([[True]]), torch.tensor([[False]])


def run_sequence(belief, steps):
    """Apply (angle, outcome, attempted) steps from a uniform prior; returns the probabilities."""
    log_p = torch.full((1, belief.n_bins), -math.log(belief.n_bins))
    for angle, outcome, attempted in steps:
        log_p = belief.update(log_p, torch.tensor([[angle]]), outcome, attempted)
    return log_p.exp()


def test_bins_are_signed_inner_edges():
    belief = CategoricalBelief(n_bins=4, epsilon=0.2)
    assert belief.bin_thresholds.tolist() == [-75.0, -60.0, 60.0, 75.0]
    assert belief.bin_centres.tolist() == [-82.5, -67.5, 67.5, 82.5]


@pytest.mark.parametrize(
    "steps, expected",
    [
        # success at +80: U = [0, 0, 1, 1] -> only the CCW bins survive, in prior proportion
        ([(80.0, T, T)], [0.0, 0.0, 0.5, 0.5]),
        # success at -80 (CW): the mirror image
        ([(-80.0, T, T)], [0.5, 0.5, 0.0, 0.0]),
        # failure at +65: U = [0, 0, 1, 0] -> [1, 1, 0.2, 1] / 3.2
        ([(65.0, F, T)], [0.3125, 0.3125, 0.0625, 0.3125]),
        # then a failure at +80 that is a false negative for a true +62: [.3125, .3125, .0125, .0625] / .7
        ([(65.0, F, T), (80.0, F, T)], [0.3125 / 0.7, 0.3125 / 0.7, 0.0125 / 0.7, 0.0625 / 0.7]),
        # then a success at +80: CCW bins in ratio 0.0125 : 0.0625
        ([(65.0, F, T), (80.0, F, T), (80.0, T, T)], [0.0, 0.0, 1 / 6, 5 / 6]),
        # no attempt: no update whatever the outcome flag says
        ([(80.0, F, F)], [0.25, 0.25, 0.25, 0.25]),
        # an angle short of every bin: U = 0 everywhere, a failure says nothing
        ([(30.0, F, T)], [0.25, 0.25, 0.25, 0.25]),
    ],
)
def test_posterior_matches_hand_computation(steps, expected):
    posterior = run_sequence(CategoricalBelief(n_bins=4, epsilon=0.2), steps)
    torch.testing.assert_close(posterior, torch.tensor([expected]), atol=1e-6, rtol=1e-5)


def test_impossible_evidence_keeps_the_prior():
    # eps = 0 and a success where every bin says "locked" (|angle| < 60): keep the prior, no NaN
    posterior = run_sequence(CategoricalBelief(n_bins=4, epsilon=0.0), [(65.0, F, T), (-50.0, T, T)])
    torch.testing.assert_close(posterior, torch.tensor([[1 / 3, 1 / 3, 0.0, 1 / 3]]))


def test_failed_valid_attempts_never_remove_the_true_bin():
    belief = CategoricalBelief(n_bins=12, epsilon=0.1)
    gen = torch.Generator().manual_seed(0)
    B = 64
    truth = (60 + 30 * torch.rand(B, 1, generator=gen)) * torch.where(torch.rand(B, 1, generator=gen) < 0.5, -1, 1)
    true_bin = (belief.bin_centres - truth).abs().argmin(-1)
    log_p = torch.full((B, 12), -math.log(12))
    for _ in range(200):  # far beyond float32 underflow of 0.1 ** k probabilities
        angle = truth + torch.sign(truth) * torch.rand(B, 1, generator=gen) * (100 - truth.abs())
        assert past_threshold(angle, truth).all()  # each attempt is valid: only a slip fails it
        log_p = belief.update(log_p, angle, torch.zeros(B, 1, dtype=torch.bool), torch.ones(B, 1, dtype=torch.bool))
        assert torch.isfinite(log_p.gather(-1, true_bin[:, None])).all()
        torch.testing.assert_close(log_p.exp().sum(-1), torch.ones(B))
    # a success revives the right direction even after all those failures
    log_p = belief.update(
        log_p, truth.sign() * 95.0, torch.ones(B, 1, dtype=torch.bool), torch.ones(B, 1, dtype=torch.bool)
    )
    p = log_p.softmax(-1)  # as the transform writes "belief": exactly normalised
    right_side = torch.where(truth[:, 0] > 0, p[:, 6:].sum(-1), p[:, :6].sum(-1))
    torch.testing.assert_close(right_side, torch.ones(B))


def test_transform_updates_latch_from_o_H_and_handle_from_o_D():
    belief = CategoricalBelief(n_bins=4, epsilon=0.2)
    env = TransformedEnv(LatchedDoorEnv(num_envs=2, seed=0), belief)
    td = env.reset()
    torch.testing.assert_close(td["belief"], torch.full((2, 8), 0.25))
    # feed the step hook directly: env 0 had a failed handle attempt at latch +65, env 1 a successful pull at -80
    nxt = td.clone()
    nxt.update(
        {
            "latch_angle": torch.tensor([[65.0], [0.0]]),
            "handle_angle": torch.tensor([[0.0], [-80.0]]),
            "attempt_H": torch.tensor([[True], [False]]),
            "o_H": torch.tensor([[False], [False]]),
            "attempt_D": torch.tensor([[False], [True]]),
            "o_D": torch.tensor([[False], [True]]),
        }
    )
    out = belief._step(td, nxt)
    expected = torch.tensor(
        [[0.3125, 0.3125, 0.0625, 0.3125, 0.25, 0.25, 0.25, 0.25], [0.25, 0.25, 0.25, 0.25, 0.5, 0.5, 0.0, 0.0]]
    )
    torch.testing.assert_close(out["belief"], expected)
    h_latch = -(
        torch.tensor([0.3125, 0.3125, 0.0625, 0.3125]).xlogy(torch.tensor([0.3125, 0.3125, 0.0625, 0.3125]))
    ).sum()
    torch.testing.assert_close(out["belief_info", "entropy"][0, 0], h_latch + math.log(4))
    torch.testing.assert_close(out["belief_info", "entropy"][1, 0], torch.tensor(math.log(4) + math.log(2)))


def test_belief_sums_to_one_in_a_rollout_and_resets_partially():
    config = LatchedDoorConfig(epsilon=0.3)
    env = TransformedEnv(LatchedDoorEnv(config, num_envs=4, seed=1), CategoricalBelief(6, config.epsilon))
    check_env_specs(env, seed=0)
    td = env.reset()
    env.base_env.latch_angle = torch.tensor([95.0, -95.0, 95.0, -95.0])  # set the latches: handle turns inform
    # drive every env to grasp the handle and turn it while pulling: attempts every step
    for _ in range(15):
        xy = torch.tensor(config.handle_pos) - td["proprio"][:, :2]
        grip = torch.where(xy.norm(dim=-1, keepdim=True) < 0.5, 1.0, -1.0)
        action = torch.cat((xy.clamp(-2, 2), torch.full((4, 1), 7.5), grip, torch.ones(4, 1)), dim=-1)
        td = env.step(td.set("action", action))["next"]
        torch.testing.assert_close(td["belief"].view(4, 2, 6).sum(-1), torch.ones(4, 2))
    assert td["belief"][:, :6].sub(1 / 6).abs().max() > 0.01  # the latch belief moved
    reset = torch.tensor([[True], [False], [False], [True]])
    before = td["belief"].clone()
    td = env.reset(td.set("_reset", reset))
    torch.testing.assert_close(td["belief"][[0, 3]], torch.full((2, 12), 1 / 6))
    torch.testing.assert_close(td["belief"][[1, 2]], before[[1, 2]])


def _handle_turner(config, env):
    """Set the latches past any threshold of their sign, grasp the handle and turn it while pulling."""

    def policy(td):
        env.base_env.latch_angle = torch.tensor([95.0, -95.0, 95.0])[: env.batch_size[0]]
        xy = torch.tensor(config.handle_pos) - td["proprio"][..., :2]
        grip = torch.where(xy.norm(dim=-1, keepdim=True) < 0.5, 1.0, -1.0)
        ones = torch.ones_like(grip)
        return td.set("action", torch.cat((xy.clamp(-2, 2), 7.5 * ones, grip, ones), dim=-1))

    return policy


@pytest.mark.parametrize("batch", [3, None])
def test_forward_refilters_a_recorded_rollout_to_the_same_beliefs(batch):
    # [B, T] with 16-step episodes auto-reset inside 40 steps, or one env's episode [T]
    config = LatchedDoorConfig(epsilon=0.3, max_steps=16)
    env = TransformedEnv(LatchedDoorEnv(config, num_envs=batch or 1, seed=1), CategoricalBelief(6, config.epsilon))
    recorded = env.rollout(40, _handle_turner(config, env), break_when_any_done=False)
    recorded = recorded if batch else recorded[0]
    keys = ["belief", ("belief_info", "entropy"), ("belief_info", "log_belief")]
    assert recorded.get(("next", "done")).any() and recorded.get(("next", "attempt_H")).any()
    assert recorded.get(("next", "belief")).sub(1 / 6).abs().max() > 0.01  # the belief moved
    offline = recorded.exclude(*keys, *[("next", k) for k in keys])
    out = CategoricalBelief(6, config.epsilon)(offline)
    for key in keys:
        torch.testing.assert_close(out.get(key), recorded.get(key))
        torch.testing.assert_close(out.get(("next", key)), recorded.get(("next", key)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"epsilon": 1.0}, "epsilon"),
        ({"epsilon": -0.1}, "epsilon"),
        ({"n_bins": 1}, "n_bins"),
        ({"n_bins": 0}, "n_bins"),
        ({"n_bins": 5}, "n_bins"),
    ],
)
def test_bad_parameters_are_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CategoricalBelief(**kwargs)


def test_repeated_failures_at_one_angle_are_independent_evidence_as_the_env_draws_them():
    """The env draws a slip independently at every attempt, so each failed handle turn at the same latch
    angle is new evidence: after n failures P(latch CCW) = eps^n / (eps^n + 1), and the filter matches
    the empirical rate (counting one failure per angle would stay at eps / (1 + eps) = 0.09)."""
    b, config = 4000, LatchedDoorConfig()
    env = make_recording_env("door", b, config, seed=0)
    td, base = env.reset(), env.base_env
    base.latch_angle = torch.full((b,), 95.0)  # past every CCW bin: a CCW latch is unlocked
    base.ee = torch.tensor(config.handle_pos).expand(b, 2).clone()
    failed = torch.ones(b, dtype=torch.bool)
    for dpsi in (0.0, 1.0, 1.0):  # grasp the handle, then two 1-degree turns (attempts)
        td = env.step(td.set("action", torch.tensor([0.0, 0.0, dpsi, 1.0, 0.0]).expand(b, 5).clone()))["next"]
        failed &= ~td["o_H"][:, 0] | (dpsi == 0.0)
    p_ccw = td["belief"][failed, 6:12].sum(-1)
    torch.testing.assert_close(p_ccw, torch.full_like(p_ccw, 0.01 / 1.01))
    empirical = (base.thresholds[failed, 0] > 0).float().mean()
    assert failed.sum() > 1800 and 0.004 < empirical < 0.02
