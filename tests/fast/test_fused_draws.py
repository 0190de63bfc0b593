"""FilterDraws through fused_draws' extension: torch's numbers and generator states, row by row."""

import pytest
import torch

from beacon_rl.fast import fused_draws
from beacon_rl.seeding import env_generators
from beacon_rl.transforms.particle_belief import FilterDraws


@pytest.fixture(scope="module", autouse=True)
def extension():
    """Built here if `make install` has not built this source yet (~25 s), and it must load: else every
    comparison below would compare the Python loop with itself."""
    if not fused_draws.buildable():
        pytest.skip("no C++ compiler, ninja or AVX2: FilterDraws draws row by row in Python")
    if fused_draws.extension() is None:
        fused_draws.build()
        fused_draws.extension.cache_clear()
    assert fused_draws.extension() is not None, "built, yet its draws differ from torch's"


def _pair(rows=7, seed=5):
    return (
        FilterDraws(env_generators(seed, rows, "cpu"), torch.float32, torch.device("cpu"), fused=f)
        for f in (True, False)
    )


def _after(draws):  # the generators' next numbers: their states must agree too
    return torch.stack([torch.rand(50, generator=g) for g in draws.generators])


@pytest.mark.parametrize("shape", [(16,), (17,), (1000, 5), (6, 1000), (6, 1001)])
def test_normal_draws_and_states_are_torchs(shape):
    fused, python = _pair()
    assert torch.equal(fused.normal(*shape), python.normal(*shape))
    assert torch.equal(fused.normal(*shape, dim=1), python.normal(*shape, dim=1))
    assert torch.equal(_after(fused), _after(python))


def test_uniform_then_normal_is_uniform_followed_by_normal():
    fused, python = _pair(rows=64)
    offsets, noise = fused.uniform_then_normal(6, 1000)
    assert torch.equal(offsets, python.uniform())
    assert torch.equal(noise, python.normal(6, 1000))
    assert torch.equal(fused.uniform(), python.uniform())
    assert torch.equal(_after(fused), _after(python))


def test_a_subset_of_rows_draws_from_its_own_generators():
    fused, python = _pair(rows=9)
    index = torch.tensor([7, 2, 4])
    assert torch.equal(fused.rows(index).normal(6, 100), python.rows(index).normal(6, 100))
    assert torch.equal(_after(fused), _after(python))


def test_what_the_extension_does_not_take_goes_row_by_row_with_the_same_numbers():
    for shape in [(3,), (5, 3)]:  # rows under 16 numbers: torch's other normal kernel
        fused, python = _pair()
        assert not fused_draws.usable(torch.empty(7, *shape), fused.generators)
        assert torch.equal(fused.normal(*shape), python.normal(*shape))
    doubles = FilterDraws(env_generators(5, 7, "cpu"), torch.float64, torch.device("cpu"))
    assert not fused_draws.usable(torch.empty(7, 100, dtype=torch.float64), doubles.generators)
    assert doubles.normal(100).dtype == torch.float64
    assert not fused_draws.usable(torch.empty(2, 100), [torch.Generator(), None])  # the global RNG


def test_beacon_fused_filter_0_turns_the_extension_off(monkeypatch):
    fused_draws.extension.cache_clear()
    monkeypatch.setenv("BEACON_FUSED_FILTER", "0")
    try:
        assert fused_draws.extension() is None
    finally:
        fused_draws.extension.cache_clear()


def test_a_library_planted_under_the_extensions_name_is_never_loaded(tmp_path, monkeypatch):
    from test_fused_filter import plant

    cache, marker = tmp_path / "cache", tmp_path / "pwned"
    monkeypatch.setenv("BEACON_CACHE", str(cache))
    (cache / fused_draws._name()).mkdir(mode=0o700, parents=True)
    cache.chmod(0o700)
    plant(fused_draws._path(), marker)
    fused_draws.extension.cache_clear()
    try:
        with pytest.warns(UserWarning, match="is not the library recorded when it was built") as caught:
            assert fused_draws.extension() is None
    finally:
        fused_draws.extension.cache_clear()
    assert len(caught) == 1 and not marker.exists()
