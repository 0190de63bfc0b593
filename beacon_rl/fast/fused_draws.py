"""FilterDraws' per-row draws in one C++ call (fused_draws.cpp, a torch extension): torch's numbers, faster.

The twin of FilterDraws' Python loop over the rows' generators (transforms/particle_belief.py);
tests/fast/test_fused_draws.py compares their numbers and generator states.

Why: each env row has its own torch.Generator, so a step's roughening noise is one `normal_` call per
row, and torch draws every word of its Mersenne twister through an out-of-line call. The extension
runs torch's own distribution code on each row's engine with the words produced a block at a time:
the same numbers and the same generator states afterwards (checked when it is loaded, and by the
tests), ~2x faster. It compiles for ~25 s, so it is only built ahead of time, by `build()`
(`make install` runs it through fused_filter.main()); where it is not built, or on a CPU without AVX2,
FilterDraws draws in Python, with the same numbers. Like the filter's kernel, it is loaded only when
`fused_filter.verified` (else one warning, and the draws run in Python).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.machinery
import importlib.util
import os
import warnings
from pathlib import Path

import torch

from beacon_rl.fast.fused_filter import (
    UntrustedLibraryError,
    cache_dir,
    compiler,
    cpu_identity,
    private_dir,
    record,
    verified,
)

SOURCE = Path(__file__).with_name("fused_draws.cpp")
FLAGS = ("-O3", "-mavx2", "-mfma")  # torch's AVX2 kernels, whose Box-Muller this reproduces


@functools.cache
def _name() -> str:
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(FLAGS).encode(), torch.__version__.encode(), cpu_identity().encode()):
        key.update(part)
    return f"fused_draws_{key.hexdigest()[:16]}"


def _supported() -> bool:
    return torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")


def buildable() -> bool:
    """A CPU with AVX2, a C++ compiler and ninja (which torch's extension builder needs)."""
    from torch.utils.cpp_extension import is_ninja_available

    return _supported() and compiler() is not None and is_ninja_available()


def build() -> Path | None:
    """Compile the extension (once per source, torch and CPU); its path, or None where it cannot be built."""
    if not buildable():
        return None
    from torch.utils.cpp_extension import load

    directory = private_dir(private_dir(cache_dir()) / _name())
    path = _path()
    try:
        verified(path)
    except UntrustedLibraryError:
        path.unlink()  # not the one built here: torch's load() would import it; build it again instead
    except FileNotFoundError:
        pass
    load(_name(), [str(SOURCE)], extra_cflags=list(FLAGS), build_directory=str(directory), verbose=False)
    record(path, path)
    return _built()


def _path() -> Path:
    return cache_dir() / _name() / f"{_name()}.so"


def _built() -> Path | None:
    return _path() if _path().exists() else None


@functools.cache
def extension():
    """The built extension, or None: not built, BEACON_FUSED_FILTER=0, or its draws differ from torch's here."""
    if os.environ.get("BEACON_FUSED_FILTER", "1") == "0" or not _supported():
        return None
    path = _built()
    if path is None:
        return None
    try:
        verified(path)
    except UntrustedLibraryError as error:
        warnings.warn(f"the fused per-row draws are not loaded, the filter draws in Python: {error}", stacklevel=2)
        return None
    spec = importlib.util.spec_from_file_location(
        _name(), path, loader=importlib.machinery.ExtensionFileLoader(_name(), str(path))
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    with torch.device("cpu"):  # a CPU check, whatever default device the caller has set
        return module if _draws_like_torch(module) else None


def _draws_like_torch(module) -> bool:
    """The extension's draws and the generators' states after them against torch's, on sizes that take
    each branch of torch's normal_fill."""
    for size in (16, 17, 6000):
        seeds = range(3)
        ours = [torch.Generator().manual_seed(s) for s in seeds]
        theirs = [torch.Generator().manual_seed(s) for s in seeds]
        offsets, noise = torch.empty(3), torch.empty(3, size)
        module.uniform_then_normal_rows(ours, offsets, noise)
        expected_offsets, expected = torch.empty(3), torch.empty(3, size)
        for offset, row, generator in zip(expected_offsets.unbind(0), expected.unbind(0), theirs):
            offset.uniform_(generator=generator)
            row.normal_(generator=generator)
        after = [torch.rand(700, generator=g) for g in ours], [torch.rand(700, generator=g) for g in theirs]
        if not (torch.equal(offsets, expected_offsets) and torch.equal(noise, expected)):
            return False
        if not all(torch.equal(a, b) for a, b in zip(*after)):
            return False
    return True


def usable(out: torch.Tensor, generators) -> bool:
    """Whether the extension can fill out [rows, ...] (float32, CPU, rows of >= 16 elements) from these generators."""
    return (
        out.dtype == torch.float32
        and out.device.type == "cpu"
        and (out.dim() == 1 or out[0].numel() >= 16)
        and all(g is not None and g.device.type == "cpu" for g in generators)
        and extension() is not None
    )
