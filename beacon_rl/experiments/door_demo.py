"""`beacon demo --domain door`: a scripted belief-reading probe on a batch of latched doors.

The probe turns the latch to 95 degrees in the direction its latch belief favours, then
turns the handle the way the handle belief favours while pulling; a failed handle turn
flips the latch belief (o_H = 0), a failed pull at full turn flips the handle belief
(o_D = 0), and the probe follows. It prints the belief over directions as it sharpens
and writes the two histograms over time (env 0) and a frame of the final state.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from beacon_rl.envs.latched_door import HANDLE, LATCH, NONE, LatchedDoorConfig, LatchedDoorEnv
from beacon_rl.transforms.categorical_belief import CategoricalBelief

FULL_TURN = 95.0  # past every threshold (<= 90) and inside the part limit
COMMIT = 0.1  # the handle turns back once its current side has less than this probability


class DoorProbe:
    """Stateless batched probe: its next action follows from the observation and the belief."""

    def __init__(self, config: LatchedDoorConfig, n_bins: int):
        self.config, self.half = config, n_bins // 2
        self.latch_xy = torch.tensor(config.latch_pos)
        self.handle_xy = torch.tensor(config.handle_pos)

    def directions(self, belief: torch.Tensor, handle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signs (+1 CCW / -1 CW) to turn the latch and the handle, [B] each.

        The latch goes the more probable way. The handle keeps the way it is already turned
        until that side drops below COMMIT: failed pulls at small angles only rule out the
        small thresholds of that side, which would otherwise flip a greedy choice half way.
        """
        h = self.half
        p_ccw_latch = belief[:, h : 2 * h].sum(-1)
        p_ccw_handle = belief[:, 3 * h :].sum(-1)
        sign = lambda p: torch.where(p >= 0.5 - 1e-4, 1.0, -1.0)  # noqa: E731  (a tie, up to rounding, turns CCW)
        side = torch.sign(handle)
        p_side = torch.where(side > 0, p_ccw_handle, 1.0 - p_ccw_handle)
        handle_dir = torch.where((side != 0) & (p_side > COMMIT), side, sign(p_ccw_handle))
        return sign(p_ccw_latch), handle_dir

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        c = self.config
        ee, closed = td["proprio"][:, :2], td["proprio"][:, 3] > 0.5
        held = td["grasp"][:, 0]
        latch, handle = td["latch_angle"][:, 0], td["handle_angle"][:, 0]
        dir_latch, dir_handle = self.directions(td["belief"], handle)
        latch_target, handle_target = FULL_TURN * dir_latch, FULL_TURN * dir_handle

        latch_set = (latch - latch_target).abs() < 0.5
        goal = torch.where(latch_set, HANDLE, LATCH)
        goal_xy = torch.where((goal == LATCH)[:, None], self.latch_xy, self.handle_xy)
        at_goal = (goal_xy - ee).norm(dim=-1) <= 0.5 * c.grasp_radius
        holding_goal = held == goal

        move = (goal_xy - ee).clamp(-c.max_move, c.max_move) * (~holding_goal)[:, None]
        closed_on_nothing = closed & (held == NONE)
        grip = torch.where(holding_goal | (at_goal & ~closed_on_nothing), 1.0, -1.0)
        turn_to = torch.where(goal == LATCH, latch_target - latch, handle_target - handle)
        dpsi = (turn_to * holding_goal).clamp(-c.max_rotation, c.max_rotation)
        pull = ((held == HANDLE) & (handle * dir_handle >= c.threshold_min)).float()
        td.set("action", torch.cat((move, dpsi[:, None], grip[:, None], pull[:, None]), dim=-1))
        return td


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


def run(args: argparse.Namespace) -> int:
    config = LatchedDoorConfig()
    belief = CategoricalBelief(n_bins=12, epsilon=config.epsilon)
    base = LatchedDoorEnv(args.envs, config, seed=args.seed)
    env = TransformedEnv(base, belief)
    probe = DoorProbe(config, belief.n_bins)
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
