"""The U-Net's dense path: a ConditionalUnet1D (modules/unet1d.py) run from its weights, faster on CPU.

The twin of `ConditionalUnet1D.forward`, the reference: `DenseUnet1D(net)` runs the same weights
as `prepare` + `denoise`, the path a policy query and a training step use; tests/modules/test_unet.py
compares the two (the same outputs to float rounding). At lengths 2-4, a conv is a small dense
matrix over the flattened [C, L] input (`dense_conv`; one GEMM, 3-5x faster on CPU than the
convolution kernel and skipping the taps that only read padding); every block's FiLM linear is one
concatenated linear split into its step and condition columns, so the condition part is computed
once per query and the step part once per timestep (a training step, where every row has its own
k, runs the FiLM linears unrepeated instead: `row_films`); Mish is `fast_mish` and GroupNorm a flat
layer_norm. Without autograd the matrices are cached until a weight changes. A dense matrix grows
as L^2, so for long horizons (T_p >= 16) the plain forward does fewer FLOPs.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn


def _mish_terms(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(e, q, t) of `fast_mish`: e = e^x, n = e (e + 2), q = 1 / (n + 2), t = n q = tanh(softplus(x))."""
    e = torch.exp(x.clamp(max=20.0))
    n = e * (e + 2)
    q = (n + 2).reciprocal_()
    return e, q, n.mul_(q)


class _FastMish(torch.autograd.Function):
    """Mish with the derivative t + 4 x e (e + 1) q^2 (terms of `_mish_terms`)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        e, q, t = _mish_terms(x)
        ctx.save_for_backward(x, e, q, t)
        return x * t

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        x, e, q, t = ctx.saved_tensors
        return grad * torch.addcmul(t, x * torch.addcmul(e, e, e), q * q, value=4)


def fast_mish(x: torch.Tensor) -> torch.Tensor:
    """Mish x tanh(softplus(x)) = x t with one exp (`_mish_terms`), == F.mish to float rounding:
    aten::mish and its backward evaluate log1p/tanh/exp per element and are ~2-3x slower each on
    CPU. x is clamped at 20 inside the exp, where t and the derivative are 1 in float32; nothing
    cancels for x << 0. Without autograd it skips the Function (whose call overhead is per call)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _FastMish.apply(x)
    return x * _mish_terms(x)[2]


class _RepeatColumns(torch.autograd.Function):
    """x [b, n] -> [b, n L], each column repeated L times side by side. The backward adds the L
    strided column slices: autograd's sum over a trailing axis of length 2 is ~9x slower on CPU."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, length: int) -> torch.Tensor:
        ctx.length = length
        return x.unsqueeze(-1).expand(-1, -1, length).reshape(x.shape[0], -1)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        length = ctx.length
        total = grad[:, 0::length].clone() if length == 1 else grad[:, 0::length] + grad[:, 1::length]
        for i in range(2, length):
            total += grad[:, i::length]
        return total, None


@functools.lru_cache(maxsize=256)
def _dense_conv_index(
    weight_shape: tuple[int, int, int], transposed: bool, stride: int, pad: int, length: int, device: torch.device
) -> torch.Tensor:
    """Index [C_in * L, C_out * L_out] into the flattened conv weight with a zero appended: entry
    (c_in, s; c_out, t) points at the tap linking input position s to output position t, or at the
    zero when no tap does. Depends on shapes only, hence cached."""
    k = weight_shape[2]
    c_in, c_out = (weight_shape[0], weight_shape[1]) if transposed else (weight_shape[1], weight_shape[0])
    s = torch.arange(length, device=device)[:, None]
    if transposed:  # weight [C_in, C_out, k]: out[t] += W[:, :, t - stride s + pad] x[s]
        t = torch.arange((length - 1) * stride - 2 * pad + k, device=device)[None, :]
        taps = t - stride * s + pad
    else:  # weight [C_out, C_in, k]: out[t] += W[:, :, s - stride t + pad] x[s]
        t = torch.arange((length + 2 * pad - k) // stride + 1, device=device)[None, :]
        taps = s - stride * t + pad
    ci = torch.arange(c_in, device=device)[:, None, None, None]
    co = torch.arange(c_out, device=device)[None, None, :, None]
    tap = taps[None, :, None, :]
    flat = (ci * c_out + co) * k + tap if transposed else (co * c_in + ci) * k + tap
    flat = torch.where((tap >= 0) & (tap < k), flat, c_in * c_out * k)  # -> the appended zero
    return flat.reshape(c_in * length, -1)


def _conv_gather_index(
    conv: nn.Conv1d | nn.ConvTranspose1d, length: int, offset: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices (matrix [C_in * L, C_out * L_out], bias [C_out * L_out]) of `dense_conv`'s pair into a flat
    vector that holds the conv's weight at `offset` and its bias right after it; -1 marks a zero
    (a tap that only reads padding, or a missing bias)."""
    if conv.dilation[0] != 1 or conv.groups != 1 or (isinstance(conv, nn.ConvTranspose1d) and conv.output_padding[0]):
        raise ValueError(f"dense_conv handles plain convolutions only, got {conv}")
    weight, transposed = conv.weight, isinstance(conv, nn.ConvTranspose1d)
    index = _dense_conv_index(tuple(weight.shape), transposed, conv.stride[0], conv.padding[0], length, weight.device)
    matrix = torch.where(index == weight.numel(), -1, index + offset)
    c_out = weight.shape[1] if transposed else weight.shape[0]
    channel = torch.arange(c_out, device=weight.device).repeat_interleave(index.shape[1] // c_out)
    bias = channel + offset + weight.numel() if conv.bias is not None else torch.full_like(channel, -1)
    return matrix, bias


def _conv_sources(conv: nn.Conv1d | nn.ConvTranspose1d) -> list[torch.Tensor]:
    """The tensors `_conv_gather_index` indexes, in its order."""
    return [conv.weight] if conv.bias is None else [conv.weight, conv.bias]


def _zeros_last(index: torch.Tensor, sources: list[torch.Tensor]) -> torch.Tensor:
    """`index` with its -1 entries pointing at the zero `_gather` appends after the sources."""
    return torch.where(index < 0, sum(t.numel() for t in sources), index)


def _gather(sources: list[torch.Tensor], index: torch.Tensor) -> torch.Tensor:
    """flat(sources)[index] (`_zeros_last` index): one cat and one differentiable index_select."""
    return torch.cat([t.reshape(-1) for t in sources] + [sources[0].new_zeros(1)]).index_select(0, index)


def dense_conv(conv: nn.Conv1d | nn.ConvTranspose1d, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(matrix [C_in * L, C_out * L_out], bias [C_out * L_out]) such that
    x.flatten(1) @ matrix + bias == conv(x).flatten(1) for x [b, C_in, L]; differentiable in the
    conv's weights. One gather of the weights (a permute of a [.., L, L] layout, the obvious way to
    build it, copies ~20x slower at L = 2 in both directions); `DenseUnet1D.dense_weights`
    gathers all its convs' pairs at once the same way."""
    matrix, bias = _conv_gather_index(conv, length, 0)
    sources = _conv_sources(conv)
    values = _gather(sources, _zeros_last(torch.cat([matrix.flatten(), bias]), sources))
    return values[: matrix.numel()].view(matrix.shape), values[matrix.numel() :]


class DenseConvBlock(NamedTuple):
    """A conv -> GroupNorm -> Mish block as the fast path runs it: the conv's `dense_conv` pair and the
    GroupNorm affine repeated over the L positions of the flat channel-major layout."""

    matrix: torch.Tensor
    bias: torch.Tensor
    norm_weight: torch.Tensor
    norm_bias: torch.Tensor


def _conv_block(block: nn.Sequential, x: torch.Tensor, dense: DenseConvBlock) -> torch.Tensor:
    """A Conv1dBlock on flat x [b, C_in * L] -> [b, C_out * L] (`dense`: its entry of a `DenoiserPlan`)."""
    return _norm_act(block, torch.addmm(dense.bias, x, dense.matrix), dense)


def _norm_act(block: nn.Sequential, h: torch.Tensor, dense: DenseConvBlock) -> torch.Tensor:
    """A Conv1dBlock's GroupNorm -> Mish of the flat conv output h [b, C * L]. A group is a contiguous run of the
    channel-major flattening, so it is layer_norm over [b, groups, C / groups * L] with the
    affine applied flat (~1.6x faster than group_norm at L = 2-4, where its per-channel loop is 2-4 long)."""
    norm = block[1]
    grouped = h.view(h.shape[0], norm.num_groups, -1)
    normed = F.layer_norm(grouped, grouped.shape[-1:], eps=norm.eps).view_as(h)
    return fast_mish(torch.addcmul(dense.norm_bias, normed, dense.norm_weight))


def _film_block(
    block: nn.Module, x: torch.Tensor, film: torch.Tensor, dense: tuple[DenseConvBlock, DenseConvBlock]
) -> torch.Tensor:
    """A FiLMResidualBlock on flat x [b, C_in * L] with its flat FiLM output film [b, 2 C L] (scale, bias);
    block1's matrix in `dense` also holds the skip's 1x1 conv (side by side: one GEMM reads x for both)."""
    first, second = dense
    width = block.out_channels * block.length
    out = torch.addmm(first.bias, x, first.matrix)
    # split (not slices): its backward is one cat, where each slice's backward fills a zero tensor
    out, skip = out.split([width, out.shape[1] - width], dim=1) if out.shape[1] > width else (out, x)
    scale, bias = film.split(width, dim=1)
    h = torch.addcmul(bias, _norm_act(block.block1, out, first), scale)
    return _conv_block(block.block2, h, second) + skip


@dataclass
class DenoiserPlan:
    """What `DenseUnet1D.prepare` computes once per query (or training step) from the weights and the condition.

    Activations are flat [b, C * L] (channel-major). cond_film [b, F]: every FiLM block's linear on
    the condition columns plus its bias, with each output repeated over the block's L positions and
    the blocks side by side (F = sum of 2 C L, `film_sizes`); step_weight [F, step_embed_dim],
    cond_weight [F, cond_dim] and film_bias [F]: the FiLM linears' columns and bias, rows likewise
    (None in a training step's plan, `dense_weights(repeated_film=False)`); blocks: each FiLM block's
    two `DenseConvBlock`s; down / up: the resampling convs as `dense_conv` pairs (None where a level keeps its
    length); final: the output head's conv block and its 1x1 conv.
    """

    cond_film: torch.Tensor | None
    step_weight: torch.Tensor | None
    cond_weight: torch.Tensor | None
    film_bias: torch.Tensor | None
    film_sizes: list[int]
    blocks: list[tuple[DenseConvBlock, DenseConvBlock]]
    down: list[tuple[torch.Tensor, torch.Tensor] | None]
    up: list[tuple[torch.Tensor, torch.Tensor] | None]
    final: tuple[DenseConvBlock, tuple[torch.Tensor, torch.Tensor]]

    def films(self, step_film: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Each FiLM block's flat output [b, 2 C L] (scale, bias) for `step_film` ([b, F] or [1, F])."""
        return (self.cond_film + step_film).split(self.film_sizes, dim=1)


def film_blocks(net: nn.Module) -> list[nn.Module]:
    """The FiLM blocks of ConditionalUnet1D `net` in the order its forward pass runs them."""
    down = [block for level in net.down for block in level[:2]]
    return [*down, *net.mid, *(block for level in net.up for block in level[1:])]


class DenseUnet1D:
    """The dense path of ConditionalUnet1D `net` (see the module docstring), reading `net`'s parameters
    as they are at each call: epsilon_theta(x_k, k, cond) == net(x_k, k, cond) to float rounding."""

    def __init__(self, net: nn.Module):
        self.net = net
        self._plan_cache: tuple | None = None  # (parameter versions, DenoiserPlan) of `dense_weights`
        self._gather_index: tuple | None = None  # (index, shapes) of `dense_weights`' one gather (shapes only)

    def _dense_layout(self, with_index: bool) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The parameters a plan's dense tensors are gathered from, in order, and (`with_index`) each
        tensor's index into their concatenation (`_gather`), in plan order: per FiLM block its two
        conv blocks' (matrix, bias, norm weight, norm bias), block1's matrix and bias side by side with
        the skip's; each resampling conv's (matrix, bias); the head block's four, the output conv's two."""
        net = self.net
        sources, parts = [], []
        size = 0

        def add(tensors: list[torch.Tensor]) -> int:
            nonlocal size
            offset = size
            sources.extend(tensors)
            size += sum(t.numel() for t in tensors)
            return offset

        def conv(module: nn.Module, length: int, skip: nn.Module | None = None) -> None:
            offset = add(_conv_sources(module))
            if with_index:
                matrix, bias = _conv_gather_index(module, length, offset)
                if isinstance(skip, nn.Conv1d):
                    m_skip, b_skip = _conv_gather_index(skip, length, size)
                    matrix, bias = torch.cat([matrix, m_skip], 1), torch.cat([bias, b_skip])
                parts.extend([matrix, bias])
            if isinstance(skip, nn.Conv1d):
                add(_conv_sources(skip))

        def norm(module: nn.GroupNorm, length: int) -> None:
            offset = add([module.weight, module.bias])
            if with_index:
                channel = torch.arange(module.num_channels, device=module.weight.device).repeat_interleave(length)
                parts.extend([channel + offset, channel + offset + module.num_channels])

        for block in film_blocks(net):
            conv(block.block1[0], block.length, block.skip)
            norm(block.block1[1], block.length)
            conv(block.block2[0], block.length)
            norm(block.block2[1], block.length)
        for level, length in zip(net.down, net.lengths):
            if isinstance(level[2], nn.Conv1d):
                conv(level[2], length)
        for level in net.up:  # an up level that resamples doubles the length back to its blocks' length
            if isinstance(level[0], nn.ConvTranspose1d):
                conv(level[0], level[1].length // 2)
        head, out = net.final
        conv(head[0], net.horizon)
        norm(head[1], net.horizon)
        conv(out, net.horizon)
        return sources, parts

    def dense_weights(self, repeated_film: bool = True) -> DenoiserPlan:
        """The condition-independent part of `prepare` (cond_film left empty; the FiLM fields None
        when not `repeated_film`: a training step computes its FiLM outputs with `row_films`).
        Every dense tensor comes out of one gather of the parameters (`_dense_layout`, its index
        built once): 35 gathers, cats and their backward index_adds were ~10% of a training step.
        Without autograd the plan is cached until a parameter changes (in place, as an optimizer
        step, an EMA update or load_state_dict do, or is replaced): at batch 1 building it costs as
        much as the denoising."""
        params = list(self.net.parameters())
        cacheable = repeated_film and not (torch.is_grad_enabled() and any(p.requires_grad for p in params))
        key = tuple((p.data_ptr(), p._version) for p in params)
        if cacheable and self._plan_cache is not None and self._plan_cache[0] == key:
            return self._plan_cache[1]
        device = params[0].device
        if self._gather_index is None or self._gather_index[0].device != device:
            sources, parts = self._dense_layout(with_index=True)
            index = _zeros_last(torch.cat([part.flatten() for part in parts]), sources)
            self._gather_index = (index, [part.shape for part in parts])
        index, shapes = self._gather_index
        values = _gather(self._dense_layout(with_index=False)[0], index)
        dense = iter([v.view(shape) for v, shape in zip(values.split([math.prod(sh) for sh in shapes]), shapes)])

        def conv_block() -> DenseConvBlock:
            return DenseConvBlock(next(dense), next(dense), next(dense), next(dense))

        blocks = film_blocks(self.net)
        dense_blocks = [(conv_block(), conv_block()) for _ in blocks]
        down = [(next(dense), next(dense)) if isinstance(level[2], nn.Conv1d) else None for level in self.net.down]
        up = [(next(dense), next(dense)) if isinstance(level[0], nn.ConvTranspose1d) else None for level in self.net.up]
        final = (conv_block(), (next(dense), next(dense)))
        weight = bias = None
        if repeated_film:
            # each FiLM output (scale or bias of channel c) repeated over the L positions of its block
            repeats = torch.tensor(
                [block.length for block in blocks for _ in range(2 * block.out_channels)], device=device
            )
            weight = torch.cat([block.film[1].weight for block in blocks]).repeat_interleave(repeats, 0)
            bias = torch.cat([block.film[1].bias for block in blocks]).repeat_interleave(repeats)
        plan = DenoiserPlan(
            cond_film=None,
            step_weight=None if weight is None else weight[:, : self.net.step_embed_dim],
            cond_weight=None if weight is None else weight[:, self.net.step_embed_dim :],
            film_bias=bias,
            film_sizes=[2 * block.out_channels * block.length for block in blocks],
            blocks=dense_blocks,
            down=down,
            up=up,
            final=final,
        )
        if cacheable:
            self._plan_cache = (key, plan)
        return plan

    def prepare(self, cond: torch.Tensor) -> DenoiserPlan:
        """The fast path's per-query work (see the module docstring) for the condition cond [b, cond_dim]."""
        plan = self.dense_weights()
        # Mish acts elementwise on [step embedding, cond], so the linear splits into the two column blocks
        cond_film = torch.addmm(plan.film_bias, fast_mish(cond), plan.cond_weight.t())
        return dataclasses.replace(plan, cond_film=cond_film)

    def embed_steps(self, k: torch.Tensor) -> torch.Tensor:
        """net.step_embedding(k) [n, step_embed_dim] with its Mish as `fast_mish`."""
        sinusoid, first, _, second = self.net.step_embedding
        return second(fast_mish(first(sinusoid(k))))

    def step_film(self, plan: DenoiserPlan, k: torch.Tensor) -> torch.Tensor:
        """The step embedding's share [n, F] of every FiLM output, for steps k [n]."""
        return fast_mish(self.embed_steps(k)) @ plan.step_weight.t()

    def row_films(self, k: torch.Tensor, cond: torch.Tensor) -> list[torch.Tensor]:
        """Each FiLM block's flat output [b, 2 C L] for per-row steps k [b] and conditions cond [b, cond_dim],
        as a training step needs them (every row its own k, each FiLM output used once): one GEMM of
        Mish([step embedding, cond]) with the blocks' FiLM linears stacked at their own width 2 C,
        then each output repeated over its block's L positions. The repeated weights of `prepare`
        would cost L = 2-4 times the FLOPs, forward and backward."""
        blocks = film_blocks(self.net)
        weight = torch.cat([block.film[1].weight for block in blocks])
        bias = torch.cat([block.film[1].bias for block in blocks])
        film = torch.addmm(bias, fast_mish(torch.cat([self.embed_steps(k), cond], dim=1)), weight.t())
        outputs = film.split([2 * block.out_channels for block in blocks], dim=1)
        return [_RepeatColumns.apply(out, block.length) for out, block in zip(outputs, blocks)]

    def denoise(self, plan: DenoiserPlan, x: torch.Tensor, films) -> torch.Tensor:
        """epsilon_theta on x [b, T_p, act_dim] == net.forward, with each FiLM block's flat output [b, 2 C L] or
        [1, 2 C L] in `films` (`plan.films(step_film(plan, k))` in a query, `row_films(k, cond)` in training)."""
        net = self.net
        if x.shape[-2] != net.horizon:
            raise ValueError(f"ConditionalUnet1D built for horizon {net.horizon}, got input shape {tuple(x.shape)}")
        films = iter(films)
        blocks = iter(zip(film_blocks(net), plan.blocks))

        def run_block(h):
            block, dense = next(blocks)
            return _film_block(block, h, next(films), dense)

        def resample(h, dense):
            return h if dense is None else torch.addmm(dense[1], h, dense[0])

        h = x.transpose(-1, -2).flatten(1)  # [b, act_dim * T_p], channel-major
        skips = []
        for dense in plan.down:
            h = run_block(run_block(h))
            skips.append(h)
            h = resample(h, dense)
        for _ in net.mid:
            h = run_block(h)
        for dense, skip in zip(plan.up, reversed(skips[:-1])):
            h = run_block(run_block(torch.cat([resample(h, dense), skip], dim=1)))
        head, (m_out, b_out) = plan.final
        h = torch.addmm(b_out, _conv_block(net.final[0], h, head), m_out)
        return h.view(x.shape[0], -1, net.horizon).transpose(-1, -2)
