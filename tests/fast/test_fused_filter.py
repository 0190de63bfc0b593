"""The filter's C++ kernel gives torch's numbers bit for bit, is built once, and steps aside where it cannot run."""

import math
import subprocess
import warnings

import pytest
import torch
from torchrl.envs import TransformedEnv

from beacon_rl.envs import StalkAlignConfig, StalkAlignEnv
from beacon_rl.envs.geometry import (
    GripperGeometry,
    capsule_touching_segment,
    gripper_segments,
    segment_normal,
    stalk_state,
)
from beacon_rl.fast import fused_filter
from beacon_rl.seeding import env_generators
from beacon_rl.transforms import ParticleBelief, ParticleFilter, contact_log_likelihood
from beacon_rl.transforms.particle_belief import FilterDraws, columns_first, weighted_std
from beacon_rl.transforms.resampling import systematic_draw

GEO = GripperGeometry()
DTYPES = [torch.float32, torch.float64]


@pytest.fixture(scope="module", autouse=True)
def kernel():
    """The kernel must really run here, or every comparison below would compare torch with itself."""
    if fused_filter.compiler() is None:
        pytest.skip("no C++ compiler on this machine: the filter runs in torch")
    library = fused_filter._library()
    assert library is not None, "a compiler is present, yet the kernel was not built or does not match torch"
    return library


def _scene(batch, n, dtype, seed=0):
    """Particles around grippers that touch, cross, graze or miss them, in the filter's columns-first layout."""
    g = torch.Generator().manual_seed(seed)
    params = torch.stack(
        (
            torch.rand(batch, n, generator=g) * 12 - 4,  # c_x: behind the palm to past the finger tips
            torch.rand(batch, n, generator=g) * 10 - 5,
            torch.rand(batch, n, generator=g) * 3 * (torch.rand(batch, n, generator=g) > 0.2),  # d, 20% circles
            (torch.rand(batch, n, generator=g) - 0.5) * math.pi,
            torch.rand(batch, n, generator=g) * 2 * (torch.rand(batch, n, generator=g) > 0.05),  # r, 5% zero
        ),
        -1,
    )
    states = columns_first(stalk_state(params.to(dtype)))
    theta = torch.rand(batch, generator=g) * 2 * math.pi
    gripper = torch.stack(
        (torch.randn(batch, generator=g), torch.randn(batch, generator=g), theta.cos(), theta.sin()), -1
    )
    contact = torch.arange(batch) % 4 - 1  # every label
    return states, gripper.to(dtype), contact


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("epsilon", [0.1, 0.0])
@pytest.mark.parametrize("likelihood", ["surface", "paper"])
def test_likelihood_is_torchs_to_the_bit(dtype, epsilon, likelihood):
    states, gripper, contact = _scene(16, 1000, dtype)
    fused = ParticleFilter(1000, epsilon=epsilon, likelihood=likelihood).log_likelihood(states, gripper, contact)
    reference = contact_log_likelihood(states, gripper, contact, GEO, 0.1, epsilon, likelihood == "surface")
    assert torch.equal(fused, reference)
    assert (fused > -20 * 10).any() and (fused < -20).any()  # both sides of the log-sigmoid shortcut were taken


@pytest.mark.parametrize("dtype", DTYPES)
def test_manifold_projection_is_torchs_to_the_bit(dtype):
    states, gripper, contact = _scene(16, 300, dtype, seed=1)
    pose = torch.stack((gripper[:, 0], gripper[:, 1], torch.atan2(gripper[:, 3], gripper[:, 2])), -1)
    segment = gripper_segments(pose, GEO)[torch.arange(16), contact.clamp_min(0)]
    ancestors = torch.randint(0, 300, (16, 40), generator=torch.Generator().manual_seed(2))
    picked = states.gather(1, ancestors[..., None].expand(-1, -1, 6))
    reference = capsule_touching_segment(picked, segment[:, None])
    fused = fused_filter.touching_segment(states.permute(2, 0, 1), ancestors, segment, segment_normal(segment))
    assert torch.equal(fused.permute(1, 2, 0), reference)


def _weights(rows, n, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(rows, n, generator=g, dtype=dtype) ** 4
    w[0] = 0
    w[0, n // 2] = 1  # one particle holds all the mass
    w[1, 1::3] = 0  # zero weights are never drawn
    w[2] = 1  # ties
    return w / w.sum(-1, keepdim=True)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(("n", "num"), [(1, 1), (1, 5), (7, 100), (1000, 100), (1000, 1000), (1031, 2000)])
def test_systematic_draw_is_torchs(dtype, n, num):
    weights = _weights(6, n, dtype, seed=n + num)
    offset = torch.rand(6, dtype=dtype, generator=torch.Generator().manual_seed(3))
    offset[0] = 0.0
    fused = systematic_draw(weights, num, offset)
    assert torch.equal(fused, systematic_draw(weights, num, offset, fused=False))


def test_systematic_draw_takes_torchs_histogram_for_negative_weights():
    weights = torch.tensor([[0.5, -0.1, 0.3, 0.3]])  # ascending positions fail; the result is still torch's
    offset = torch.tensor([0.25])
    assert torch.equal(systematic_draw(weights, 8, offset), systematic_draw(weights, 8, offset, fused=False))


@pytest.mark.parametrize("bad", [0.0, math.nan, math.inf])
def test_systematic_draw_refuses_weights_without_a_positive_finite_sum(bad):
    weights = torch.tensor([[0.25, 0.75], [bad, 0.0 if bad == 0 else 1.0]])
    with pytest.raises(ValueError, match="every row of weights must be >= 0 with a positive, finite sum"):
        systematic_draw(weights, 4, torch.tensor([0.5, 0.5]))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("n", [1, 5, 8, 100, 1000, 1031, 5000])
def test_weighted_std_is_torchs(dtype, n):
    states, _, _ = _scene(4, n, dtype, seed=n)
    weights = _weights(4, n, dtype, seed=n)
    assert torch.equal(weighted_std(states, weights), weighted_std(states, weights, fused=False))


def _run(fused, dtype, steps=8, **params):
    """Steps of one filter on mixed contacts, from a shared start and per-row streams."""
    states, gripper, contact = _scene(12, 500, dtype, seed=4)
    pf = ParticleFilter(500, fused=fused, **params)
    estimate = states[:, 0].clone()
    estimate[:4, 0] += 30  # a belief far from its gripper: a contact there is a surprise, and the row recovers
    std = torch.tensor([1.0, 1.0, 0.5, 0.3, 0.3], dtype=dtype).expand(12, 5)
    draws = FilterDraws(env_generators(7, 12, "cpu"), dtype, torch.device("cpu"))
    states, weights = pf.initial(estimate, std, draws)
    out = []
    for step in range(steps):
        z = contact.roll(step)
        states, weights, ess, recovered = pf.update(states, weights, gripper, z, estimate, std, draws)
        out.append((states, weights, ess, recovered))
    return out


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize(
    "params",
    [
        {},
        {"resample_below": 1.0},
        {"manifold_fraction": 0.3, "epsilon": 0.0},
        {"likelihood": "paper", "roughening": 0.1},
    ],
)
def test_filter_updates_are_torchs_to_the_bit(dtype, params):
    fused, reference = _run(True, dtype, **params), _run(False, dtype, **params)
    for step, (a, b) in enumerate(zip(fused, reference)):
        assert all(torch.equal(x, y) for x, y in zip(a, b)), f"step {step} differs"
    assert any(r.any() for *_, r in reference)  # the scene recovers some rows: that path ran too


def test_an_env_rollout_keeps_the_same_beliefs():
    def rollout(fused):
        base = StalkAlignEnv(StalkAlignConfig(max_steps=12), num_envs=4, seed=3)
        env = TransformedEnv(base, ParticleBelief(200, gripper=base.config.gripper, seed=3, fused=fused))
        torch.manual_seed(0)  # the same random actions, auto-resets included
        return env.rollout(30, break_when_any_done=False)

    fused, reference = rollout(True), rollout(False)
    assert torch.equal(fused["next", "particles", "states"], reference["next", "particles", "states"])
    assert torch.equal(fused["next", "particles", "weights"], reference["next", "particles", "weights"])


def test_kernel_arguments_are_checked_before_the_raw_pointers_pass():
    weights = torch.rand(3, 10, dtype=torch.float64)
    with pytest.raises(TypeError, match="contiguous CPU torch.float64 or int64 tensors, got torch.float32"):
        fused_filter.systematic_draw(weights, 4, torch.rand(3))
    assert not fused_filter.usable(weights, torch.rand(3))  # mixed dtypes take the torch path


def test_indices_outside_the_set_are_refused_before_any_memory_is_read():
    states, gripper, _ = _scene(2, 10, torch.float32)
    by_coordinate = states.permute(2, 0, 1)
    segment = torch.zeros(2, 2, 2)
    segment[:, 1, 0] = 1.0
    bad = torch.tensor([[0, 10], [3, 4]])  # particle 10 of 10
    with pytest.raises(IndexError, match="ancestors out of range of the particles"):
        fused_filter.touching_segment(by_coordinate, bad, segment, segment_normal(segment))
    with pytest.raises(IndexError, match="index out of range of the particles"):
        fused_filter.replace_columns(by_coordinate, -bad, torch.zeros(6, 2, 2))
    with pytest.raises(IndexError, match="index out of range of the particles"):
        fused_filter.roughen(by_coordinate, torch.full((2, 10), 10), torch.ones(6, 2), torch.zeros(2, 6, 10))


def test_build_is_cached_per_source_flags_and_compiler(kernel, tmp_path, monkeypatch):
    monkeypatch.setenv("BEACON_CACHE", str(tmp_path))
    path = fused_filter.build()
    assert path.parent == tmp_path and path.name.startswith("fused_filter-")
    built = path.stat().st_mtime_ns
    assert fused_filter.build() == path and path.stat().st_mtime_ns == built  # not compiled again


@pytest.fixture
def fresh_library():
    fused_filter._library.cache_clear()
    yield
    fused_filter._library.cache_clear()


def test_without_a_working_compiler_the_filter_warns_once_and_runs_in_torch(fresh_library, tmp_path, monkeypatch):
    monkeypatch.setenv("BEACON_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", "false")
    with pytest.raises(fused_filter.FusedFilterBuildError, match=r"false failed on fused_filter.cpp \(exit 1\)"):
        fused_filter.build()
    with pytest.warns(UserWarning, match="fused particle-filter kernel is not available, the filter runs in torch"):
        assert not fused_filter.usable(torch.zeros(1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        steps = _run(True, torch.float32, steps=2)  # the torch path, without another warning
    assert all(torch.isfinite(w).all() for _, w, _, _ in steps)


def plant(library, marker):
    """Compile, under `library`'s name, a library whose constructor creates `marker` when it is loaded."""
    source = library.with_name("planted.c")
    source.write_text(
        f'#include <stdio.h>\n__attribute__((constructor)) static void run(void) {{ fclose(fopen("{marker}", "w")); }}\n'
    )
    subprocess.run(
        [fused_filter.compiler(), "-x", "c", "-shared", "-fPIC", "-o", str(library), str(source)], check=True
    )
    source.unlink()


def test_a_library_planted_in_the_cache_is_never_loaded(fresh_library, tmp_path, monkeypatch):
    """A .so planted under the expected name had its constructor run, then an ImportError traceback."""
    cache, marker = tmp_path / "cache", tmp_path / "pwned"
    monkeypatch.setenv("BEACON_CACHE", str(cache))
    cache.mkdir(mode=0o700)
    library = fused_filter.library_path(fused_filter.compiler())
    plant(library, marker)
    assert fused_filter._library() is not None and not marker.exists()  # built over it: no hash was recorded
    assert fused_filter.verified(library) == library
    fused_filter._library.cache_clear()
    plant(library, marker)  # the same, in a folder others may write: not even built over
    cache.chmod(0o777)
    with pytest.warns(UserWarning, match="not a folder that only its owner, this user, may write") as caught:
        assert not fused_filter.usable(torch.zeros(1))
    assert len(caught) == 1 and not marker.exists()


def test_beacon_fused_filter_0_turns_the_kernel_off(fresh_library, monkeypatch):
    monkeypatch.setenv("BEACON_FUSED_FILTER", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not fused_filter.usable(torch.zeros(1))
