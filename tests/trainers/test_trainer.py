"""Trainer: split by episode, lr and EMA schedules, checkpoints, exact resume, mismatch errors, `beacon train`."""

import copy
import math

import pytest
import torch

from beacon_rl import cli
from beacon_rl.cli import train as train_cli
from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.experiments.training import train_row
from beacon_rl.fast.flat_parameters import flat_view, flatten_parameters
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint
from beacon_rl.trainers.diffusion_trainer import (
    DiffusionTrainer,
    TrainerConfig,
    split_by_episode,
    warmup_cosine,
)
from beacon_rl.trainers.ema import EMA
from beacon_rl.trainers.loggers import wandb_offline

TINY = dict(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16)


def _setup(tmp_path, name="run", steps=8, row="synthetic", **policy):
    ds = synthetic_row_dataset(episodes=6, steps_per_episode=10, row=row)
    pcfg = DiffusionPolicyConfig(obs_dim=6, action_dim=3, sampler="ddim", num_inference_steps=4, **{**TINY, **policy})
    tcfg = TrainerConfig(
        steps=steps, batch_size=16, warmup_steps=2, val_every=3, checkpoint_every=100, log_every=2, val_fraction=0.34
    )
    return ds, pcfg, tcfg, tmp_path / name


def test_split_is_by_whole_episodes_and_seeded():
    episode_index = torch.arange(10).repeat_interleave(5)
    train, val = split_by_episode(episode_index, 0.2, seed=3)
    assert set(episode_index[train].tolist()).isdisjoint(episode_index[val].tolist())
    assert len(set(episode_index[val].tolist())) == 2 and train.numel() + val.numel() == 50
    assert torch.equal(val, split_by_episode(episode_index, 0.2, seed=3)[1])
    with pytest.raises(ValueError, match="at least 2 episodes"):
        split_by_episode(torch.zeros(5, dtype=torch.long), 0.2, seed=0)


def test_warmup_cosine_hand_values():
    assert warmup_cosine(0, 4, 12) == 0.25 and warmup_cosine(3, 4, 12) == 1.0
    assert warmup_cosine(4, 4, 12) == 1.0
    assert math.isclose(warmup_cosine(8, 4, 12), 0.5)  # halfway through the cosine
    assert math.isclose(warmup_cosine(12, 4, 12), 0.0, abs_tol=1e-12)


def test_ema_decay_hand_values_and_update():
    model = torch.nn.Linear(1, 1, bias=False)
    ema = EMA(model, power=0.75)
    assert ema.decay(0) == 0.0
    assert math.isclose(ema.decay(1), 1 - 2**-0.75)
    with torch.no_grad():
        model.weight.fill_(2.0)
    ema.update(model)  # d = 0: copy
    assert ema.model.weight.item() == 2.0
    with torch.no_grad():
        model.weight.fill_(0.0)
    ema.update(model)  # d = 1 - 2^-0.75 = 0.4054
    assert math.isclose(ema.model.weight.item(), 2.0 * (1 - 2**-0.75), rel_tol=1e-6)


def test_flat_ema_update_is_bit_identical_to_the_loop():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    loop, flat = EMA(model), EMA(model, flat=True)
    flat_model = copy.deepcopy(model)
    values = flatten_parameters(flat_model)[0]
    assert flat._pairs(flat_model) == [(flat.values, flat._model_values)]  # one pair: the two flat buffers
    assert flat._model_values.data_ptr() == values.data_ptr()
    for _ in range(3):
        with torch.no_grad():
            for p, q in zip(model.parameters(), flat_model.parameters()):
                p.add_(torch.randn_like(p))
                q.copy_(p)
        loop.update(model)
        flat.update(flat_model)
    for x, y in zip(loop.model.parameters(), flat.model.parameters()):
        assert torch.equal(x, y)


def test_flatten_parameters_keeps_values_and_backward_accumulates_into_the_flat_gradients():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    before = {name: p.detach().clone() for name, p in model.named_parameters()}
    x = torch.randn(5, 3)
    model(x).square().sum().backward()
    expected = [p.grad.clone() for p in model.parameters()]
    for p in model.parameters():
        p.grad = None
    values, grads = flatten_parameters(model)
    assert values.numel() == grads.numel() == 4 * 3 + 4 + 2 * 4 + 2
    for name, p in model.named_parameters():
        assert torch.equal(p, before[name])
    assert flat_view(list(model.parameters())).data_ptr() == values.data_ptr()
    assert flat_view([model[1].weight, model[0].weight]) is None  # not consecutive
    model(x).square().sum().backward()
    torch.testing.assert_close(grads, torch.cat([g.reshape(-1) for g in expected]))
    assert all(p.grad.data_ptr() == g.data_ptr() for p, g in zip(model.parameters(), grads.split([12, 4, 8, 2])))


def test_fast_trainer_steps_like_the_reference_trainer(tmp_path):
    ds, pcfg, tcfg, _ = _setup(tmp_path)
    fast = DiffusionTrainer(ds, pcfg, tcfg, tmp_path / "fast")
    reference = DiffusionTrainer(ds, pcfg, tcfg, tmp_path / "reference", fast=False)
    assert fast.policy.fast and not reference.policy.fast
    for _ in range(5):
        assert math.isclose(fast.train_step(), reference.train_step(), rel_tol=1e-4)
    # backward kept accumulating into the flat gradient buffer that clipping reads
    assert flat_view([p.grad for p in fast.policy.parameters()]).data_ptr() == fast.flat_grads.data_ptr()
    for (name, x), y in zip(fast.ema.model.named_parameters(), reference.ema.model.parameters()):
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-4, msg=name)


def test_wandb_stays_offline_unless_configured():
    assert wandb_offline({}) is True
    assert wandb_offline({"WANDB_API_KEY": "k"}) is False
    assert wandb_offline({"WANDB_API_KEY": "k", "WANDB_MODE": "offline"}) is True
    assert wandb_offline({"WANDB_MODE": "online"}) is False


def test_checkpoint_holds_everything_and_load_policy_reproduces_actions(tmp_path):
    ds, pcfg, tcfg, out = _setup(tmp_path)
    trainer = DiffusionTrainer(ds, pcfg, tcfg, out)
    summary = trainer.fit(progress=False)
    assert summary["step"] == 8 and (out / "best.pt").exists()
    state = read_checkpoint(out / "latest.pt")
    for key in (
        "model",
        "ema",
        "optimizer",
        "lr_scheduler",
        "rng",
        "step",
        "normalizer",
        "policy_config",
        "trainer_config",
        "manifest",
        "row",
    ):
        assert key in state, key
    assert state["step"] == 8 and state["row"] == "synthetic" and state["manifest"] == ds.manifest
    policy = load_policy(out / "latest.pt", row="synthetic")
    obs = ds[torch.arange(5)].select("observation")
    loaded = policy.set_seed(3)(obs.clone())["action_chunk"]
    original = trainer.ema.model.set_seed(3)(obs.clone())["action_chunk"]
    assert torch.equal(loaded, original)
    # the EMA weights, not the raw ones, are what load_policy returns
    assert not torch.equal(policy.noise_net.final[1].weight, trainer.policy.noise_net.final[1].weight)


def test_resume_is_bit_exact(tmp_path):
    ds, pcfg, tcfg, _ = _setup(tmp_path)
    straight = DiffusionTrainer(ds, pcfg, tcfg, tmp_path / "straight")
    straight.fit(progress=False)
    first = DiffusionTrainer(ds, pcfg, tcfg, tmp_path / "cut")
    first.fit(stop_at=5, progress=False)
    assert first.step == 5
    resumed = DiffusionTrainer(ds, pcfg, tcfg, tmp_path / "cut")
    resumed.resume(tmp_path / "cut" / "latest.pt")
    resumed.fit(progress=False)
    for a, b in ((straight.policy, resumed.policy), (straight.ema.model, resumed.ema.model)):
        for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
            assert torch.equal(x, y), name
    assert straight.best_val_loss == resumed.best_val_loss


def test_a_warm_start_begins_at_the_checkpoints_ema_weights_and_trains_afresh(tmp_path):
    ds, pcfg, tcfg, out = _setup(tmp_path, steps=4)
    DiffusionTrainer(ds, pcfg, tcfg, out).fit(progress=False)
    ema = read_checkpoint(out / "latest.pt")["ema"]["model"]
    other = synthetic_row_dataset(episodes=6, steps_per_episode=10, seed=1)  # new data: its own normalizer fit
    tuned = DiffusionTrainer(other, pcfg, tcfg, tmp_path / "tuned")
    tuned.warm_start(out / "latest.pt")
    for model in (tuned.policy, tuned.ema.model):  # the normalizers included: the weights were trained on them
        assert all(torch.equal(model.state_dict()[k], v) for k, v in ema.items())
    assert (tuned.step, tuned.ema.updates, tuned.lr_scheduler.last_epoch) == (0, 0, 0)
    tuned.fit(progress=False)
    assert read_checkpoint(tmp_path / "tuned" / "latest.pt")["warm_start"] == str(out / "latest.pt")
    _, wide_cfg, _, _ = _setup(tmp_path, down_dims=(16, 48))
    with pytest.raises(ValueError, match=r"policy config: down_dims: \(16, 32\) -> \(16, 48\)"):
        DiffusionTrainer(ds, wide_cfg, tcfg, tmp_path / "wide").warm_start(out / "latest.pt")


def test_mismatched_row_or_config_is_a_clear_error(tmp_path):
    ds, pcfg, tcfg, out = _setup(tmp_path, steps=2)
    DiffusionTrainer(ds, pcfg, tcfg, out).fit(progress=False)
    with pytest.raises(ValueError, match="row 'synthetic', not 'beacon'"):
        load_policy(out / "latest.pt", row="beacon")
    other_ds, other_cfg, _, _ = _setup(tmp_path, row="beacon")
    with pytest.raises(ValueError, match="row 'synthetic'"):
        DiffusionTrainer(other_ds, other_cfg, tcfg, out).resume(out / "latest.pt")
    _, wide_cfg, _, _ = _setup(tmp_path, down_dims=(16, 48))
    with pytest.raises(ValueError, match=r"policy config: down_dims: \(16, 32\) -> \(16, 48\)"):
        DiffusionTrainer(ds, wide_cfg, tcfg, out).resume(out / "latest.pt")
    other_lr = TrainerConfig(**{**tcfg.to_dict(), "lr": tcfg.lr / 2})
    with pytest.raises(ValueError, match="trainer config: lr"):
        DiffusionTrainer(ds, pcfg, other_lr, out).resume(out / "latest.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_policy(tmp_path / "junk.pt")


def test_beacon_train_cli_writes_checkpoints_logs_and_resumes(tmp_path, synthetic_row):
    out = tmp_path / "run"
    argv = [
        "train",
        "--data",
        str(tmp_path),
        "--row",
        "synthetic",
        "--out",
        str(out),
        "--steps",
        "4",
        "--batch-size",
        "8",
        "--val-every",
        "2",
        "--down-dims",
        "16",
        "32",
        "--no-progress",
    ]
    assert cli.main(argv + ["--stop-at", "2"]) == 0
    assert (out / "latest.pt").exists() and (out / "best.pt").exists() and (out / "config.json").exists()
    assert cli.main(argv) == 2  # a run is there: --resume or another --out
    assert cli.main(argv + ["--resume"]) == 0
    assert read_checkpoint(out / "latest.pt")["step"] == 4
    loss_csv = out / "synthetic_seed0" / "scalars" / "loss.csv"
    assert [line.split(",")[0] for line in loss_csv.read_text().splitlines()] == ["2", "4"]
    assert (out / "synthetic_seed0" / "scalars" / "val_loss.csv").exists()


def test_beacon_train_is_train_row_plus_its_run_folder(tmp_path, synthetic_row, monkeypatch):
    """One training path: the command hands its row, data, overrides and --stop-at to train_row."""
    calls = []

    def spy(*args, **kwargs):
        calls.append((args[0].name, kwargs["stop_at"]))
        return train_row(*args, **kwargs)

    monkeypatch.setattr(train_cli, "train_row", spy)
    out = tmp_path / "run"
    argv = ["train", "--data", str(tmp_path), "--row", "synthetic", "--out", str(out), "--steps", "2"]
    argv += ["--batch-size", "8", "--down-dims", "16", "32", "--logger", "none", "--no-progress"]
    assert cli.main(argv + ["--stop-at", "1"]) == 0 and calls == [("synthetic", 1)]
    assert read_checkpoint(out / "latest.pt")["step"] == 1 and (out / "train_summary.json").exists()
    fresh = [a if a != str(out) else str(tmp_path / "fresh") for a in argv]
    assert cli.main(fresh + ["--resume"]) == 2 and not (tmp_path / "fresh").exists()  # no run to resume
    assert calls == [("synthetic", 1)]
