"""ConditionalUnet1D: shapes for short horizons, FiLM conditioning, the fast path against the plain forward, and it
can overfit a tiny batch."""

import math

import pytest
import torch
from torch import nn

from beacon_rl.fast.dense_unet import DenseUnet1D, _RepeatColumns, dense_conv, fast_mish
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


def _conv_with(conv: nn.Module, weight: list[float]) -> nn.Module:
    with torch.no_grad():
        conv.weight.copy_(torch.tensor(weight).view_as(conv.weight))
        conv.bias.fill_(0.5)
    return conv


def test_dense_conv_hand_matrices():
    # same padding, k = 3, L = 2: out0 = w1 x0 + w2 x1, out1 = w0 x0 + w1 x1 (rows: input position s)
    matrix, bias = dense_conv(_conv_with(nn.Conv1d(1, 1, 3, padding=1), [1.0, 2.0, 3.0]), 2)
    torch.testing.assert_close(matrix, torch.tensor([[2.0, 1.0], [3.0, 2.0]]))
    torch.testing.assert_close(bias, torch.tensor([0.5, 0.5]))
    # stride 2, L = 4 -> 2: out_t = sum_s w[s - 2t + 1] x_s
    matrix, _ = dense_conv(_conv_with(nn.Conv1d(1, 1, 3, stride=2, padding=1), [1.0, 2.0, 3.0]), 4)
    torch.testing.assert_close(matrix, torch.tensor([[2.0, 0.0], [3.0, 1.0], [0.0, 2.0], [0.0, 3.0]]))
    # transposed k = 4, stride 2, L = 1 -> 2: out_t = w[t + 1] x_0
    matrix, _ = dense_conv(_conv_with(nn.ConvTranspose1d(1, 1, 4, stride=2, padding=1), [1.0, 2.0, 3.0, 4.0]), 1)
    torch.testing.assert_close(matrix, torch.tensor([[2.0, 3.0]]))


@pytest.mark.parametrize(
    "conv, length",
    [
        (nn.Conv1d(3, 5, 5, padding=2), 4),
        (nn.Conv1d(3, 5, 1), 2),
        (nn.Conv1d(4, 4, 3, stride=2, padding=1), 6),
        (nn.ConvTranspose1d(4, 3, 4, stride=2, padding=1), 3),
    ],
)
def test_dense_conv_matches_the_module_with_channels(conv, length):
    torch.manual_seed(0)
    x = torch.randn(6, conv.in_channels, length)
    matrix, bias = dense_conv(conv, length)
    torch.testing.assert_close(torch.addmm(bias, x.flatten(1), matrix), conv(x).flatten(1))


def test_fast_mish_hand_values_and_derivative():
    x = torch.tensor([-30.0, -1.0, 0.0, 1.0, 30.0])
    # mish(1) = tanh(log(1 + e)) = 0.865098; mish(-1) = -tanh(log(1 + 1/e)) = -0.303401; saturates at +-30
    expected = torch.tensor([-30 * math.exp(-30), -0.3034014, 0.0, 0.8650984, 30.0])
    torch.testing.assert_close(fast_mish(x), expected)
    # derivative: mish'(0) = tanh(log 2) = 0.6; mish'(1) = 1.0490362; -> 1 at +30, -> 0 at -30
    x.requires_grad_(True)
    fast_mish(x).sum().backward()
    torch.testing.assert_close(x.grad, torch.tensor([0.0, 0.0592168, 0.6, 1.0490362, 1.0]))
    grid = torch.linspace(-40, 40, 801, requires_grad=True)
    (fast_grad,) = torch.autograd.grad(fast_mish(grid).sum(), grid)
    (aten_grad,) = torch.autograd.grad(torch.nn.functional.mish(grid).sum(), grid)
    torch.testing.assert_close(fast_mish(grid), torch.nn.functional.mish(grid))
    torch.testing.assert_close(fast_grad, aten_grad)


@pytest.mark.parametrize("horizon", [1, 3, 4, 8])
def test_fast_path_equals_the_plain_forward_on_the_same_weights(horizon):
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=3, cond_dim=6, horizon=horizon, **TINY)
    dense = DenseUnet1D(net)
    x, k, c = torch.randn(5, horizon, 3), torch.randint(100, (5,)), torch.randn(5, 6)
    with torch.no_grad():
        plan = dense.prepare(c)
        reference = net(x, k, c)
        torch.testing.assert_close(
            dense.denoise(plan, x, plan.films(dense.step_film(plan, k))), reference, atol=1e-5, rtol=0
        )
        # a training step's FiLM outputs (`row_films`: unrepeated linears, then repeated over L)
        training = dense.denoise(dense.dense_weights(repeated_film=False), x, dense.row_films(k, c))
        torch.testing.assert_close(training, reference, atol=1e-5, rtol=0)
        # one k for the whole batch (a sampling step): a [1, F] step share broadcasts
        same_k = torch.full((5,), 40)
        fast = dense.denoise(plan, x, plan.films(dense.step_film(plan, same_k[:1])))
        torch.testing.assert_close(fast, net(x, same_k, c), atol=1e-5, rtol=0)


@pytest.mark.parametrize("training_films", [False, True])
def test_fast_path_gradients_equal_the_plain_forward_gradients(training_films):
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=2, cond_dim=4, horizon=4, **TINY)
    dense = DenseUnet1D(net)
    x, k, c = torch.randn(8, 4, 2), torch.randint(100, (8,)), torch.randn(8, 4)
    net(x, k, c).square().mean().backward()
    reference = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    if training_films:  # what DiffusionPolicy.loss runs
        eps = dense.denoise(dense.dense_weights(repeated_film=False), x, dense.row_films(k, c))
    else:
        plan = dense.prepare(c)
        eps = dense.denoise(plan, x, plan.films(dense.step_film(plan, k)))
    eps.square().mean().backward()
    for (name, p), g in zip(net.named_parameters(), reference):
        torch.testing.assert_close(p.grad, g, atol=1e-5, rtol=1e-4, msg=name)


def test_cached_dense_weights_follow_in_place_weight_changes():
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=2, cond_dim=4, horizon=4, **TINY)
    other = ConditionalUnet1D(action_dim=2, cond_dim=4, horizon=4, **TINY)
    dense = DenseUnet1D(net)
    x, k, c = torch.randn(3, 4, 2), torch.full((3,), 7), torch.randn(3, 4)

    def fast():
        plan = dense.prepare(c)
        return dense.denoise(plan, x, plan.films(dense.step_film(plan, k)))

    with torch.no_grad():
        assert dense.dense_weights() is dense.dense_weights()  # unchanged weights: the cached plan
        fast()
        net.down[0][0].block1[0].weight.add_(0.5)  # an optimizer-like in-place step
        torch.testing.assert_close(fast(), net(x, k, c), atol=1e-5, rtol=0)
    net.load_state_dict(other.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(fast(), other(x, k, c), atol=1e-5, rtol=0)


@pytest.mark.parametrize("length", [1, 2, 4])
def test_repeat_columns_hand_values_and_gradient(length):
    x = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)
    out = _RepeatColumns.apply(x, length)
    assert out.tolist() == [[1.0] * length + [2.0] * length, [3.0] * length + [4.0] * length]
    weights = torch.arange(2.0 * 2 * length).view(2, -1)
    (out * weights).sum().backward()  # x[r, c]'s gradient: the sum of its L copies' weights
    expected = weights.view(2, 2, length).sum(-1)
    assert torch.equal(x.grad, expected)
