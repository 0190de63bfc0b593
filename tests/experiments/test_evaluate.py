"""Evaluation: Wilson intervals, every episode counted once, seeded initial states, metrics.json, billiard."""

import dataclasses
import functools
import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from beacon_rl.experiments.evaluate import (
    ENV_STREAM,
    FILTER_STREAM,
    NOISE_STREAM,
    eval_env_factory,
    evaluate_policy,
    run_first_episodes,
)
from beacon_rl.experiments.rollouts import ROLLOUT_THREADS, first_episodes
from beacon_rl.experts.billiard import BilliardSearch
from beacon_rl.seeding import derive_seed
from beacon_rl.tasks import ROWS, env_config, make_recording_env
from beacon_rl.tasks.door import METRIC_NAMES as DOOR_METRICS
from beacon_rl.tasks.stalk import METRIC_NAMES as STALK_METRICS
from beacon_rl.tasks.stalk import metrics as stalk_metrics
from beacon_rl.tasks.stats import (
    episode_outcomes,
    paired_difference,
    rate_with_interval,
    running_mean_std,
    wilson_interval,
)


@pytest.fixture
def two_threads():
    """torch's intra-op threads at 2 for the test (the suite may run with OMP_NUM_THREADS=1), then restored."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def test_wilson_interval_matches_hand_computed_values():
    # 8/10, z = 1.96: centre (0.8 + 0.19208) / 1.38416 = 0.716738, half 1.96 * sqrt(0.025604) / 1.38416 = 0.226582
    lo, hi = wilson_interval(8, 10, z=1.96)
    assert lo == pytest.approx(0.490156, abs=1e-5) and hi == pytest.approx(0.943320, abs=1e-5)
    # 0/10: [0, z^2/n / (1 + z^2/n)] = [0, 0.38416 / 1.38416]
    assert wilson_interval(0, 10, z=1.96) == pytest.approx((0.0, 0.277540), abs=1e-5)
    assert wilson_interval(10, 10, z=1.96) == pytest.approx((0.722460, 1.0), abs=1e-5)
    rate, ci = rate_with_interval(torch.tensor([True, False, True, True]))
    assert rate == 0.75 and ci == pytest.approx(list(wilson_interval(3, 4)))


def test_wilson_interval_rejects_impossible_counts():
    with pytest.raises(ValueError, match="at least one trial"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)


def test_running_mean_averages_only_the_episodes_still_running():
    mean, std, count = running_mean_std([torch.tensor([1.0, 2.0, 3.0]), torch.tensor([3.0])])
    assert mean.tolist() == [2.0, 2.0, 3.0] and std.tolist() == [1.0, 0.0, 0.0] and count.tolist() == [2, 1, 1]


class LengthsEnv(EnvBase):
    """Env i's episodes last lengths[i] steps; it reports stalk-like metrics: success iff i is even,
    dist_cm = i, contacts = t, entropy = -t. Episodes auto-reset, so short envs finish many times."""

    def __init__(self, lengths):
        b = len(lengths)
        super().__init__(batch_size=[b])
        self.lengths, self.t = torch.as_tensor(lengths), torch.zeros(b, dtype=torch.long)
        one = (b, 1)
        flag = lambda: Binary(n=1, shape=one, dtype=torch.bool)  # noqa: E731
        self.observation_spec = Composite(
            contacts=Unbounded(one, dtype=torch.int64),
            belief_info=Composite(entropy=Unbounded(one), shape=(b,)),
            belief=Unbounded((b, 27)),
            gripper=Unbounded((b, 4)),
            truth=Composite(state=Unbounded((b, 6)), shape=(b,)),
            metrics=Composite(
                success=flag(),
                inserted=flag(),
                deployed=flag(),
                dist_cm=Unbounded(one),
                align_deg=Unbounded(one),
                shape=(b,),
            ),
            shape=(b,),
        )
        self.action_spec = Bounded(-1.0, 1.0, (b, 1))
        self.reward_spec = Unbounded(one)

    def _obs(self):
        b = self.t.shape[0]
        even = (torch.arange(b) % 2 == 0)[:, None]
        # a stalk at the origin along y and a gripper at (-1, 0) facing it; env 1 never deploys, env 3 deploys
        # where its belief (the stalk 5 cm up) says it should not: on the truth, a belief that is wrong
        truth = torch.tensor([0.0, 0.0, 2.0, -1.0, 0.0, 1.0]).expand(b, 6).clone()
        belief = torch.zeros(b, 27)
        belief[:, :6] = truth + torch.tensor([0.0, 5.0, 0, 0, 0, 0]) * (torch.arange(b) == 3)[:, None]
        return TensorDict(
            contacts=self.t[:, None].clone(),
            belief_info={"entropy": -self.t[:, None].float()},
            belief=belief,
            gripper=torch.tensor([-1.0, 5.0, 1.0, 0.0]).expand(b, 4).clone(),
            truth={"state": truth},
            metrics={
                "success": even,
                "deployed": (torch.arange(b) != 1)[:, None],
                "inserted": even | True,
                "dist_cm": torch.arange(b).float()[:, None],
                "align_deg": torch.zeros(b, 1),
            },
            batch_size=[b],
        )

    def _reset(self, td):
        mask = (
            torch.ones(self.batch_size, dtype=torch.bool)
            if td is None or "_reset" not in td.keys()
            else td["_reset"].reshape(-1)
        )
        self.t = torch.where(mask, 0, self.t)
        out = self._obs()
        out.set("done", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        out.set("terminated", torch.zeros(*self.batch_size, 1, dtype=torch.bool))
        return out

    def _step(self, td):
        self.t = self.t + 1
        done = (self.t >= self.lengths)[:, None]
        out = self._obs()
        out.update({"reward": torch.zeros(*self.batch_size, 1), "done": done, "terminated": done.clone()})
        return out

    def _set_seed(self, seed):
        return seed


def test_every_episode_counts_once_whatever_its_length():
    lengths = [1, 3, 7, 21]  # env 0 finishes 21 episodes before env 3 finishes one
    envs = []

    def make_env(env_seeds, filter_seeds, noise_seeds):
        envs.append(LengthsEnv(lengths[: len(env_seeds)]))
        return envs[-1]

    def make_policy(seed):
        return lambda td: td.set("action", torch.zeros(*td.batch_size, 1))

    episodes = run_first_episodes(
        make_env,
        make_policy,
        4,
        4,
        seed=0,
        keys=[("belief_info", "entropy")],
        next_keys=("done", "contacts", "metrics", ("belief_info", "entropy"), "belief", "gripper", ("truth", "state")),
        progress=False,
    )
    m = stalk_metrics(episodes)
    assert tuple(m) == STALK_METRICS
    assert m["episodes"] == 4
    assert m["steps_mean"] == pytest.approx(8.0)  # (1 + 3 + 7 + 21) / 4, not the mean of the first 4 to finish
    assert m["contacts_mean"] == pytest.approx(8.0)
    assert m["success_rate"] == 0.5 and m["success_ci95"] == pytest.approx(list(wilson_interval(2, 4)))
    assert m["insertion_rate"] == 1.0
    assert m["dist_cm_mean"] == pytest.approx(1.5)
    assert m["entropy_final_mean"] == pytest.approx(-8.0)
    # h_t = -t averaged over the episodes still running at t (index 0 = reset, all four)
    assert len(m["entropy_per_step"]) == 22
    assert m["entropy_per_step"][0] == 0.0 and m["entropy_per_step"][2] == pytest.approx(-2.0)
    assert m["entropy_per_step"][21] == pytest.approx(-21.0)
    # env 1 never deployed; env 3 deployed on its belief (aimed at (0, 5)) while the stalk was at the origin
    assert (m["never_deployed_rate"], m["belief_wrong_rate"], m["motor_rate"]) == (0.25, 0.25, 0.0)
    assert m["success_per_episode"] == [1, 0, 1, 0]


def test_rollouts_run_on_one_thread_and_give_the_caller_its_own_back(two_threads):
    seen = []

    def make_policy(seed):
        def policy(td):
            seen.append(torch.get_num_threads())
            return td.set("action", torch.zeros(*td.batch_size, 1))

        return policy

    def make_env(env_seeds, filter_seeds, noise_seeds):
        return LengthsEnv([2] * len(env_seeds))

    run_first_episodes(make_env, make_policy, 3, 2, seed=0, next_keys=("done",), progress=False)
    assert seen and set(seen) == {ROLLOUT_THREADS} == {1}
    assert torch.get_num_threads() == 2
    with pytest.raises(ValueError, match="chunk"):
        first_episodes(LengthsEnv([2]), make_policy(0), chunk=0)
    assert torch.get_num_threads() == 2  # restored after an error too


def test_more_episodes_than_envs_run_in_seeded_batches():
    sizes = []

    def make_env(env_seeds, filter_seeds, noise_seeds):
        sizes.append(len(env_seeds))
        return LengthsEnv([2] * len(env_seeds))

    episodes = run_first_episodes(
        make_env,
        lambda s: lambda td: td.set("action", torch.zeros(*td.batch_size, 1)),
        5,
        2,
        seed=0,
        next_keys=("done",),
        progress=False,
    )
    assert len(episodes) == 5 and sizes == [2, 2, 1]
    with pytest.raises(ValueError, match="episodes and envs"):
        run_first_episodes(make_env, None, 0, 2, seed=0)


def _initial(row_name, seed):
    from beacon_rl.tasks.eval_stack import make_row_env

    row, config = ROWS[row_name], env_config("stalk", 1.0)
    obs_dim = make_row_env(row, 1, config, 0, particles=8).observation_spec["observation"].shape[-1]
    config_only = SimpleNamespace(obs_dim=obs_dim, obs_horizon=2, pred_horizon=4, action_dim=4)
    shapes = SimpleNamespace(config=config_only, parameters=lambda: iter([torch.zeros(1)]))  # a CPU policy's shapes
    make_env = eval_env_factory(row, shapes, config, particles=32)
    seeds = [[derive_seed(seed, i, stream) for i in range(3)] for stream in (ENV_STREAM, FILTER_STREAM, NOISE_STREAM)]
    td = make_env(*seeds).reset()
    return td.select("gripper", ("truth", "state"), ("prior", "estimate"), ("particles", "states"))


def test_same_seed_gives_every_row_the_same_initial_states():
    reference = _initial("beacon", 7)
    for row in ("init_estimate", "belief_transformer", "privileged_on_init_estimate"):
        assert (_initial(row, 7) == reference).all(), row
    assert not torch.equal(_initial("beacon", 8)["truth", "state"], reference["truth", "state"])
    # never the initial states of the demonstrations recorded with the same seed
    demo = make_recording_env("stalk", 3, env_config("stalk", 1.0), derive_seed(7, 0, 0), particles=32).reset()
    assert not torch.equal(demo["truth", "state"], reference["truth", "state"])


def test_billiard_reverses_on_contact_and_never_deploys():
    policy = BilliardSearch(deflect_deg=0.0)
    td = TensorDict(
        gripper=torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]),
        contact=torch.tensor([[-1.0], [-1.0]]),
        prior={"estimate": torch.tensor([[10.0, 0, 1, 1, 0, 1]] * 2)},
        is_init=torch.tensor([[True], [True]]),
        batch_size=[2],
    )
    out = policy(td.clone())
    a0 = out["action"]
    # towards the estimate (+x world): env 0 faces +x (local +x), env 1 faces +y (local -y)
    assert torch.allclose(a0, torch.tensor([[1.0, 0, 0, 0], [0, -1.0, 0, 0]]), atol=1e-6)
    assert torch.allclose(out["next", "expert", "heading"], torch.tensor([[1.0, 0], [1.0, 0]]))  # the state for t + 1
    td["is_init"][:] = False
    td["contact"] = torch.tensor([[1.0], [-1.0]])
    td["expert"] = out["next", "expert"]
    a1 = policy(td.clone())["action"]
    assert torch.allclose(a1, torch.tensor([[-1.0, 0, 0, 0], [0, -1.0, 0, 0]]), atol=1e-6)  # env 0 reversed only


def test_billiard_deflects_within_its_angle():
    policy = BilliardSearch(deflect_deg=30.0, seed=1)
    b = 64
    td = TensorDict(
        gripper=torch.tensor([[0.0, 0.0, 1.0, 0.0]]).expand(b, 4).clone(),
        contact=torch.full((b, 1), -1.0),
        prior={"estimate": torch.tensor([[10.0, 0, 1, 1, 0, 1]]).expand(b, 6).clone()},
        is_init=torch.ones(b, 1, dtype=torch.bool),
        batch_size=[b],
    )
    out = policy(td.clone())
    before = out["action"][:, :2]
    td["is_init"][:] = False
    td["contact"][:] = 0.0
    td["expert"] = out["next", "expert"]
    after = policy(td.clone())["action"][:, :2]
    cos = (after * -before).sum(-1)  # angle to the exact reversal
    assert (cos >= torch.cos(torch.deg2rad(torch.tensor(30.0))) - 1e-6).all()
    assert cos.min() < 0.99  # deflected, not only reversed
    assert (policy(td.clone())["action"][:, 3] == 0).all()


def test_beacon_eval_writes_the_listed_metrics(tmp_path, capsys):
    from beacon_rl.cli import main
    from beacon_rl.experiments.reproduce import PRESETS, collect_demos
    from beacon_rl.experiments.training import train_row

    tiny = PRESETS["tiny"]
    demos = collect_demos("door", tmp_path, tiny, seed=0, progress=False)
    overrides = tiny.training_overrides(ROWS["PTHB"], 0)
    best = train_row(ROWS["PTHB"], demos["door_belief"], tmp_path / "train", overrides, None, progress=False)
    out = tmp_path / "eval"
    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(best),
                "--episodes",
                "3",
                "--envs",
                "2",
                "--seed",
                "1",
                "--out",
                str(out),
                "--max-steps",
                "12",
                "--videos",
                "1",
                "--logger",
                "none",
                "--no-progress",
            ]
        )
        == 0
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert (
        list(metrics)
        == [
            "episodes",
            "success_rate",
            "success_ci95",
            "steps_mean",
            "dtheta_H_mean",
            "dtheta_L_mean",
            "n_grasp_mean",
            "success_per_episode",
        ]
        == list(DOOR_METRICS)
    )
    assert metrics["episodes"] == 3 and len(metrics["success_ci95"]) == 2 and metrics["steps_mean"] <= 12
    assert (
        len(metrics["success_per_episode"]) == 3 and sum(metrics["success_per_episode"]) / 3 == metrics["success_rate"]
    )
    assert (out / "videos" / "PTHB_episode0.gif").stat().st_size > 0
    assert main(["eval", "--checkpoint", str(best), "--k", "0.5", "--out", str(out)]) == 2
    assert "k (the initial-estimate noise scale) is a stalk setting" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", str(tmp_path / "missing.pt"), "--out", str(out)]) == 2
    assert "beacon eval: error: no checkpoint at" in capsys.readouterr().err


def _door_env(env_seeds, filter_seeds, noise_seeds):
    from beacon_rl.envs.latched_door import LatchedDoorConfig

    return make_recording_env("door", len(env_seeds), LatchedDoorConfig(), env_seeds)


@pytest.mark.slow
def test_worker_processes_give_the_episodes_of_their_seeded_envs():
    """--workers: W processes of B / W envs each; every env's first episode, episode i seeded from (seed, i).

    The policy holds a torch.Generator, which crashed spawned workers under torch's default sharing
    strategy when the policy was sent as an object; the strategy stays the default throughout."""
    assert torch.multiprocessing.get_sharing_strategy() == "file_descriptor"
    from beacon_rl.envs.latched_door import LatchedDoorConfig
    from beacon_rl.experts.door_belief import BeliefDoorExpert

    def make_policy(seed):
        return BeliefDoorExpert(LatchedDoorConfig(), seed=seed)

    episodes = run_first_episodes(
        _door_env, make_policy, 3, 4, seed=1, next_keys=("done", "metrics"), progress=False, workers=2
    )
    assert len(episodes) == 3 and all(bool(ep["next", "done"][-1]) for ep in episodes)
    assert torch.multiprocessing.get_sharing_strategy() == "file_descriptor"
    thresholds = [ep["truth", "thresholds"][0] for ep in episodes]
    alone = [
        ep["truth", "thresholds"][0]
        for ep in first_episodes(
            _door_env([derive_seed(1, i, ENV_STREAM) for i in range(3)], None, None),
            make_policy(0),
            next_keys=("done",),
        )
    ]
    assert all(torch.equal(a, b) for a, b in zip(thresholds, alone))
    with pytest.raises(ValueError, match="divide"):
        run_first_episodes(_door_env, make_policy, 3, 4, seed=1, workers=3)


def _heap_env(env_seeds, filter_seeds, noise_seeds):
    """Door episodes capped at 1 + the megabytes of heap slack applied in the process that builds the env."""
    from beacon_rl.envs.latched_door import LatchedDoorConfig
    from beacon_rl.heap import applied_megabytes

    return make_recording_env("door", len(env_seeds), LatchedDoorConfig(max_steps=1 + applied_megabytes()), env_seeds)


@pytest.mark.slow
def test_worker_processes_keep_freed_memory_as_their_parent_does():
    from beacon_rl.envs.latched_door import LatchedDoorConfig
    from beacon_rl.experts.door_belief import BeliefDoorExpert
    from beacon_rl.heap import DEFAULT_MEGABYTES, keep_freed_memory

    if not keep_freed_memory(3):
        pytest.skip("glibc's mallopt only")
    try:
        episodes = first_episodes(
            [functools.partial(_heap_env, [0], None, None)], BeliefDoorExpert(LatchedDoorConfig()), envs_per_worker=1
        )
    finally:
        keep_freed_memory(DEFAULT_MEGABYTES)  # what the suite's in-process CLI runs set
    assert [ep.shape[0] for ep in episodes] == [4]


def _per_episode(evaluation) -> list:
    """Each episode's actions and final metrics."""
    finals = episode_outcomes(evaluation.episodes).get("metrics")
    return [(ep["action"], finals[i].to_dict()) for i, ep in enumerate(evaluation.episodes)]


@pytest.mark.slow
@pytest.mark.parametrize(
    "row_name, checkpoint, max_steps, particles, metric",
    [("PTHB", "PTHB_door.pt", 40, None, "dtheta_L"), ("beacon", "beacon_stalk.pt", 30, 64, "dist_cm")],
)
def test_the_same_episodes_whatever_the_batch_layout(two_threads, row_name, checkpoint, max_steps, particles, metric):
    """Episode i depends on (seed, i) only: its scene, its events and the policy's noise, for any B and W,
    whatever torch's thread count in the caller (2 here: --workers processes run one thread each)."""
    from beacon_rl.trainers.checkpoint import load_policy

    row = ROWS[row_name]
    policy = load_policy(Path("beacon_rl/pretrained") / checkpoint, sampler="ddim", num_inference_steps=5)
    config = dataclasses.replace(env_config(row.domain), max_steps=max_steps)
    kwargs = {} if particles is None else {"particles": particles}
    runs = [
        _per_episode(
            evaluate_policy(row, policy, 3, 5, config=config, num_envs=envs, progress=False, workers=workers, **kwargs)
        )
        for envs, workers in ((2, 1), (4, 1), (4, 2))
    ]
    reference = runs[0]
    assert len({float(ep[1][metric]) for ep in reference}) == 3  # three different episodes
    for run in runs[1:]:
        for (actions, metrics), (ref_actions, ref_metrics) in zip(run, reference):
            assert torch.equal(actions, ref_actions)
            assert all(torch.equal(metrics[k], ref_metrics[k]) for k in ref_metrics)
    assert torch.get_num_threads() == 2  # the caller's count, restored


@pytest.mark.parametrize(
    "domain, policy, max_steps",
    [("stalk", "billiard", 25), ("stalk", "belief", None), ("door", "belief", 40)],
)
def test_scripted_policies_give_the_same_episodes_whatever_the_batch_layout(domain, policy, max_steps):
    """The billiard search and the demonstrators draw their random choices from the episode keys of the
    recording stack reproduce runs them on, so episode i depends on (seed, i) only, for any B."""
    from beacon_rl.experiments.reproduce import _recording_env_factory
    from beacon_rl.tasks import get_task, make_demonstrator, make_scripted_policy

    config = env_config(domain, 0.3 if domain == "stalk" else None)  # the belief demonstrator commits early at k 0.3
    config = config if max_steps is None else dataclasses.replace(config, max_steps=max_steps)
    make = make_demonstrator if policy in get_task(domain).demonstrators else make_scripted_policy
    runs = [
        run_first_episodes(
            _recording_env_factory(domain, config, particles=32),
            lambda s: make(domain, policy, config, s),
            3,
            envs,
            seed=2,
            progress=False,
        )
        for envs in (1, 3)
    ]
    reference = [ep["action"] for ep in runs[0]]
    assert not torch.equal(reference[0][:5], reference[1][:5])  # different episodes
    for run in runs[1:]:
        assert all(torch.equal(ep["action"], ref) for ep, ref in zip(run, reference))


def test_paired_difference_by_hand():
    # 10 episodes: both succeed on 4, only a on 3, only b on 1, neither on 2
    a = [1, 1, 1, 1, 1, 1, 1, 0, 0, 0]
    b = [1, 1, 1, 1, 0, 0, 0, 1, 0, 0]
    p = paired_difference(a, b)
    assert (p["only_first"], p["only_second"], p["episodes"]) == (3, 1, 10)
    assert p["difference"] == pytest.approx(0.2)
    # half width 1.96 sqrt(3 + 1 - 10 * 0.04) / 10 = 1.96 * 1.897367 / 10 = 0.371884
    assert p["difference_ci95"] == pytest.approx([0.2 - 0.371884, 0.2 + 0.371884], abs=1e-5)
    # McNemar exact: 2 * P(Binomial(4, 1/2) <= 1) = 2 * 5 / 16
    assert p["mcnemar_p"] == pytest.approx(0.625)
    assert paired_difference([1, 0], [1, 0])["mcnemar_p"] == 1.0
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference([1], [1, 0])
