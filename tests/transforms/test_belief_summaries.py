"""GaussianSummary by hand, the estimate / privileged beliefs, and every stalk stack's specs."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import CatTensors, Compose, DTypeCastTransform, TransformedEnv
from torchrl.envs.utils import check_env_specs

from beacon_rl.envs import StalkAlignEnv
from beacon_rl.transforms import GaussianSummary, InitialEstimate, ParticleBelief, PrivilegedState, gaussian_summary

LOG_2PIE = math.log(2 * math.pi * math.e)


def test_gaussian_summary_mean_and_covariance_by_hand():
    # three particles differing in c_x and c_y only, weights 1/2, 1/4, 1/4
    base = torch.tensor([0.0, 0.0, 2.0, 1.0, 0.0, 1.0])
    states = base.repeat(3, 1)
    states[:, 0] = torch.tensor([0.0, 2.0, 0.0])
    states[:, 1] = torch.tensor([0.0, 0.0, 4.0])
    weights = torch.tensor([0.5, 0.25, 0.25])
    belief, _ = gaussian_summary(states, weights)
    # mean = (0.5, 1.0); var_x = 0.5*0.25 + 0.25*2.25 + 0.25*0.25 = 0.75
    # var_y = 0.5*1 + 0.25*1 + 0.25*9 = 3.0; cov_xy = 0.5*0.5 + 0.25*(1.5*-1) + 0.25*(-0.5*3) = -0.5
    assert torch.allclose(belief[:6], torch.tensor([0.5, 1.0, 2.0, 1.0, 0.0, 1.0]))
    upper = belief[6:]
    assert upper.shape == (21,)
    # row-major upper triangle: (0,0), (0,1), ..., (0,5), (1,1), ...
    assert torch.allclose(upper[:6], torch.tensor([0.75, -0.5, 0.0, 0.0, 0.0, 0.0]))
    assert torch.allclose(upper[6], torch.tensor(3.0))
    assert torch.allclose(upper[7:], torch.zeros(14))


def test_gaussian_entropy_by_hand():
    # 12 equal-weight particles at mean +- a_j e_j: diagonal covariance a_j^2 / 6
    a = torch.tensor([1.0, 2.0, 0.5, 0.3, 0.4, 0.2])
    mean = torch.tensor([1.0, -1.0, 2.0, 0.6, 0.8, 1.5])
    offsets = torch.cat((torch.diag(a), -torch.diag(a)))
    states, weights = mean + offsets, torch.full((12,), 1 / 12)
    jitter = 1e-6
    belief, entropy = gaussian_summary(states, weights, jitter)
    var = a.double() ** 2 / 6
    expected = 0.5 * (6 * LOG_2PIE + torch.log(var + jitter).sum())
    assert torch.allclose(belief[:6], mean, atol=1e-6)
    assert torch.allclose(entropy.double(), expected[None], atol=1e-5)
    # a single particle: |Sigma| = 0, the jitter keeps h finite at 3 ln(2 pi e 1e-6)
    _, h = gaussian_summary(states[:1], torch.ones(1), jitter)
    assert torch.allclose(h.double(), torch.tensor([3 * (LOG_2PIE + math.log(jitter))], dtype=torch.float64), atol=1e-4)


def test_gaussian_summary_is_batched_and_works_on_recorded_data():
    states = torch.randn(2, 3, 50, 6)
    weights = torch.softmax(torch.randn(2, 3, 50), -1)
    td = TensorDict({"particles": {"states": states, "weights": weights}}, batch_size=[2, 3])
    out = GaussianSummary(out_key="belief_g")(td)
    assert out["belief_g"].shape == (2, 3, 27) and out["belief_info", "entropy"].shape == (2, 3, 1)
    one, h = gaussian_summary(states[1, 2], weights[1, 2])
    assert torch.allclose(out["belief_g"][1, 2], one, atol=1e-5)
    assert torch.allclose(out["belief_info", "entropy"][1, 2], h, atol=1e-4)


def test_bad_jitter():
    with pytest.raises(ValueError, match="jitter"):
        GaussianSummary(jitter=-1.0)


# belief kind -> (its transforms, the keys of o_t): swapping the belief changes only this list
BELIEFS = {
    "init_estimate": (lambda: [InitialEstimate()], ["gripper", "contact", "belief"]),
    "gaussian": (lambda: [ParticleBelief(num_particles=40), GaussianSummary()], ["gripper", "contact", "belief"]),
    "privileged": (lambda: [PrivilegedState()], ["gripper", "contact", "belief"]),
    "particles": (lambda: [ParticleBelief(num_particles=40)], ["gripper", "contact"]),
}
OBS_DIM = {"init_estimate": 11, "gaussian": 32, "privileged": 11, "particles": 5}


def _env(kind, batch):
    beliefs, keys = BELIEFS[kind]
    cast = DTypeCastTransform(torch.int64, torch.float32, in_keys=["contact"])
    stack = Compose(*beliefs(), cast, CatTensors(keys, "observation", del_keys=False, sort=False))
    return TransformedEnv(StalkAlignEnv(num_envs=batch, seed=0), stack)


@pytest.mark.parametrize("batch", [1, 4])
@pytest.mark.parametrize("kind", BELIEFS)
def test_every_stack_passes_check_env_specs(kind, batch):
    env = _env(kind, batch)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation"].shape == (batch, OBS_DIM[kind]) and td["observation"].dtype == torch.float32
    assert td["contact"].dtype == torch.float32


def test_estimate_and_privileged_beliefs_copy_their_sources():
    env = _env("init_estimate", 3)
    td = env.reset()
    first = td["belief"].clone()
    assert torch.equal(first, td["prior", "estimate"])
    td.set("action", torch.tensor([[0.5, 0.0, 0.0, 0.0]]).expand(3, 4))
    nxt = env.step(td)["next"]
    assert torch.equal(nxt["belief"], first)  # never updated
    assert torch.equal(nxt["observation"][:, 5:], first)
    td = _env("privileged", 3).reset()
    assert torch.equal(td["belief"], td["truth", "state"])
    assert torch.equal(td["observation"], torch.cat((td["gripper"], td["contact"], td["truth", "state"]), -1))


def test_gaussian_stack_observation_is_gripper_contact_summary():
    td = _env("gaussian", 2).reset()
    belief, h = gaussian_summary(td["particles", "states"], td["particles", "weights"])
    assert torch.allclose(td["observation"][:, 5:], belief)
    assert torch.allclose(td["belief_info", "entropy"], h)
