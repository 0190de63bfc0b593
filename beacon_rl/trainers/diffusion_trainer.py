"""DDPM training of the diffusion policy: AdamW, warm-up + cosine lr, grad clipping, EMA, validation by episode.

Every random draw of training (batch indices, diffusion noise and steps) comes from one seeded
generator whose state is checkpointed, and validation draws from its own generator reseeded at
every evaluation, so `--resume` reproduces an uninterrupted run bit for bit and the validation
loss is comparable across evaluations (same noise every time).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from beacon_rl.fast.flat_parameters import clip_flat_gradients_, flatten_parameters
from beacon_rl.files import UserError
from beacon_rl.modules.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig
from beacon_rl.trainers.checkpoint import check_checkpoint_matches, read_checkpoint, save_checkpoint
from beacon_rl.trainers.ema import EMA


@dataclass
class TrainerConfig:
    """Optimization settings. CPU-sensible defaults: the reference's lr 1e-4 / batch 256 / 500 warm-up
    steps assume hundreds of thousands of GPU steps; a few thousand CPU steps need a larger lr
    (1e-3: on 50 privileged demos and 2000 steps it cut the open-loop action error ~3x against
    3e-4) and a shorter warm-up. The rest follows diffusion_policy (AdamW betas, weight decay,
    EMA power 0.75); gradients are clipped at norm 1."""

    steps: int = 5000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 200
    grad_clip: float = 1.0
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    val_fraction: float = 0.1
    val_every: int = 250
    checkpoint_every: int = 500
    log_every: int = 50
    seed: int = 0

    # fields that may change between an interrupted run and its resume (they do not touch the math
    # of the steps already taken; a new `steps` changes the cosine schedule from then on)
    RESUMABLE = ("steps", "val_every", "checkpoint_every", "log_every")

    def __post_init__(self):
        self.betas = tuple(float(b) for b in self.betas)
        for name in ("steps", "batch_size", "val_every", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"TrainerConfig.val_fraction must be in (0, 1), got {self.val_fraction}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def split_by_episode(episode_index: torch.Tensor, val_fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample indices of the training and validation episodes: whole episodes go to one side, so
    validation measures generalization to unseen demonstrations, not to neighbouring steps."""
    episodes = torch.unique(episode_index)
    if episodes.numel() < 2:
        raise ValueError(f"a validation split by episode needs at least 2 episodes, the dataset has {episodes.numel()}")
    n_val = min(max(1, round(val_fraction * episodes.numel())), episodes.numel() - 1)
    order = torch.randperm(episodes.numel(), generator=torch.Generator().manual_seed(seed))
    val_episodes = episodes[order[:n_val]]
    is_val = torch.isin(episode_index, val_episodes)
    return torch.nonzero(~is_val).squeeze(-1), torch.nonzero(is_val).squeeze(-1)


def warmup_cosine(step: int, warmup: int, total: int) -> float:
    """lr multiplier: linear warm-up from 0 over `warmup` steps, then cosine decay to 0 at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1 + math.cos(math.pi * progress))


class DiffusionTrainer:
    """Trains a `DiffusionPolicy` on a row dataset, writing latest.pt / best.pt into `out_dir`.

    `fast` (default True): the policy's fast loss path (`DiffusionPolicy.fast`), a fused AdamW (one
    kernel over all parameters, ~4x faster on CPU than the per-parameter loop), and the parameters
    and gradients in flat buffers (`flatten_parameters`), so that gradient clipping and the EMA are
    a few ops over all of them. False runs the plain per-module, per-parameter reference the tests and
    benchmarks/policy_latency.py compare it with; both give the same steps to float rounding.
    `device`: where the policy, its EMA, the optimizer and the dataset's samples live; the training
    generator stays on the CPU (seeding.drawn_for), so a run draws the same batches and noise on every
    device and a checkpoint resumes on any of them.
    """

    def __init__(
        self,
        dataset,
        policy_config: DiffusionPolicyConfig,
        config: TrainerConfig,
        out_dir,
        logger=None,
        fast: bool = True,
        device=None,
    ):
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.dataset, self.policy_config, self.config, self.fast = dataset.to(self.device), policy_config, config, fast
        self.out_dir = Path(out_dir)
        self.logger = logger
        self.train_idx, self.val_idx = split_by_episode(dataset.episode_index, config.val_fraction, config.seed)
        torch.manual_seed(config.seed)
        self.policy = DiffusionPolicy(policy_config).to(self.device)
        self.policy.fast = fast
        self.policy.fit_normalizers(dataset[self.train_idx])
        self.flat_grads = flatten_parameters(self.policy)[1] if fast else None
        self.optimizer = torch.optim.AdamW(
            self.policy.parameters(),
            lr=config.lr,
            betas=config.betas,
            weight_decay=config.weight_decay,
            fused=fast,
        )
        self.lr_scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: warmup_cosine(s, config.warmup_steps, config.steps)
        )
        self.ema = EMA(self.policy, power=config.ema_power, max_decay=config.ema_max_decay, flat=fast)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.step = 0
        self.best_val_loss = math.inf
        self.warm_start_from: str | None = None

    # ---- checkpoints -------------------------------------------------------------------------
    def checkpoint_state(self) -> dict[str, Any]:
        return {
            "model": self.policy.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "lr_scheduler": self.lr_scheduler.state_dict(),
            "rng": {"train": self.generator.get_state(), "torch": torch.get_rng_state()},
            "step": self.step,
            "best_val_loss": self.best_val_loss,
            "normalizer": {
                "observation": self.ema.model.condition_encoder.state_dict(),
                "action": self.ema.model.action_normalizer.state_dict(),
            },
            "policy_config": self.policy_config.to_dict(),
            "trainer_config": self.config.to_dict(),
            "manifest": self.dataset.manifest,
            "row": self.dataset.row,
            "warm_start": self.warm_start_from,
        }

    def warm_start(self, path) -> None:
        """Fine-tune instead of training from scratch: start from the EMA weights of a checkpoint of the same
        row and policy config, its fitted normalizers included (the weights were trained on their scale).
        The optimizer, the lr schedule, the EMA warm-up and the step count start afresh."""
        state = read_checkpoint(path)
        check_checkpoint_matches(state, path, row=self.dataset.row, policy_config=self.policy_config)
        self.policy.load_state_dict(state["ema"]["model"])
        self.ema.model.load_state_dict(state["ema"]["model"])
        self.warm_start_from = str(path)

    def resume(self, path) -> None:
        """Continue from a checkpoint of the same row, dataset, policy config and trainer config.

        A `steps` below the checkpoint's step is refused (UserError) before anything changes: the
        run is already past it, and its checkpoint and config stay as they were."""
        state = read_checkpoint(path)
        if int(state["step"]) > self.config.steps:
            raise UserError(
                f"{path} is at step {int(state['step'])}, past --steps {self.config.steps}: resume with "
                f"--steps >= {int(state['step'])} or train into another --out (nothing was changed)"
            )
        check_checkpoint_matches(
            state,
            path,
            row=self.dataset.row,
            policy_config=self.policy_config,
            trainer_config=self.config.to_dict(),
            trainer_ignore=TrainerConfig.RESUMABLE,
            manifest=self.dataset.manifest,
        )
        self.policy.load_state_dict(state["model"])
        self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.lr_scheduler.load_state_dict(state["lr_scheduler"])
        self.generator.set_state(state["rng"]["train"])
        torch.set_rng_state(state["rng"]["torch"])
        self.step = int(state["step"])
        self.best_val_loss = float(state["best_val_loss"])
        self.warm_start_from = state.get("warm_start")

    # ---- one step, validation ----------------------------------------------------------------
    def zero_grad(self) -> None:
        """Clear the gradients: the flat buffer in place (fast), else drop them."""
        if self.flat_grads is None:
            self.optimizer.zero_grad(set_to_none=True)
        else:
            self.flat_grads.zero_()

    def clip_gradients(self) -> None:
        """clip_grad_norm_ at `grad_clip`; over the one flat gradient buffer (fast) with its formula."""
        if self.flat_grads is None:
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.config.grad_clip, foreach=False)
        else:
            clip_flat_gradients_(self.flat_grads, self.config.grad_clip)

    def train_step(self) -> float:
        self.policy.train()
        pick = torch.randint(self.train_idx.numel(), (self.config.batch_size,), generator=self.generator, device="cpu")
        batch = self.dataset[self.train_idx[pick]]
        loss = self.policy.loss(batch, self.generator)
        self.zero_grad()
        loss.backward()
        self.clip_gradients()
        self.optimizer.step()
        self.lr_scheduler.step()
        self.ema.update(self.policy)
        self.step += 1
        return float(loss.detach())

    @torch.no_grad()
    def validation_loss(self) -> float:
        """Mean diffusion loss of the EMA policy over the validation samples, with fixed noise."""
        generator = torch.Generator().manual_seed(self.config.seed + 1)
        total, count = 0.0, 0
        for chunk in self.val_idx.split(self.config.batch_size):
            total += float(self.ema.model.loss(self.dataset[chunk], generator)) * chunk.numel()
            count += chunk.numel()
        return total / count

    def _log(self, metrics: dict[str, float]) -> None:
        if self.logger is not None:
            for name, value in metrics.items():
                self.logger.log_scalar(name, value, step=self.step)

    # ---- the loop ------------------------------------------------------------------------------
    def end_step(self, stop_at: int | None = None) -> int:
        """The step `fit` stops after; a `stop_at` before the current step is a UserError."""
        if stop_at is not None and stop_at < self.step:
            raise UserError(f"--stop-at {stop_at} is before the run's step {self.step}: nothing to train")
        return self.config.steps if stop_at is None else min(stop_at, self.config.steps)

    def fit(self, stop_at: int | None = None, progress: bool = True) -> dict[str, Any]:
        """Train up to `config.steps` (or stop after step `stop_at`, keeping the schedule of
        `config.steps`, as a preempted job would), then save latest.pt. The summary's best_val_loss
        and best are None when no validation has run yet (no best.pt)."""
        end = self.end_step(stop_at)
        bar = tqdm(total=self.config.steps, initial=self.step, disable=not progress, desc=f"train {self.dataset.row}")
        window_loss, window_steps, t0 = 0.0, 0, time.perf_counter()
        last_loss = math.nan
        while self.step < end:
            last_loss = self.train_step()
            window_loss, window_steps = window_loss + last_loss, window_steps + 1
            bar.update(1)
            if self.step % self.config.log_every == 0 or self.step == end:
                elapsed = time.perf_counter() - t0
                self._log(
                    {
                        "loss": window_loss / window_steps,
                        "lr": self.lr_scheduler.get_last_lr()[0],
                        "steps_per_s": window_steps / elapsed,
                    }
                )
                bar.set_postfix(loss=f"{window_loss / window_steps:.4f}")
                window_loss, window_steps, t0 = 0.0, 0, time.perf_counter()
            if self.step % self.config.val_every == 0 or self.step == self.config.steps:
                val = self.validation_loss()
                self._log({"val_loss": val})
                if val < self.best_val_loss:
                    self.best_val_loss = val
                    save_checkpoint(self.out_dir / "best.pt", self.checkpoint_state())
            if self.step % self.config.checkpoint_every == 0:
                save_checkpoint(self.out_dir / "latest.pt", self.checkpoint_state())
        bar.close()
        save_checkpoint(self.out_dir / "latest.pt", self.checkpoint_state())
        validated = math.isfinite(self.best_val_loss)
        return {
            "step": self.step,
            "loss": last_loss if math.isfinite(last_loss) else None,
            "best_val_loss": self.best_val_loss if validated else None,
            "latest": str(self.out_dir / "latest.pt"),
            "best": str(self.out_dir / "best.pt") if validated else None,
        }
