"""The chunk executor re-plans every T_a steps, right after a reset and on an event step, only for the envs
that reset or had the event."""

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from beacon_rl.modules.action_chunks import chunk_executor_transforms, chunked_policy, observation_window_transforms

OBS_DIM, ACT_DIM, T_O, T_P, T_A = 3, 2, 2, 4, 4


class CountdownEnv(EnvBase):
    """Batched dummy env: env i's episodes last `lengths[i]` steps; observation = (i, t, 1)."""

    def __init__(self, lengths):
        super().__init__(batch_size=[len(lengths)])
        self.lengths = torch.as_tensor(lengths)
        b = len(lengths)
        self.observation_spec = Composite(observation=Unbounded((b, OBS_DIM)), shape=(b,))
        self.action_spec = Bounded(-1.0, 1.0, (b, ACT_DIM))
        self.reward_spec = Unbounded((b, 1))
        self.t = torch.zeros(b, dtype=torch.long)

    def _obs(self):
        return torch.stack([torch.arange(len(self.t)).float(), self.t.float(), torch.ones(len(self.t))], -1)

    def _reset(self, td):
        mask = (
            torch.ones(self.batch_size, dtype=torch.bool)
            if td is None or "_reset" not in td.keys()
            else td["_reset"].reshape(-1)
        )
        self.t = torch.where(mask, 0, self.t)
        return TensorDict(
            observation=self._obs(),
            done=torch.zeros(*self.batch_size, 1, dtype=torch.bool),
            terminated=torch.zeros(*self.batch_size, 1, dtype=torch.bool),
            batch_size=self.batch_size,
        )

    def _step(self, td):
        self.t = self.t + 1
        done = (self.t >= self.lengths).unsqueeze(-1)
        return TensorDict(
            observation=self._obs(),
            reward=torch.zeros(*self.batch_size, 1),
            done=done,
            terminated=done.clone(),
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        return seed


class RecordingPlanner(TensorDictModuleBase):
    """Stands in for the diffusion policy: logs which (env, t) rows it is asked to plan for and
    returns a chunk whose j-th action is (t + j, env id) so the executed actions can be checked."""

    in_keys = ["observation"]
    out_keys = ["action_chunk", "action"]

    def __init__(self):
        super().__init__()
        self.calls = []

    def forward(self, td):
        window = td["observation"]
        assert window.shape[-2:] == (T_O, OBS_DIM)
        env_id, t = window[:, -1, 0], window[:, -1, 1]
        self.calls.append((env_id.long().tolist(), t.long().tolist()))
        j = torch.arange(T_P).float()
        chunk = torch.stack([t[:, None] + j, env_id[:, None].expand(-1, T_P)], -1)
        td.set("action_chunk", chunk)
        td.set("action", chunk[:, 0])
        return td


class EventCountdownEnv(CountdownEnv):
    """CountdownEnv whose env i writes "event" = True at its step `event_at[i]` only (-1: never)."""

    def __init__(self, lengths, event_at):
        super().__init__(lengths)
        self.event_at = torch.as_tensor(event_at)
        self.observation_spec["event"] = Bounded(0, 1, (len(lengths), 1), dtype=torch.bool)

    def _with_event(self, td):
        return td.set("event", (self.t == self.event_at)[:, None])

    def _reset(self, td):
        return self._with_event(super()._reset(td))

    def _step(self, td):
        return self._with_event(super()._step(td))


def make_env(lengths, event_at=None):
    base = CountdownEnv(lengths) if event_at is None else EventCountdownEnv(lengths, event_at)
    env = TransformedEnv(base)
    for t in observation_window_transforms(T_O) + chunk_executor_transforms(T_P, ACT_DIM):
        env.append_transform(t)
    return env


def test_window_transforms_give_the_policy_window_and_pass_spec_checks():
    env = make_env([3, 5])
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation"].shape == (2, T_O, OBS_DIM)
    # at reset the window repeats the first observation
    assert torch.equal(td["observation"][:, 0], td["observation"][:, 1])
    td = env.rand_step(td)
    nxt = td["next", "observation"]
    assert torch.equal(nxt[:, 0, 1], torch.zeros(2)) and torch.equal(nxt[:, 1, 1], torch.ones(2))


def test_replans_every_t_a_steps_and_only_for_reset_envs():
    # env 0 never ends in 10 steps, env 1 ends after 6 steps, env 2 after 3 steps
    env = make_env([100, 6, 3])
    planner = RecordingPlanner()
    policy = chunked_policy(planner, action_horizon=T_A, pred_horizon=T_P)
    rollout = env.rollout(10, policy, break_when_any_done=False)
    expected = [  # (envs queried, their step t)
        ([0, 1, 2], [0, 0, 0]),  # step 0: every env starts an episode
        ([2], [0]),  # step 3: env 2 was reset
        ([0, 1], [4, 4]),  # step 4: T_a actions consumed by envs 0 and 1
        ([1, 2], [0, 0]),  # step 6: env 1 reset, env 2 reset again
        ([0], [8]),  # step 8: env 0 consumed its second chunk
        ([2], [0]),  # step 9: env 2's third episode
    ]
    assert planner.calls == expected
    # each step executes chunk entry j = t - t_plan, whose first coordinate is t_plan + j = t
    actions = rollout["action"]
    env_t = rollout["observation"][..., -1, 1]
    assert torch.equal(actions[..., 0], env_t)
    assert torch.equal(actions[..., 1], torch.arange(3.0)[:, None].expand(3, 10))


def test_replans_on_an_event_step_only_for_the_envs_that_had_the_event():
    # env 0 has an event at step 2, env 1 at step 5, env 2 none; no episode ends in 10 steps
    env = make_env([100, 100, 100], event_at=[2, 5, -1])
    check_env_specs(env, seed=0)
    planner = RecordingPlanner()
    policy = chunked_policy(planner, action_horizon=T_A, pred_horizon=T_P, event_key="event")
    rollout = env.rollout(10, policy, break_when_any_done=False)
    expected = [  # (envs queried, their step t)
        ([0, 1, 2], [0, 0, 0]),  # step 0: every env starts an episode
        ([0], [2]),  # step 2: env 0's event, mid-chunk
        ([1, 2], [4, 4]),  # step 4: T_a actions consumed by envs 1 and 2
        ([1], [5]),  # step 5: env 1's event, one step into its second chunk
        ([0], [6]),  # step 6: T_a actions since env 0's event re-plan
        ([2], [8]),  # step 8: env 2, no event, every T_a steps
        ([1], [9]),  # step 9: T_a actions since env 1's event re-plan
    ]
    assert planner.calls == expected
    # after an event re-plan each step still executes the new chunk's entries in order
    torch.testing.assert_close(rollout["action"][..., 0], rollout["observation"][..., -1, 1])
    # without the event key the same rollout re-plans every T_a steps only
    planner = RecordingPlanner()
    env.rollout(10, chunked_policy(planner, action_horizon=T_A, pred_horizon=T_P), break_when_any_done=False)
    assert planner.calls == [([0, 1, 2], [0, 0, 0]), ([0, 1, 2], [4, 4, 4]), ([0, 1, 2], [8, 8, 8])]


def test_diffusion_policy_runs_chunked_on_the_batched_env():
    from beacon_rl.data.synthetic import synthetic_row_dataset
    from beacon_rl.modules.diffusion_policy import DiffusionPolicy, DiffusionPolicyConfig

    ds = synthetic_row_dataset(episodes=2, steps_per_episode=8, obs_dim=OBS_DIM, action_dim=ACT_DIM)
    cfg = DiffusionPolicyConfig(
        obs_dim=OBS_DIM,
        action_dim=ACT_DIM,
        down_dims=(16, 32),
        n_groups=4,
        step_embed_dim=16,
        sampler="ddim",
        num_inference_steps=3,
        action_low=(-1.0, -1.0),
        action_high=(1.0, 1.0),
    )
    policy = DiffusionPolicy(cfg)
    policy.fit_normalizers(ds[torch.arange(len(ds))])
    policy.set_seed(0)
    rollout = make_env([5, 3]).rollout(6, chunked_policy(policy.eval(), T_A, T_P), break_when_any_done=False)
    assert rollout["action"].shape == (2, 6, ACT_DIM)
    assert (rollout["action"].abs() <= 1).all()
    # within a chunk the executed actions are the cached chunk's entries in order
    torch.testing.assert_close(rollout["action"][0, :4], rollout["action_chunk"][0, 3])
