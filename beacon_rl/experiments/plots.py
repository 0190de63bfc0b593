"""The reproduction's figures (matplotlib, Agg backend, PNG): the k ablation, the entropy curves, the door belief."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from beacon_rl.tasks.stats import running_mean_std


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def ablation_bars(per_k: dict[str, dict[str, torch.Tensor]], path) -> Path:
    """Bar plot of episode length and contact count (mean +- std over episodes) per k.

    per_k: {"0.1": {"steps": [E], "contacts": [E]}, ...}, in plotting order.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.4))
    ks = list(per_k)
    for ax, (key, label) in zip(axes, (("steps", "episode length (steps)"), ("contacts", "tactile contacts"))):
        values = [per_k[k][key].double() for k in ks]
        ax.bar(
            range(len(ks)),
            [float(v.mean()) for v in values],
            yerr=[float(v.std(unbiased=False)) for v in values],
            color=["#4c72b0", "#55a868", "#c44e52"][: len(ks)],
            capsize=4,
        )
        ax.set_xticks(range(len(ks)), [f"k = {k}" for k in ks])
        ax.set(ylabel=label, title=f"{label} (n = {', '.join(str(per_k[k][key].numel()) for k in ks)})")
    fig.suptitle("same BEACON policy, initial belief spread scaled by k")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def entropy_curves(curves: dict[str, list[torch.Tensor]], path) -> Path:
    """Belief entropy over time: per policy, the mean and +- 1 std band over the episodes still running."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for name, traces in curves.items():
        mean, std, _ = running_mean_std(traces)
        t = np.arange(mean.numel())
        line = ax.plot(t, mean.numpy(), label=f"{name} (n = {len(traces)})")[0]
        ax.fill_between(t, (mean - std).numpy(), (mean + std).numpy(), color=line.get_color(), alpha=0.2)
    ax.set(xlabel="step", ylabel="belief entropy h (nats)", title="uncertainty over an episode, k = 1.0")
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def door_belief(belief: torch.Tensor, centres: torch.Tensor, thresholds: torch.Tensor, path) -> Path:
    """Latch and handle histograms over one episode (bins as rows, steps as columns), true bins marked.

    belief [T, 2 n_bins] (latch then handle), centres [n_bins] signed degrees, thresholds [2].
    """
    plt = _pyplot()
    n = centres.numel()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, part, block, truth in zip(axes, ("latch", "handle"), (belief[:, :n], belief[:, n:]), thresholds.tolist()):
        image = ax.imshow(
            block.T.numpy(), aspect="auto", origin="lower", cmap="viridis", vmin=0, vmax=1, interpolation="nearest"
        )
        ax.set_yticks(range(n), [f"{c:+.1f}" for c in centres.tolist()], fontsize=7)
        ax.axhline(int((centres - truth).abs().argmin()), color="red", lw=1, ls="--", label=f"true {truth:+.1f} deg")
        ax.set(title=f"{part} belief over the episode", xlabel="step", ylabel="bin (deg)")
        ax.legend(loc="lower left", fontsize=8)
    fig.colorbar(image, ax=axes[1], label="probability")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
