"""Devices: --device / device= resolve in one place, and the code is device-clean on a CPU-only machine.

Device-clean: the stacks, the demonstrators, the policy and the trainer are built on an explicit "cpu" and
then run with torch's default device set to "meta". A tensor created on the hot path without the device it
should have then lands on meta, and the first op mixing it with the CPU ones fails ("Tensor on device meta
is not on the expected device cpu"), as it would on a GPU run. Construction stays outside the meta block:
TorchRL moves a stack's transforms (nn.Modules) to the env's device when it is built. These checks caught
the stalk env's action bounds, the fused filter's CPU outputs, the filter's segment index, the stalk probe's
actions and the trainer's batch indices, each made on the default device.

The GPU tests skip where torch sees no CUDA GPU.
"""

import tempfile

import pytest
import torch

import beacon_rl
from beacon_rl.cli import build_parser
from beacon_rl.data.row_dataset import load_row_dataset
from beacon_rl.data.synthetic import synthetic_row_dataset
from beacon_rl.devices import resolve_device
from beacon_rl.experiments.dagger import DaggerConfig, run_dagger
from beacon_rl.experiments.evaluate import episode_seeds, eval_env_factory
from beacon_rl.experiments.reproduce import PRESETS, preset_rows, reproduce
from beacon_rl.experiments.training import build_configs
from beacon_rl.experts.action_noise import ActionNoise
from beacon_rl.files import UserError
from beacon_rl.modules.diffusion_policy import DiffusionPolicyConfig
from beacon_rl.tasks import (
    env_config,
    get_row,
    get_task,
    make_demonstrator,
    make_recording_env,
    make_scripted_policy,
    task_names,
)
from beacon_rl.tasks.eval_stack import eval_policy
from beacon_rl.tasks.stalk import BELIEF_FILTERS
from beacon_rl.trainers.checkpoint import load_policy, save_checkpoint
from beacon_rl.trainers.diffusion_trainer import DiffusionTrainer, TrainerConfig

CPU, CUDA = torch.device("cpu"), torch.device("cuda")
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="torch sees no CUDA GPU on this machine")
COMMANDS = {
    "collect": ["--domain", "door", "--demonstrator", "belief", "--episodes", "1", "--out", "x"],
    "train": ["--data", "x", "--row", "PTHB", "--out", "y"],
    "dagger": ["--data", "x", "--row", "PTHB", "--out", "y"],
    "eval": ["--checkpoint", "x", "--out", "y"],
    "reproduce": ["--domain", "door", "--out", "x"],
    "demo": [],
}


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_auto_is_cuda_only_where_torch_sees_a_gpu(no_cuda, monkeypatch):
    assert resolve_device("auto") == resolve_device(None) == CPU == resolve_device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == CUDA


def test_cuda_without_a_gpu_is_a_user_error(no_cuda):
    for name in ("cuda", "cuda:1", torch.device("cuda")):
        with pytest.raises(UserError, match="no CUDA GPU"):
            resolve_device(name)
    with pytest.raises(UserError, match="unknown device 'gpu'"):
        resolve_device("gpu")


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_takes_device(command, no_cuda, capsys):
    args = build_parser().parse_args([command, *COMMANDS[command]])
    assert args.device == CPU  # auto, here
    assert build_parser().parse_args([command, *COMMANDS[command], "--device", "cpu"]).device == CPU
    for bad, cause in (("cuda", "torch sees no CUDA GPU"), ("tpu", "invalid choice 'tpu'")):
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args([command, *COMMANDS[command], "--device", bad])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and err.count("\n") == 1 and cause in err, err


def _run(env, policy, steps: int) -> None:
    """`steps` steps (auto-resetting) with torch's default device on meta (see the module docstring)."""
    with torch.device("meta"), torch.no_grad():
        td = env.reset()
        for _ in range(steps):
            _, td = env.step_and_maybe_reset(policy(td))


# the door probe runs in `demo --probe` only, on the CPU
DEVICE_FOLLOWING_POLICIES = [
    (make, domain, name)
    for domain in task_names()
    for make, names in (
        (make_demonstrator, get_task(domain).demonstrators),
        (make_scripted_policy, get_task(domain).scripted_policies),
    )
    for name in names
    if (domain, name) != ("door", "probe")
]


@pytest.mark.parametrize("make, domain, name", DEVICE_FOLLOWING_POLICIES)
def test_recording_stacks_and_scripted_policies_are_device_clean(make, domain, name):
    """Every demonstrator and scripted policy (the blind probes included), on its domain's recording stack
    (the widest initial-estimate spread where the task takes a k)."""
    task = get_task(domain)
    config = task.env_config(None if task.parse_k is None else task.k("0:1"))
    env = make_recording_env(domain, 3, config, 0, 0, 16, device=CPU)
    policy = make(domain, name, config, 0).to(env.device)
    if hasattr(policy, "make_tensordict_primer"):
        env.append_transform(policy.make_tensordict_primer())
    bounds = env.action_spec.space
    _run(env, ActionNoise(policy, 0.1, bounds.low, bounds.high, 0), 25)


@pytest.mark.parametrize("belief_filter", sorted(BELIEF_FILTERS))
def test_every_stalk_belief_filter_is_device_clean(belief_filter):
    """Each filter setting (eq. 1 as written or the surface likelihood, repeated readings skipped or not)."""
    config = env_config("stalk", 1.0)
    env = make_recording_env("stalk", 3, config, 0, 0, 16, belief_filter, device=CPU)
    probe = make_scripted_policy("stalk", "probe", config).to(env.device)
    env.append_transform(probe.make_tensordict_primer())
    _run(env, probe, 25)


@pytest.mark.parametrize("name", ["beacon_stalk", "PTHB_door"])
def test_eval_stacks_and_policies_are_device_clean(name):
    pretrained = beacon_rl.load_pretrained(name, device="cpu", sampler="ddim", num_inference_steps=2)
    env = beacon_rl.make_env(pretrained, num_envs=2, seed=0, particles=16)
    _run(env, eval_policy(pretrained.policy, pretrained.row), 6)


@pytest.mark.parametrize("fast", [True, False])
def test_training_steps_are_device_clean(fast, tmp_path):
    config = DiffusionPolicyConfig(obs_dim=6, action_dim=3, down_dims=(8, 16))
    trainer = DiffusionTrainer(
        synthetic_row_dataset(episodes=4, steps_per_episode=8), config, TrainerConfig(steps=2, batch_size=8), tmp_path,
        fast=fast, device="cpu",
    )  # fmt: skip
    with torch.device("meta"):
        trainer.train_step()
        trainer.validation_loss()


def test_the_particle_set_row_trains_and_evaluates_device_clean(stalk_dataset, tmp_path):
    """The particle-set row gathers its clouds' windows from the dataset's steps, and its eval stack keeps
    windows of the clouds for the encoder."""
    row = get_row("belief_transformer")
    dataset = load_row_dataset(stalk_dataset[0], row)
    small = {"down_dims": (8, 16), "sampler": "ddim", "num_inference_steps": 2}
    policy_config, _ = build_configs(row, dataset, small)
    trainer = DiffusionTrainer(dataset, policy_config, TrainerConfig(steps=2, batch_size=4), tmp_path, device=CPU)
    with torch.device("meta"):
        trainer.train_step()
    policy = trainer.ema.model.eval()
    env = eval_env_factory(row, policy, env_config("stalk"), particles=16)(*episode_seeds(0, 0, 2))
    _run(env, eval_policy(policy, row), 6)


# ---- on a GPU ---------------------------------------------------------------------------------------------


@needs_cuda
def test_the_filters_torch_path_on_cuda_is_the_cpus():
    """The same seeds on the CPU (torch path, no fused kernels) and on cuda: the same draws (CPU generators),
    the beliefs equal to float tolerance."""
    config = env_config("stalk", 1.0)
    runs = {}
    for device in ("cpu", "cuda"):
        env = make_recording_env("stalk", 8, config, 0, 0, 200, device=torch.device(device))
        env.transform[2].filter.fused = False  # the ParticleBelief after InitTracker and StepCounter
        policy = make_demonstrator("stalk", "privileged", config, 0).to(env.device)
        runs[device] = env.rollout(30, policy, break_when_any_done=False).cpu()
    for key in (("particles", "weights"), ("belief",)):
        torch.testing.assert_close(runs["cuda"].get(key), runs["cpu"].get(key), atol=1e-4, rtol=1e-3)


@needs_cuda
def test_a_short_eval_runs_on_cuda():
    pretrained = beacon_rl.load_pretrained("PTHB_door", device="cuda")
    assert next(pretrained.policy.parameters()).is_cuda
    result = beacon_rl.rollout(pretrained, beacon_rl.make_env(pretrained, num_envs=4, seed=0, max_steps=40))
    assert result.metrics["episodes"] == 4 and result.episodes[0].device == CPU


@needs_cuda
@pytest.mark.parametrize("domain", task_names())
def test_the_tiny_reproduction_runs_on_cuda(domain, tmp_path):
    """Every stage on cuda: collection, training, evaluation, the demonstrators' success, the billiard search."""
    results = reproduce(domain, tmp_path, PRESETS["tiny"], preset_name="tiny", progress=False, device=CUDA)
    assert list(results["rows"]) == list(preset_rows(domain, PRESETS["tiny"]))


@needs_cuda
def test_a_checkpoint_trained_on_the_cpu_loads_on_cuda():
    config = DiffusionPolicyConfig(obs_dim=6, action_dim=3, down_dims=(8, 16), sampler="ddim", num_inference_steps=2)
    with tempfile.TemporaryDirectory() as out:
        trainer = DiffusionTrainer(
            synthetic_row_dataset(episodes=4, steps_per_episode=8), config, TrainerConfig(steps=2, batch_size=8), out
        )
        trainer.fit(progress=False)
        path = save_checkpoint(f"{out}/latest.pt", trainer.checkpoint_state())
        on_cpu, on_cuda = load_policy(path), load_policy(path, device="cuda")
        dataset = synthetic_row_dataset(episodes=4, steps_per_episode=8)  # moved to cuda by the resumed trainer
        resumed = DiffusionTrainer(dataset, config, TrainerConfig(steps=3, batch_size=8), out, device="cuda")
        resumed.resume(path)
        resumed.train_step()
    sample = trainer.dataset[torch.arange(4)]
    torch.testing.assert_close(
        on_cuda.sample_chunk(sample.to("cuda"), torch.Generator().manual_seed(0)).cpu(),
        on_cpu.sample_chunk(sample, torch.Generator().manual_seed(0)),
        atol=1e-4,
        rtol=1e-4,
    )


@needs_cuda
def test_a_tiny_dagger_runs_on_cuda(door_dataset, tmp_path):
    """Round 0's training, the labelled rollouts (policy, eval stack and demonstrator) and the fine-tune on cuda."""
    training = {"steps": 2, "batch_size": 8, "down_dims": (8, 16), "sampler": "ddim", "num_inference_steps": 2}
    config = DaggerConfig(rounds=1, episodes_per_round=2, envs=2, steps_per_round=2, max_steps=30)
    log = run_dagger(
        get_row("PTHB"), door_dataset[0], tmp_path / "run", config, training=training, progress=False, device=CUDA
    )
    assert [r["round"] for r in log["rounds"]] == [1] and log["rounds"][0]["labels"] > 0
