"""One particle-filter update (eq. 1-2 likelihood + manifold sampling + resampling), batched torch vs per-particle NumPy.

Scene: B = 64 envs x N = 1000 particles drawn around a noisy estimate of an env-like stalk
(StalkAlignConfig's prior std), every gripper touching its stalk with the palm, so each
env runs the likelihood, the manifold step (M = 100) and, with resample_below = 1, a
systematic resampling with roughening. The reference is the same algorithm written
straightforwardly: Python loops over envs and particles, math/NumPy scalar code. It runs
on a subset of the envs and its time is scaled to B (it is linear in B), as printed.
The default path (the C++ kernel of fused_filter, on CPU) and the torch path it replaces
(ParticleFilter(fused=False), the same numbers bit for bit, checked here) are timed in the same
run, and with --compile also ParticleFilter(compile=True); the last lines are the default path's
median and its speedup over the reference in the same run (wall time), after the same two in CPU
time, which other jobs on the machine disturb less. --profile adds the per-stage profile of one
update for both paths, and a scaling table over B x N follows (--no-scaling skips it).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/belief_update.py [--profile] [--compile]
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import resource
import time

import numpy as np
import torch
from timing import cpu_model, median_seconds  # benchmarks/timing.py (run as scripts)

from beacon_rl.envs import StalkAlignConfig
from beacon_rl.envs.geometry import capsule_touching_segment, gripper_segments, stalk_params, stalk_state
from beacon_rl.fast import fused_filter
from beacon_rl.heap import applied_megabytes, keep_freed_memory
from beacon_rl.seeding import env_generators
from beacon_rl.transforms import ParticleFilter
from beacon_rl.transforms.particle_belief import FilterDraws


def make_scene(batch: int, n: int, seed: int = 0):
    """States, weights, grippers (touching the truth with the palm), contacts, estimate, std."""
    config = StalkAlignConfig()
    g = torch.Generator().manual_seed(seed)
    truth = stalk_state(
        torch.stack(
            (
                torch.rand(batch, generator=g) * 10 - 5,
                torch.rand(batch, generator=g) * 10 - 5,
                1 + 2 * torch.rand(batch, generator=g),
                (torch.rand(batch, generator=g) - 0.5) * math.pi,
                1 + torch.rand(batch, generator=g),
            ),
            -1,
        )
    )
    std = torch.tensor(config.prior_std).expand(batch, 5)
    estimate = stalk_state(stalk_params(truth) + std * torch.randn(batch, 5, generator=g))
    pf = ParticleFilter(n, gripper=config.gripper)
    states, weights = pf.initial(estimate, std, filter_draws(batch, seed))
    # gripper facing the stalk along its normal, palm centre on the surface
    phi = stalk_params(truth)[:, 3]
    normal = torch.stack((torch.sin(phi), -torch.cos(phi)), -1)
    xy = truth[:, :2] + normal * truth[:, 5:6]
    theta = torch.atan2(-normal[:, 1], -normal[:, 0])
    gripper = torch.stack((xy[:, 0], xy[:, 1], torch.cos(theta), torch.sin(theta)), -1)
    contact = torch.ones(batch, dtype=torch.long)
    return states, weights, gripper, contact, estimate, std, config.gripper


def filter_draws(batch: int, seed: int, fused: bool = True) -> FilterDraws:
    """The filter's random numbers for `batch` envs: one generator per env, as ParticleBelief gives them."""
    return FilterDraws(env_generators(seed, batch), torch.float32, torch.device("cpu"), fused=fused)


# ---------------------------------------------------------------- the NumPy reference
def _segment_distance(p0, p1, q0, q1):
    """Closest points of two 2D segments (Ericson 5.1.9), plain scalar code: (distance, cp, cq)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-9 and e <= 1e-9:
        s = t = 0.0
    elif a <= 1e-9:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    else:
        c = float(d1 @ r)
        if e <= 1e-9:
            t, s = 0.0, min(max(-c / a, 0.0), 1.0)
        else:
            b = float(d1 @ d2)
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-9 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t, s = 0.0, min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t, s = 1.0, min(max((b - c) / a, 0.0), 1.0)
    cp, cq = p0 + d1 * s, q0 + d2 * t
    return float(np.linalg.norm(cp - cq)), cp, cq


def _axis(s):
    phi = 0.5 * math.atan2(s[4], s[3])
    half = 0.5 * max(s[2], 0.0)
    off = np.array([math.cos(phi), math.sin(phi)]) * half
    return s[:2] - off, s[:2] + off


def _surface(pf: ParticleFilter) -> bool:
    """Whether the filter scores contacts two-sided (filters before the choice, for a "before" run: eq. 1)."""
    return getattr(pf, "likelihood", "paper") == "surface"


def _roughening(pf: ParticleFilter) -> float:
    return getattr(pf, "roughening_scale", pf.roughening)


def _likelihood(s, segments, z, sigma_c, eps, surface=True):
    a0, a1 = _axis(s)
    dists = [_segment_distance(a0, a1, seg[0], seg[1])[0] for seg in segments]
    d_min = min(dists)
    x = (s[5] - d_min) / sigma_c
    if z < 0:
        return 1.0 - 1.0 / (1.0 + math.exp(-x))
    alpha = 2.0 / (1.0 + math.exp(abs(x))) if surface else 1.0 / (1.0 + math.exp(-x))
    return alpha if dists[z] <= d_min + 1e-9 else alpha * eps  # k_hat == z; ties (an axis through a corner) match


def _touch(s, seg):
    """Move capsule s along the contact normal until its surface touches seg (the same two steps as the torch code)."""
    s = s.copy()
    a0, a1 = _axis(s)
    dist, cp, cq = _segment_distance(a0, a1, seg[0], seg[1])
    if dist <= 1e-6:
        u = seg[1] - seg[0]
        n = np.array([-u[1], u[0]]) / max(np.linalg.norm(u), 1e-9)
        if (s[:2] - seg[0]) @ n < 0:
            n = -n
        depth = min((a0 - seg[0]) @ n, (a1 - seg[0]) @ n)
        s[:2] += (s[5] - depth) * n
        a0, a1 = _axis(s)
        dist, cp, cq = _segment_distance(a0, a1, seg[0], seg[1])
    if dist > 1e-9:
        s[:2] += (s[5] - dist) * (cp - cq) / dist
    return s


def _systematic(weights, num, rng):
    cdf, out, i = np.cumsum(weights), [], 0
    u0 = rng.random()
    for j in range(num):
        u = (u0 + j) / num
        while i < len(cdf) - 1 and cdf[i] <= u * cdf[-1]:
            i += 1
        out.append(i)
    return out


def reference_update(states, weights, segments, z, floor, pf: ParticleFilter, rng):
    """One env's update, particle by particle; floor [6] is the roughening floor (ParticleFilter.spread_floor).

    The recovery (step 3) is left out: the benchmark scene never takes it."""
    n, m = len(states), pf.num_manifold
    lik = np.array([_likelihood(s, segments, z, pf.sigma_c, pf.epsilon, _surface(pf)) for s in states])
    prior = weights.copy()
    states = states.copy()
    if z >= 0 and m > 0:
        ancestors = _systematic(prior, m, rng)
        post = prior * lik
        replace = sorted(range(n), key=lambda i: post[i])[:m]
        kept_mass = max(1.0 - sum(prior[i] for i in replace), 1e-30)
        f = m / n
        prior = prior * (1 - f) / kept_mass
        for i, a in zip(replace, ancestors):
            states[i] = _touch(states[a], segments[z])
            prior[i] = f / m
            lik[i] = _likelihood(states[i], segments, z, pf.sigma_c, pf.epsilon, _surface(pf))
    post = prior * lik
    post = post / post.sum()
    ess = 1.0 / float((post**2).sum())
    if ess < pf.resample_below * n:
        mean = (post[:, None] * states).sum(0)
        spread = np.sqrt(np.maximum((post[:, None] * states**2).sum(0) - mean**2, 0.0))
        new = []
        for i in _systematic(post, n, rng):
            s = states[i] + _roughening(pf) * np.maximum(spread, floor) * rng.normal(size=6)
            s[2], s[5] = max(s[2], 0.0), max(s[5], 0.0)
            s[3:5] /= max(math.hypot(s[3], s[4]), 1e-9)
            new.append(s)
        states, post = np.array(new), np.full(n, 1.0 / n)
    return states, post, ess


STAGES = ("log_likelihood", "touching", "_add_manifold", "_reseed", "_resample_roughened")
KERNELS = (
    "contact_log_likelihood",
    "touching_segment",
    "replace_columns",
    "systematic_draw",
    "weighted_std",
    "roughen",
)
DRAWS = ("uniform", "normal", "uniform_then_normal")


def profile_stages(pf: ParticleFilter, update, repeats: int, label: str) -> None:
    """Per-stage CPU time of one update (torch.profiler around the filter's stage methods) and the top ops."""
    from torch.profiler import profile, record_function

    # the filter's stage methods, the kernel's entry points (absent before it) and the per-row random draws
    owners = [(type(pf), STAGES, ""), (FilterDraws, DRAWS, "draws."), (fused_filter, KERNELS, "kernel ")]
    originals = [(owner, name, prefix, getattr(owner, name, None)) for owner, names, prefix in owners for name in names]
    originals = [entry for entry in originals if entry[3] is not None]

    def timed(name, fn):
        def stage(*args, **kwargs):
            with record_function(f"stage {name}"):
                return fn(*args, **kwargs)

        return stage

    for owner, name, prefix, fn in originals:
        setattr(owner, name, timed(prefix + name, fn))
    try:
        update()
        with profile() as prof:
            for _ in range(repeats):
                with record_function("stage update"):
                    update()
    finally:
        for owner, name, _, fn in originals:
            setattr(owner, name, fn)
    events = prof.key_averages()
    print(
        f"per-stage profile, {label} ({repeats} updates, CPU ms per update; nested stages are included in their parent):"
    )
    for event in sorted((e for e in events if e.key.startswith("stage ")), key=lambda e: -e.cpu_time_total):
        print(
            f"  {event.key[6:]:22s} {event.cpu_time_total / 1e3 / repeats:8.3f} ms  ({event.count / repeats:g} calls)"
        )
    print("top ops by self time (ms per update):")
    ops = sorted((e for e in events if not e.key.startswith("stage ")), key=lambda e: -e.self_cpu_time_total)
    for event in ops[:12]:
        print(
            f"  {event.key:22s} {event.self_cpu_time_total / 1e3 / repeats:8.3f} ms  ({event.count / repeats:g} calls)"
        )


def scaling_table(geometry) -> None:
    """Microseconds per particle-update of the default path over B x N, few repeats for the big sizes."""
    sizes_n = (100, 1000, 10000)
    print("scaling (default path, us per particle-update = update time / (B N)):")
    print("  B \\ N " + "".join(f"{n:>10d}" for n in sizes_n))
    for b in (1, 64, 1024):
        row = []
        for n in sizes_n:
            *scene, _ = make_scene(b, n)
            pf = ParticleFilter(n, resample_below=1.0, gripper=geometry)
            update = functools.partial(pf.update, *scene, filter_draws(b, 1))
            t = median_seconds(update, max(1, min(20, 2_000_000 // (b * n))))
            row.append(t * 1e6 / (b * n))
        print(f"  {b:6d} " + "".join(f"{v:10.4f}" for v in row))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--reference-envs", type=int, default=2, help="envs the NumPy loop runs (scaled to --envs)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--profile", action="store_true", help="print the per-stage profile of one update")
    parser.add_argument("--compile", action="store_true", help="also time ParticleFilter(compile=True)")
    parser.add_argument("--no-scaling", action="store_true", help="skip the B x N scaling table")
    args = parser.parse_args(argv)
    keep_freed_memory()  # as the `beacon` command does (beacon_rl/heap.py)

    print(
        f"machine: {cpu_model()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"torch threads {torch.get_num_threads()}, numpy {np.__version__}"
    )
    states, weights, gripper, contact, estimate, std, geometry = make_scene(args.envs, args.particles)
    pf = ParticleFilter(args.particles, resample_below=1.0, gripper=geometry)
    gen = filter_draws(args.envs, 1)
    kernel = fused_filter.usable(states)
    print(
        f"default path: {'the fused C++ kernel' if kernel else 'torch (the kernel is not built or not used)'}; "
        f"heap slack {applied_megabytes()} MB (BEACON_HEAP_SLACK_MB)"
    )

    def update():
        return pf.update(states, weights, gripper, contact, estimate, std, gen)

    t_default = median_seconds(update, args.repeats)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt  # counted once warm, over the CPU-time runs
    cpu_default = median_seconds(update, args.repeats, clock=time.process_time)
    faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / (args.repeats + 1)
    torch_pf = dataclasses.replace(pf, fused=False)
    torch_draws = filter_draws(args.envs, 1, fused=False)

    def torch_update():
        return torch_pf.update(states, weights, gripper, contact, estimate, std, torch_draws)

    fresh_default = pf.update(states, weights, gripper, contact, estimate, std, filter_draws(args.envs, 1))
    same = all(torch.equal(a, b) for a, b in zip(torch_update(), fresh_default))
    t_torch = median_seconds(torch_update, args.repeats)
    if args.profile:
        profile_stages(pf, update, args.repeats, "default path")
        profile_stages(torch_pf, torch_update, args.repeats, "torch path")

    sub = min(args.reference_envs, args.envs)
    pose = torch.stack((gripper[:, 0], gripper[:, 1], torch.atan2(gripper[:, 3], gripper[:, 2])), -1)
    segments = gripper_segments(pose.double(), geometry).numpy()
    s_np, w_np = states.double().numpy(), weights.double().numpy()
    # a filter from before the roughening floor (commit 35841b7, for the "before" profile) has none
    floor = pf.spread_floor(std.double()).numpy() if hasattr(pf, "spread_floor") else np.zeros((args.envs, 6))
    rng = np.random.default_rng(1)

    def reference():
        for b in range(sub):
            reference_update(s_np[b], w_np[b], segments[b], int(contact[b]), floor[b], pf, rng)

    t_ref = median_seconds(reference, 3) * args.envs / sub
    cpu_ref = median_seconds(reference, 3, clock=time.process_time) * args.envs / sub

    # same numbers: eq. 1-2 from both on env 0
    lik_torch = pf.log_likelihood(states[:1], gripper[:1], contact[:1]).exp()[0].double()
    lik_ref = torch.tensor(
        [_likelihood(s, segments[0], int(contact[0]), pf.sigma_c, pf.epsilon, _surface(pf)) for s in s_np[0]]
    )
    moved = capsule_touching_segment(states[0, :200].double(), torch.as_tensor(segments[0, 1]))
    moved_ref = torch.tensor(np.array([_touch(s, segments[0, 1]) for s in s_np[0, :200]]))
    print(
        f"check: eq. 1-2 likelihoods agree to {float((lik_torch - lik_ref).abs().max()):.1e}, "
        f"manifold projections to {float((moved - moved_ref).abs().max()):.1e} cm"
    )
    print(
        f"scene: B={args.envs} envs x N={args.particles} particles, palm contact in every env, "
        f"M={pf.num_manifold} manifold particles, resampling every row"
    )
    if args.compile:
        compiled = ParticleFilter(args.particles, resample_below=1.0, gripper=geometry, compile=True)
        t0 = time.perf_counter()
        compiled.update(states, weights, gripper, contact, estimate, std, gen)
        t_first = time.perf_counter() - t0
        t_compiled = median_seconds(
            lambda: compiled.update(states, weights, gripper, contact, estimate, std, gen), args.repeats
        )
        print(
            f"batched torch, compile=True (first call {t_first:.1f} s): median {t_compiled * 1e3:8.2f} ms "
            f"({args.repeats} runs), {t_ref / t_compiled:.0f}x the reference"
        )
    print(
        f"NumPy per-particle:    median {t_ref * 1e3:8.2f} ms (loop over {sub} of {args.envs} envs, 3 runs, "
        f"scaled x{args.envs / sub:g})"
    )
    if not args.no_scaling:
        scaling_table(geometry)
    print(
        f"CPU time (process_time): default path median {cpu_default * 1e3:.2f} ms, NumPy reference "
        f"{cpu_ref * 1e3:.0f} ms (scaled as above): {cpu_ref / cpu_default:.0f}x"
    )
    print(
        f"torch path (fused=False): median {t_torch * 1e3:.2f} ms; the same states, weights, ESS and recovery "
        f"flags bit for bit: {same}"
    )
    print(
        f"default path: median {t_default * 1e3:.2f} ms ({args.repeats} runs, {faults:.0f} page faults per update), "
        f"{t_torch / t_default:.2f}x the torch path"
    )
    print(f"update_ms: {t_default * 1e3:.2f}")
    print(f"speedup: {t_ref / t_default:.0f}x")  # the default path vs the NumPy loop, same run


if __name__ == "__main__":
    main()
