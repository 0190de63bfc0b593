"""A third task in one module: a 1-D search for a hidden target, registered from the test.

The env (a batched TorchRL EnvBase) hides a target in one of CELLS cells and gives a noisy reading of
whether the searcher stands on it; a histogram belief takes the readings in; a scripted demonstrator walks
to the likeliest cell and declares once the belief is sure. Registered as a Task, it goes through
`beacon collect`, `beacon train` and `beacon eval` like the paper's tasks, and a second belief (the
histogram's mean and spread) reaches every command as one RowSpec.
"""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, Transform, TransformedEnv
from torchrl.envs.utils import check_env_specs

from beacon_rl import cli
from beacon_rl.data.dataset_store import load_dataset
from beacon_rl.files import UserError
from beacon_rl.seeding import counter_uniform, env_keys, fold_in
from beacon_rl.tasks import (
    ROWS,
    DemoSet,
    RowSpec,
    Task,
    get_row,
    get_task,
    make_recording_env,
    record_keys,
    register_row,
    register_task,
    task_names,
    unregister_row,
    unregister_task,
)
from beacon_rl.tasks.stats import episode_outcomes, rate_with_interval
from beacon_rl.tasks.task import ENTROPY

CELLS, NAME = 6, "search1d"


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    cells: int = CELLS
    epsilon: float = 0.1  # the probability that a reading is wrong
    max_steps: int = 24


class SearchEnv(EnvBase):
    """B searchers on a line of cells; action (move in [-1, 1], declare > 0.5 ends the episode); "near" [1]
    says whether the searcher stands on the target, wrong with probability epsilon. Env b's episodes come
    from a counter-based stream of its own seed (as LatchedDoorEnv's)."""

    batch_locked = True

    def __init__(self, config: SearchConfig, num_envs: int = 1, seed=None, device=None):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config, B, one = config, self.batch_size, (num_envs, 1)
        last = float(config.cells - 1)
        self.action_spec = Bounded(
            torch.tensor([-1.0, 0.0]).expand(num_envs, 2), torch.ones(num_envs, 2), (num_envs, 2)
        )
        self.observation_spec = Composite(
            position=Bounded(0.0, last, shape=one),
            near=Binary(n=1, shape=one, dtype=torch.bool),
            truth=Composite(target=Bounded(0.0, last, shape=one), shape=B),
            metrics=Composite(success=Binary(n=1, shape=one, dtype=torch.bool), shape=B),
            shape=B,
        )
        self.reward_spec = Unbounded(shape=one)
        flag = lambda: Categorical(2, shape=one, dtype=torch.bool)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=B)
        self.position, self.target = torch.zeros(num_envs), torch.zeros(num_envs)
        self.steps, self.success = torch.zeros(num_envs, dtype=torch.int64), torch.zeros(num_envs, dtype=torch.bool)
        self._set_seed(seed)

    def _set_seed(self, seed):
        self._keys = env_keys(seed, self.batch_size[0])
        self._episodes, self._episode_key = torch.zeros_like(self._keys), torch.zeros_like(self._keys)

    def _observation(self) -> TensorDict:
        wrong = counter_uniform(self._episode_key, self.steps + 1, 1)[:, 0] < self.config.epsilon
        near = ((self.position - self.target).abs() < 0.5) ^ wrong
        observation = {"position": self.position[:, None].clone(), "near": near[:, None]}
        observation.update(truth={"target": self.target[:, None].clone()}, metrics={"success": self.success[:, None]})
        return TensorDict(observation, batch_size=self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = torch.ones(self.batch_size[0], dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1)
        self._episode_key = torch.where(mask, fold_in(self._keys, self._episodes), self._episode_key)
        self._episodes = self._episodes + mask.long()
        cell = (counter_uniform(self._episode_key, 0, 2) * self.config.cells).floor()
        self.target = torch.where(mask, cell[:, 0], self.target)
        self.position = torch.where(mask, cell[:, 1], self.position)
        self.steps = torch.where(mask, 0, self.steps)
        self.success = self.success & ~mask
        done = torch.zeros(self.batch_size[0], 1, dtype=torch.bool)
        return self._observation().update({"done": done, "terminated": done.clone(), "truncated": done.clone()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").clamp(self.action_spec.space.low, self.action_spec.space.high)
        declare = action[:, 1] > 0.5
        moved = (self.position + action[:, 0]).clamp(0.0, self.config.cells - 1.0)
        self.position = torch.where(declare, self.position, moved)
        self.steps = self.steps + 1
        self.success = declare & ((self.position - self.target).abs() < 0.5)
        terminated = declare[:, None]
        truncated = (self.steps >= self.config.max_steps)[:, None] & ~terminated
        outcome = {"reward": self.success[:, None].float(), "done": terminated | truncated}
        return self._observation().update({**outcome, "terminated": terminated, "truncated": truncated})


class TargetHistogram(Transform):
    """The belief over the target's cell, "belief" [CELLS], and its entropy: Bayes' rule on each reading,
    P(near | cell c) = 1 - epsilon where the searcher stands on c, epsilon elsewhere; uniform at reset."""

    def __init__(self, cells: int, epsilon: float):
        super().__init__(in_keys=["position", "near"], out_keys=["belief", ENTROPY])
        self.cells, self.epsilon = cells, epsilon

    def _posterior(self, prior: torch.Tensor, td: TensorDictBase) -> torch.Tensor:
        on = (td.get("position") - torch.arange(self.cells)).abs() < 0.5  # [B, cells]
        posterior = prior * torch.where(on == td.get("near"), 1.0 - self.epsilon, self.epsilon)
        return posterior / posterior.sum(-1, keepdim=True)

    def _write(self, td: TensorDictBase, belief: torch.Tensor) -> TensorDictBase:
        entropy = -torch.special.xlogy(belief, belief).sum(-1, keepdim=True)
        return td.set("belief", belief).set(ENTROPY, entropy)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        uniform = torch.full((*tensordict_reset.batch_size, self.cells), 1.0 / self.cells)
        belief = self._posterior(uniform, tensordict_reset)
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        if reset is not None and "belief" in tensordict.keys():
            belief = torch.where(reset, belief, tensordict.get("belief"))
        return self._write(tensordict_reset, belief)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict, self._posterior(tensordict.get("belief"), next_tensordict))

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        observation_spec["belief"] = Bounded(0.0, 1.0, shape=(*batch, self.cells))
        observation_spec[ENTROPY] = Unbounded(shape=(*batch, 1))
        return observation_spec


class BeliefMoments(Transform):
    """A second belief, brought by its row: the histogram's mean cell and standard deviation, "moments" [2]."""

    def __init__(self):
        super().__init__(in_keys=["belief"], out_keys=["moments"])

    def _call(self, td: TensorDictBase) -> TensorDictBase:
        belief = td.get("belief")
        cells = torch.arange(belief.shape[-1], dtype=belief.dtype)
        mean = (belief * cells).sum(-1, keepdim=True)
        std = (belief * (cells - mean) ** 2).sum(-1, keepdim=True).sqrt()
        return td.set("moments", torch.cat((mean, std), -1))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["moments"] = Unbounded(shape=(*observation_spec.shape, 2))
        return observation_spec


class GoToLikeliest(TensorDictModuleBase):
    """Walks to the likeliest cell and declares there once the belief gives it `confidence`."""

    in_keys, out_keys = ["position", "belief"], ["action"]

    def __init__(self, confidence: float = 0.9):
        super().__init__()
        self.confidence = confidence

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        belief = td.get("belief")
        offset = belief.argmax(-1).float() - td.get("position")[..., 0]
        declare = (offset.abs() < 0.5) & (belief.amax(-1) >= self.confidence)
        move = torch.where(declare, 0.0, offset.clamp(-1.0, 1.0))
        return td.set("action", torch.stack((move, declare.float()), -1))


def recording_stack(num_envs, config, seed, filter_seed=0, device=None):
    """The base env, its InitTracker and the histogram belief (it draws nothing: `filter_seed` unused)."""
    return TransformedEnv(
        SearchEnv(config, num_envs, seed, device), Compose(InitTracker(), TargetHistogram(config.cells, config.epsilon))
    )


def metrics(episodes: list, config=None) -> dict:
    final = episode_outcomes(episodes).get("metrics")
    success, success_ci = rate_with_interval(final.get("success"))
    steps = torch.tensor([ep.shape[0] for ep in episodes], dtype=torch.float64)
    per_episode = final.get("success").reshape(-1).int().tolist()
    rates = {"episodes": len(episodes), "success_rate": success, "success_ci95": success_ci}
    return {**rates, "steps_mean": float(steps.mean()), "success_per_episode": per_episode}


def frames(episode: TensorDictBase, config, size: int) -> list[np.ndarray]:
    """A strip of cells per step: the target green, the searcher blue."""
    width = max(1, size // config.cells)
    out = []
    for t in range(episode.shape[0]):
        strip = np.full((width, width * config.cells, 3), 255, dtype=np.uint8)
        for key, colour in ((("truth", "target"), (40, 160, 60)), ("position", (40, 90, 200))):
            cell = int(round(float(episode.get(key)[t, 0])))
            strip[width // 4 : -width // 4 or None, cell * width : (cell + 1) * width] = colour
        out.append(strip)
    return out


def _task() -> Task:
    return Task(
        name=NAME,
        env_config=lambda k=None: SearchConfig(),
        recording_stack=recording_stack,
        own_rows=(RowSpec("search_histogram", NAME, ("position", "belief"), "search_demos", "histogram belief"),),
        demo_sets={"search_demos": DemoSet(NAME, "likeliest", None)},
        demonstrators={"likeliest": lambda config, seed: GoToLikeliest()},
        metrics=metrics,
        metric_names=("episodes", "success_rate", "success_ci95", "steps_mean", "success_per_episode"),
        extra_keys=(("truth", "target"), ENTROPY),
        frames=frames,
        status_line=lambda episode, t: f"step {t} at cell {float(episode.get('position')[t, 0]):.1f}",
        outcome_line=lambda episode: ("declared", bool(episode.get(("next", "metrics", "success"))[-1])),
        legend="green: target, blue: searcher",
    )


# the second belief: one row, its transforms appended to the task's recording stack wherever it is built
MOMENTS_ROW = RowSpec(
    "search_moments", NAME, ("position", "moments"), "search_demos", "belief mean and std",
    transforms=lambda config: [BeliefMoments()],
)  # fmt: skip


@pytest.fixture
def search_task():
    """The toy task and its moments row, registered for the test only."""
    task = register_task(_task())
    register_row(MOMENTS_ROW)
    yield task
    unregister_task(NAME)  # its rows, the added one included, go with it


def test_the_task_and_its_rows_are_registered_and_checked(search_task):
    assert NAME in task_names() and get_task(NAME) is search_task
    assert [r.name for r in search_task.rows()] == ["search_histogram", "search_moments"]
    assert get_row("search_moments") is MOMENTS_ROW
    assert record_keys(NAME) == ("position", "belief", "moments", ("truth", "target"), ENTROPY)
    with pytest.raises(ValueError, match="already registered"):
        register_task(_task())
    with pytest.raises(ValueError, match="already registered"):
        register_row(MOMENTS_ROW)
    with pytest.raises(ValueError, match="no task 'kitchen'"):
        register_row(dataclasses.replace(MOMENTS_ROW, name="other", domain="kitchen"))
    with pytest.raises(UserError, match="takes none"):
        search_task.k("0.5")
    env = make_recording_env(NAME, 3, SearchConfig(), seed=[1, 2, 3])
    check_env_specs(env)
    td = env.rollout(5, GoToLikeliest(), break_when_any_done=False)
    assert torch.allclose(td.get("belief").sum(-1), torch.ones(3, 5)) and "moments" in td.keys()
    unregister_row("search_moments")
    assert "moments" not in make_recording_env(NAME, 1, SearchConfig(), seed=0).observation_spec.keys()


def test_a_registered_task_is_gone_after_unregistering():
    register_task(_task())
    unregister_task(NAME)
    assert NAME not in task_names() and "search_histogram" not in ROWS
    with pytest.raises(UserError, match="unknown domain 'search1d'"):
        get_task(NAME)


def test_collect_train_eval_through_the_commands(search_task, tmp_path, capsys):
    demos, run, evaluation = tmp_path / "demos", tmp_path / "train", tmp_path / "eval"
    argv = ["collect", "--domain", NAME, "--demonstrator", "likeliest", "--episodes", "6", "--envs", "3"]
    assert cli.main([*argv, "--out", str(demos), "--no-progress"]) == 0
    steps, manifest = load_dataset(demos)
    assert manifest["domain"] == NAME and manifest["episodes"] == 6 and manifest["expert"]["success_rate"] > 0.5
    assert "particles" not in manifest and manifest["k"] is None
    assert steps.get("moments").shape == (manifest["steps"], 2)  # the added row's belief is recorded
    assert cli.main([*argv, "--out", str(tmp_path / "x"), "--particles", "9"]) == 2
    assert "the search1d's belief has none" in capsys.readouterr().err

    tiny = ["--steps", "2", "--batch-size", "8", "--down-dims", "8", "16", "--sampler", "ddim"]
    train = ["train", "--data", str(demos), "--row", "search_moments", "--out", str(run), "--logger", "none"]
    assert cli.main([*train, *tiny, "--num-inference-steps", "2", "--no-progress"]) == 0
    checkpoint = next(p for p in (run / "best.pt", run / "latest.pt") if p.exists())
    episodes = ["--episodes", "4", "--envs", "2", "--videos", "1", "--logger", "none", "--no-progress"]
    assert cli.main(["eval", "--checkpoint", str(checkpoint), "--out", str(evaluation), *episodes]) == 0
    result = json.loads((evaluation / "metrics.json").read_text())
    assert tuple(result) == search_task.metric_names and result["episodes"] == 4
    assert len(result["success_per_episode"]) == 4 and not math.isnan(result["steps_mean"])
    assert (evaluation / "videos" / "search_moments_episode0.gif").is_file()
    assert "search_moments" in capsys.readouterr().out  # format_table
