"""ConditionalUnet1D: shapes for short horizons, FiLM conditioning, and it can overfit a tiny batch."""

import math

import pytest
import torch

from beacon_rl.modules.unet1d import ConditionalUnet1D, SinusoidalStepEmbedding

TINY = dict(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16)


def test_short_horizon_never_downsamples_below_two():
    net = ConditionalUnet1D(action_dim=4, cond_dim=8, horizon=4)
    assert net.lengths == [4, 2, 2, 2]
    net16 = ConditionalUnet1D(action_dim=4, cond_dim=8, horizon=16)
    assert net16.lengths == [16, 8, 4, 4]


@pytest.mark.parametrize("horizon", [1, 3, 4, 6, 8])
def test_output_shape_matches_input_for_any_horizon(horizon):
    net = ConditionalUnet1D(action_dim=3, cond_dim=5, horizon=horizon, **TINY)
    x = torch.randn(7, horizon, 3)
    out = net(x, torch.randint(100, (7,)), torch.randn(7, 5))
    assert out.shape == x.shape


def test_wrong_horizon_is_a_clear_error():
    net = ConditionalUnet1D(action_dim=3, cond_dim=5, horizon=4, **TINY)
    with pytest.raises(ValueError, match="horizon 4"):
        net(torch.randn(2, 5, 3), torch.zeros(2, dtype=torch.long), torch.randn(2, 5))


def test_step_embedding_hand_values():
    emb = SinusoidalStepEmbedding(4)  # freqs = [1, 1e-4]
    out = emb(torch.tensor([2]))
    expected = torch.tensor([[math.sin(2.0), math.sin(2e-4), math.cos(2.0), math.cos(2e-4)]])
    torch.testing.assert_close(out, expected)


def test_film_condition_and_step_change_the_output():
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=2, cond_dim=4, horizon=4, **TINY)
    x, k, c = torch.randn(3, 4, 2), torch.full((3,), 10), torch.randn(3, 4)
    base = net(x, k, c)
    assert not torch.allclose(base, net(x, k, c + 1.0))
    assert not torch.allclose(base, net(x, k + 40, c))


def test_overfits_a_tiny_fixed_batch():
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=2, cond_dim=4, horizon=4, **TINY)
    x, k, c = torch.randn(16, 4, 2), torch.randint(100, (16,)), torch.randn(16, 4)
    target = torch.randn(16, 4, 2)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        loss = torch.nn.functional.mse_loss(net(x, k, c), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])
