"""The particle filter's hot loops in C++ (fused_filter.cpp), one pass over the particles each, for CPU tensors.

The twin of the torch code in transforms/particle_belief.py (contact_log_likelihood, the manifold
projection, weighted_std, the roughening) and transforms/resampling.py (systematic_draw), which
take it when `usable`; tests/fast/test_fused_filter.py runs both and compares them bit for bit.

Why: eager torch pays a dispatch and a pass through memory for each of the ~140 elementwise ops of
eq. 1-2 and the manifold projection; `torch.compile` fuses them, but compiles for tens of seconds in
every new process. The kernel performs the same float operations in the same order as the torch code
it replaces (built without FMA contraction or fast-math), so the filter's outputs are the same bit for
bit with or without it: it changes the speed, never the numbers (the tests compare them). Two pieces
of torch are not plain IEEE arithmetic, and the kernel follows them: its sqrt is MKL's vector sqrt where
torch uses it, and its sums follow the cascade order of torch's sum kernel, whose vector width is found
at load time. A load-time check compares both with this torch; if either differs, the kernel stays off.

The library is built with the system's C++ compiler ($CXX, else c++ or g++) on first use, in ~2 s, into
$BEACON_CACHE (default ~/.cache/beacon_rl), keyed by the source, the flags, the compiler and the CPU;
`main()` builds it ahead of time (`make install` does). Without a compiler, or with
BEACON_FUSED_FILTER=0, the filter runs its torch code (with one warning in the first case).
Loading a library runs its code, so only a verified one is loaded (`verified`): a regular file of
this user, in a cache folder nobody else may write, with the sha256 recorded when it was built. A
library that fails is rebuilt (a folder others may write: one warning, and the filter runs in torch).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch

from beacon_rl.envs.geometry import GripperGeometry

SOURCE = Path(__file__).with_name("fused_filter.cpp")
FLAGS = ("-std=c++17", "-O3", "-march=native", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared")
_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


class FusedFilterBuildError(RuntimeError):
    """The C++ compiler failed on fused_filter.cpp (its output is in the message)."""


class UntrustedLibraryError(RuntimeError):
    """A cached library this package cannot vouch for (see `verified`): never loaded."""


def compiler() -> str | None:
    """The C++ compiler to build with: $CXX, else the first of c++ and g++ on the PATH."""
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")


def library_path(cxx: str) -> Path:
    """Where the library for this source, these flags, this compiler and this CPU is (or will be) built."""
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=False).stdout
    key = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(FLAGS).encode(), version.encode(), cpu_identity().encode()):
        key.update(part)
    return cache_dir() / f"fused_filter-{key.hexdigest()[:16]}.so"


def cache_dir() -> Path:
    """Where the kernels are built: $BEACON_CACHE, else ~/.cache/beacon_rl."""
    return Path(os.environ.get("BEACON_CACHE") or Path.home() / ".cache" / "beacon_rl")


def private_dir(path: Path) -> Path:
    """`path`, made if missing (mode 0700); UntrustedLibraryError unless it is a folder (not a link) of this
    user that nobody else may write: whoever can write it chooses the code the process loads."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.lstat()
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        raise UntrustedLibraryError(
            f"{path} is not a folder that only its owner, this user, may write (chmod 700 it or set BEACON_CACHE)"
        )
    return path


def _record(library: Path) -> Path:
    return library.with_name(library.name + ".sha256")


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def record(built: Path, library: Path) -> None:
    """At build: record the hash of `built` (about to become `library`) beside `library`, for `verified`."""
    tmp = _record(library).with_suffix(f".tmp-{os.getpid()}")
    tmp.write_text(_digest(built) + "\n")
    os.replace(tmp, _record(library))


def verified(library: Path) -> Path:
    """`library` if it may be loaded: a regular file of this user, in a `private_dir`, not writable by
    others, whose bytes have the hash recorded when it was built; else UntrustedLibraryError."""
    private_dir(library.parent)
    st = library.lstat()
    if not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        raise UntrustedLibraryError(f"{library} is not a regular file that only this user may write")
    try:
        recorded = _record(library).read_text().strip()
    except OSError:
        recorded = None
    if recorded != _digest(library):
        raise UntrustedLibraryError(f"{library} is not the library recorded when it was built")
    return library


def cpu_identity() -> str:
    """The machine and its CPU's model and flags: -march=native code must not run on another CPU."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    picked = [line for line in lines if line.startswith(("model name", "flags"))][:2]
    return "\n".join([platform.machine(), platform.processor(), *picked])


def build(cxx: str | None = None) -> Path:
    """Compile fused_filter.cpp unless its library is already built; the path of the library.

    The compiler writes into a temporary file that is renamed into place, so processes building at
    once (a ParallelEnv's workers) never load a half-written library. A library already there is kept
    only if `verified` (a file planted under its name is built over, never loaded); the cache folder
    must be private (UntrustedLibraryError otherwise).
    """
    cxx = cxx or compiler()
    if cxx is None:
        raise FusedFilterBuildError("no C++ compiler found (set CXX, or install g++)")
    path = library_path(cxx)
    private_dir(path.parent)
    try:
        return verified(path)
    except (UntrustedLibraryError, FileNotFoundError):
        pass
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        partial = Path(tmp) / path.name
        done = subprocess.run([cxx, *FLAGS, "-o", str(partial), str(SOURCE)], capture_output=True, text=True)
        if done.returncode != 0:
            raise FusedFilterBuildError(
                f"{cxx} failed on {SOURCE.name} (exit {done.returncode}): {done.stderr.strip()}"
            )
        record(partial, path)
        os.replace(partial, path)
    return path


@functools.cache
def _library() -> ctypes.CDLL | None:
    """The built kernel, or None (with a warning) where it cannot be built or would not match torch."""
    if os.environ.get("BEACON_FUSED_FILTER", "1") == "0":
        return None
    try:
        library = ctypes.CDLL(str(verified(build())))
    except (FusedFilterBuildError, UntrustedLibraryError, OSError) as error:
        warnings.warn(
            f"the fused particle-filter kernel is not available, the filter runs in torch: {error}", stacklevel=2
        )
        return None
    with torch.device("cpu"):  # a CPU check, whatever default device the caller has set
        mismatch = _differs_from_torch(library)  # also sets library.vector_bytes
    if mismatch:
        warnings.warn(
            f"the fused particle-filter kernel's {mismatch} differs from torch's here; the filter runs in torch",
            stacklevel=2,
        )
        return None
    return library


def _differs_from_torch(library: ctypes.CDLL) -> str | None:
    """Which of the kernel's two non-elementwise pieces would round differently from this torch build: its sqrt
    (torch's may be MKL's) or its sums (torch's cascade order depends on its CPU vector width, found here and
    kept as library.vector_bytes). Elementwise +, -, *, / and fma are exact in both."""
    for dtype, suffix in _SUFFIX.items():
        probe = torch.logspace(-12, 12, 4097, dtype=dtype) * torch.linspace(1.0, 2.0, 4097, dtype=dtype)
        out = probe.clone()
        getattr(library, f"sqrt_{suffix}")(_vector_sqrt(dtype), *(_arg(a, dtype) for a in (out, len(out))))
        if not torch.equal(out, probe.sqrt()):
            return "sqrt"
    library.vector_bytes = next((width for width in (32, 64) if _sums_like_torch(library, width)), None)
    return "sum" if library.vector_bytes is None else None


def _sums_like_torch(library: ctypes.CDLL, vector_bytes: int) -> bool:
    generator = torch.Generator().manual_seed(0)
    for dtype, suffix in _SUFFIX.items():
        for n in (1, 3, 7, 16, 100, 1000, 1031, 4096, 10007):
            rows = torch.randn(8, n, dtype=dtype, generator=generator).exp_()
            sums = torch.empty(8, dtype=dtype)
            getattr(library, f"row_sums_{suffix}")(*(_arg(a, dtype) for a in (vector_bytes, rows, 8, n, sums)))
            if not torch.equal(sums, rows.sum(-1)):
                return False
    return True


@functools.cache
def _vector_sqrt(dtype: torch.dtype) -> ctypes.c_void_p:
    """torch's CPU sqrt where it is MKL's vector sqrt (vmsSqrt / vmdSqrt in libtorch_cpu), else null (std::sqrt)."""
    lib_dir = Path(torch.__file__).parent / "lib"
    for path in sorted(lib_dir.glob("libtorch_cpu.*")):
        try:
            fn = getattr(ctypes.CDLL(str(path)), "vmsSqrt" if dtype == torch.float32 else "vmdSqrt")
        except (OSError, AttributeError):
            continue
        return ctypes.cast(fn, ctypes.c_void_p)
    return ctypes.c_void_p(None)


def usable(*tensors: torch.Tensor) -> bool:
    """Whether the kernel can take these tensors: built, and all of them float32 or all float64 on the CPU."""
    dtype = tensors[0].dtype
    return (
        dtype in _SUFFIX
        and all(t.device.type == "cpu" for t in tensors)
        and all(t.dtype == dtype for t in tensors if t.is_floating_point())
        and _library() is not None
    )


def _call(name: str, dtype: torch.dtype, *args, with_sqrt: bool = False) -> int:
    fn = getattr(_library(), f"{name}_{_SUFFIX[dtype]}")
    return fn(*((_vector_sqrt(dtype),) if with_sqrt else ()), *(_arg(a, dtype) for a in args))


def _arg(value, dtype: torch.dtype):
    """A ctypes argument; tensors are passed as raw pointers, so their layout is checked here."""
    if isinstance(value, torch.Tensor):
        if value.dtype not in (dtype, torch.long) or value.device.type != "cpu" or not value.is_contiguous():
            raise TypeError(f"the fused filter kernel takes contiguous CPU {dtype} or int64 tensors, got {value.dtype}")
        return ctypes.c_void_p(value.data_ptr())
    return ctypes.c_double(value) if isinstance(value, float) else ctypes.c_int64(value)


def _checked(status: int, name: str) -> None:
    if status:
        raise IndexError(f"fused_filter: {name} out of range of the particles")


def contact_log_likelihood(
    by_coordinate: torch.Tensor,
    gripper: torch.Tensor,
    contact: torch.Tensor,
    geometry: GripperGeometry,
    sigma_c: float,
    epsilon: float,
    surface: bool = True,
) -> torch.Tensor:
    """particle_belief.contact_log_likelihood [B, N] of states by_coordinate [6, B, N] (contiguous)."""
    _, b, n = by_coordinate.shape
    dtype = by_coordinate.dtype
    gripper, contact = gripper.contiguous(), contact.long().contiguous()
    x, x_safe, mismatch = torch.empty((3, b, n), dtype=dtype, device="cpu")
    _call(
        "contact_terms",
        dtype,
        *(
            by_coordinate,
            gripper,
            contact,
            b,
            n,
            geometry.palm_width / 2,
            geometry.finger_length,
            sigma_c,
            int(surface),
            x,
            x_safe,
            mismatch,
        ),
        with_sqrt=True,
    )
    log_alpha = torch.nn.functional.logsigmoid(x_safe)
    log_epsilon = math.log(epsilon) if epsilon > 0 else 0.0
    _call("contact_combine", dtype, log_alpha, x, mismatch, contact, b, n, log_epsilon, int(epsilon == 0), int(surface))
    return log_alpha


def touching_segment(
    by_coordinate: torch.Tensor, ancestors: torch.Tensor, segment: torch.Tensor, normal: torch.Tensor
) -> torch.Tensor:
    """geometry.capsule_touching_segment of the particles by_coordinate[:, b, ancestors[b]] [6, B, N] with row b's
    segment [B, 2, 2] (normal [B, 2]: its unit normal): [6, B, M], contiguous."""
    _, b, n = by_coordinate.shape
    m = ancestors.shape[1]
    out = torch.empty((6, b, m), dtype=by_coordinate.dtype, device="cpu")
    args = (by_coordinate, b, n, ancestors.contiguous(), m, segment.contiguous(), normal.contiguous(), out)
    _checked(_call("touching_segment", by_coordinate.dtype, *args, with_sqrt=True), "ancestors")
    return out


def replace_columns(by_coordinate: torch.Tensor, index: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """A copy of states by_coordinate [6, B, N] with particle index[b, j] of row b replaced by values[:, b, j]
    (values [6, B, M]; the indices of a row distinct)."""
    out = by_coordinate.clone()
    _, b, n = by_coordinate.shape
    _checked(
        _call("scatter_columns", out.dtype, out, b, n, index.contiguous(), index.shape[1], values.contiguous()), "index"
    )
    return out


def weighted_std(by_coordinate: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """particle_belief.weighted_std [B, 6] of states by_coordinate [6, B, N] with normalised weights [B, N]."""
    _, b, n = by_coordinate.shape
    out = torch.empty((6, b), dtype=by_coordinate.dtype, device="cpu")
    _call(
        "weighted_std",
        by_coordinate.dtype,
        _library().vector_bytes,
        by_coordinate,
        weights.contiguous(),
        b,
        n,
        out,
        with_sqrt=True,
    )
    return out.T


def systematic_draw(weights: torch.Tensor, num: int, offset: torch.Tensor) -> torch.Tensor:
    """resampling.systematic_draw of weights [R, N] with offsets [R]: indices [R, num]."""
    rows, n = weights.shape
    out = torch.empty((rows, num), dtype=torch.long, device="cpu")
    if _call("systematic_draw", weights.dtype, weights.contiguous(), rows, n, num, offset.contiguous(), out):
        raise ValueError("systematic_draw: every row of weights must be >= 0 with a positive, finite sum")
    return out


def roughen(by_coordinate: torch.Tensor, index: torch.Tensor, scale: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """by_coordinate[:, r, index[r]] [6, R, N] plus scale [6, R] times noise (laid out [R, 6, N]), with d and r
    clamped to >= 0 and the angle pair normalised, as ParticleFilter._resample_roughened: [6, R, N]."""
    _, rows, n = by_coordinate.shape
    out = torch.empty_like(by_coordinate)
    args = (by_coordinate, rows, n, index.contiguous(), scale.contiguous(), noise, out)
    _checked(_call("roughen", by_coordinate.dtype, *args), "index")
    return out


def main() -> None:
    """Build and check the kernels ahead of time (`make install`): this one and fused_draws' extension, which
    is only ever built here; without a compiler, say so and carry on."""
    from beacon_rl.fast import fused_draws

    library = _library()
    status = f"built in {library._name}" if library is not None else "not used, the filter runs in torch (see above)"
    print(f"fused particle-filter kernel: {status}")
    try:
        built = fused_draws.build()
    except (OSError, RuntimeError, subprocess.SubprocessError) as error:
        built, reason = None, f"the build failed: {error}"
    else:
        reason = "no C++ compiler, ninja or AVX2 here"
    used = built is not None and fused_draws.extension() is not None
    status = (
        f"built in {built}" if used else f"not used ({reason if built is None else 'its draws differ from torch here'})"
    )
    print(f"fused per-row draws: {status}; without it the filter draws row by row in Python, with the same numbers")
