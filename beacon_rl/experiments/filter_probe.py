"""`beacon demo --probe`: a scripted probe of each domain with its belief filter listening.

Stalk: the blind ProbeScript (experts/stalk_probe.py) on a batch of stalks, the particle filter
(ParticleBelief + GaussianSummary) listening; printed every 20 steps: mean belief entropy, error
of the belief mean against the truth (centre in cm, angle in degrees) and contacts so far; at the
end, the belief's coverage of the truth (calibration.py: how often it lies outside the 95% / 99% regions);
written: a PNG of env 0 at a few steps. Door: the belief-reading DoorProbe (experts/door_probe.py);
printed: the belief over directions as it sharpens; written: both histograms over time (env 0)
and a frame of the final state.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import step_mdp

from beacon_rl.envs.latched_door import LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.envs.stalk_align import StalkAlignConfig, StalkAlignEnv
from beacon_rl.experts.stalk_probe import belief_errors
from beacon_rl.tasks import make_scripted_policy
from beacon_rl.tasks.calibration import nees, over_bounds
from beacon_rl.transforms.categorical_belief import CategoricalBelief
from beacon_rl.transforms.gaussian_summary import GaussianSummary
from beacon_rl.transforms.particle_belief import ParticleBelief

PARTICLES, WEIGHTS, TRUTH = ("particles", "states"), ("particles", "weights"), ("truth", "state")


def _report(step: int, td: TensorDictBase) -> tuple[float, float]:
    centre, angle = belief_errors(td)
    entropy = td.get(("belief_info", "entropy")).mean().item()
    contacts = td.get("contacts").float().mean().item()
    print(
        f"step {step:4d}  entropy {entropy:7.3f}  centre error mean {centre.mean().item():5.2f} / median "
        f"{centre.median().item():5.2f} cm  angle error median {angle.median().item():5.1f} deg  contacts/env {contacts:4.1f}"
    )
    return entropy, centre.mean().item(), centre.median().item()


def probe_stalk(args: argparse.Namespace) -> int:
    """The stalk probe with the particle filter listening: entropy and belief error every 20 steps, a PNG strip."""
    torch.manual_seed(args.seed)
    steps, frame_steps = 240, (0, 30, 90, 240)
    config = StalkAlignConfig(max_steps=steps + 1)
    base = StalkAlignEnv(config, num_envs=args.envs, seed=args.seed)
    probe = make_scripted_policy("stalk", "probe", config)
    belief = [ParticleBelief(1000, gripper=config.gripper, seed=args.seed), GaussianSummary()]
    env = TransformedEnv(base, Compose(InitTracker(), *belief, probe.make_tensordict_primer()))
    td = env.reset()
    print(f"stalk demo: B={args.envs} envs, N=1000 particles, k={config.k}, {steps} steps of a scripted probe")
    start = _report(0, td)
    frames = [base.render(0, td)]
    coverage = []  # the truth's NEES on every env-step from the env's first contact on
    for t in range(1, steps + 1):
        td = step_mdp(env.step(probe(td)))
        touched = (td.get("contacts") > 0).reshape(-1)
        coverage.append(nees(td.get(PARTICLES)[touched], td.get(WEIGHTS)[touched], td.get(TRUTH)[touched]))
        if t % 20 == 0:
            end = _report(t, td)
        if t in frame_steps:
            frames.append(base.render(0, td))
    print(f"start: mean entropy {start[0]:.3f}, centre error mean {start[1]:.2f} cm, median {start[2]:.2f} cm")
    print(f"end:   mean entropy {end[0]:.3f}, centre error mean {end[1]:.2f} cm, median {end[2]:.2f} cm")
    above_95, above_99 = over_bounds(torch.cat(coverage))
    print(
        f"coverage: the truth lies outside the belief's 95% region on {above_95:.1%} of the steps after a first "
        f"contact, outside its 99% region on {above_99:.1%} (a calibrated belief: 5% / 1%; docs/belief.md)"
    )
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "stalk_probe.png")
    _save_strip(frames, frame_steps, path)
    print(f"wrote {path}")
    return 0


def _save_strip(frames: list[np.ndarray], labels: tuple[int, ...], path: str) -> None:
    from PIL import Image, ImageDraw

    strip = Image.fromarray(np.concatenate(frames, axis=1))
    draw = ImageDraw.Draw(strip)
    width = frames[0].shape[1]
    for i, step in enumerate(labels):
        draw.text((i * width + 8, 8), f"env 0, step {step}", fill=(0, 0, 0))
    strip.save(path)


def _plot(
    path: str, belief: np.ndarray, entropy: list[np.ndarray], centres: np.ndarray, thresholds: np.ndarray
) -> None:
    """Env 0's latch and handle histograms over time (bins as rows) and every env's entropy trace."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = centres.size
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, part, block, truth in zip(axes[:2], ("latch", "handle"), (belief[:, :n], belief[:, n:]), thresholds):
        image = ax.imshow(
            block.T, aspect="auto", origin="lower", cmap="viridis", vmin=0, vmax=1, interpolation="nearest"
        )
        ax.set_yticks(range(n), [f"{c:+.1f}" for c in centres], fontsize=7)
        true_bin = int(np.abs(centres - truth).argmin())
        ax.axhline(true_bin, color="red", lw=1, ls="--", label=f"true {truth:+.1f} deg")
        ax.set(title=f"{part} belief, env 0", xlabel="step", ylabel="bin centre (deg)")
        ax.legend(loc="lower left", fontsize=8)
    fig.colorbar(image, ax=axes[1], label="probability")
    for trace in entropy:
        axes[2].plot(trace, lw=0.8, alpha=0.7)
    axes[2].set(title="belief entropy per env (first episode)", xlabel="step", ylabel="nats")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def probe_door(args: argparse.Namespace) -> int:
    """The door probe with the histogram belief listening: the beliefs as they sharpen, a PNG of both."""
    config = LatchedDoorConfig()
    belief = CategoricalBelief(n_bins=12, epsilon=config.epsilon)
    base = LatchedDoorEnv(config, num_envs=args.envs, seed=args.seed)
    env = TransformedEnv(base, belief)
    probe = make_scripted_policy("door", "probe", config)
    B, n, h = args.envs, belief.n_bins, belief.n_bins // 2

    td = env.reset()
    thresholds = td["truth", "thresholds"][0].numpy()  # env 0's first episode
    frame_image = None
    first_done = torch.full((B,), -1, dtype=torch.long)
    final = None
    beliefs, entropies = [td["belief"].clone()], [td["belief_info", "entropy"][:, 0].clone()]
    truth = " / ".join("CW" if v < 0 else "CCW" for v in thresholds)
    print(f"door demo: {B} envs, eps = {config.epsilon}, {n} bins per part; env 0 latch / handle turn {truth}")
    print(f"{'step':>5} {'env0 P_L(CW)':>13} {'P_H(CW)':>8} {'H (nats)':>9} | {'running':>7} {'mean H':>7}")
    for t in range(config.max_steps):
        out = env.step(probe(td))
        nxt = out["next"]
        done = nxt["done"][:, 0]
        newly = done & (first_done < 0)
        if newly[0]:
            frame_image = base.render(0)
        td = env.maybe_reset(step_mdp(out))
        first_done[newly] = t + 1
        final = nxt["metrics"].clone() if final is None else torch.where(newly[:, None], nxt["metrics"], final)
        beliefs.append(nxt["belief"].clone())
        entropies.append(nxt["belief_info", "entropy"][:, 0].clone())
        if t % 5 == 0 or bool((first_done > 0).all()):
            b, e = nxt["belief"][0], nxt["belief_info", "entropy"][:, 0]
            running = (first_done < 0) | newly
            env0 = (
                f"{b[:h].sum():13.3f} {b[n : n + h].sum():8.3f} {e[0]:9.3f}"
                if first_done[0] in (-1, t + 1)
                else " " * 32
            )
            print(f"{t + 1:>5} {env0} | {int(running.sum()):>7} {e[running].mean():7.3f}")
        if bool((first_done > 0).all()):
            break

    belief_t, entropy_t = torch.stack(beliefs), torch.stack(entropies)  # [T + 1, B, ...], index 0 = reset
    ends = torch.where(first_done > 0, first_done, len(beliefs) - 1) + 1
    traces = [entropy_t[: int(ends[b]), b].numpy() for b in range(B)]
    success = final["success"].float()
    print(
        f"first episodes: success {success.mean():.2f} ({int(success.sum())}/{B}), "
        f"T_exec {final['steps'].float().mean():.1f}, N_grasp {final['n_grasp'].float().mean():.2f}, "
        f"dtheta_L {final['dtheta_L'].mean():.2f} deg, dtheta_H {final['dtheta_H'].mean():.2f} deg"
    )

    os.makedirs(args.out, exist_ok=True)
    figure = os.path.join(args.out, "door_belief.png")
    _plot(figure, belief_t[: int(ends[0]), 0].numpy(), traces, belief.bin_centres.numpy(), thresholds)
    frame = os.path.join(args.out, "door_frame.png")
    from PIL import Image

    Image.fromarray(base.render(0) if frame_image is None else frame_image).save(frame)
    print(f"wrote {figure} and {frame}")
    return 0
