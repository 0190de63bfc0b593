"""LatchedDoorEnv: the two-stage mechanism, slip noise, metrics, resets, seeding, specs, gymnasium."""

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import beacon_rl.envs  # noqa: F401  (registers beacon/LatchedDoor-v0)
from beacon_rl.envs import LATCHED_DOOR_GYM_ID, LatchedDoorConfig, LatchedDoorEnv

CONFIG = LatchedDoorConfig()


def act(env, td, dx=0.0, dy=0.0, dpsi=0.0, grip=-1.0, pull=0.0):
    """One step with per-env (tensor [B]) or shared (float) action entries; returns the next td."""
    B = env.batch_size[0]
    cols = [torch.as_tensor(v, dtype=torch.float32).expand(B) for v in (dx, dy, dpsi, grip, pull)]
    return env.step(td.set("action", torch.stack(cols, dim=-1)))["next"]


def grasp(env, td, xy):
    """Move the open gripper onto xy and close it there."""
    target = torch.tensor(xy)
    for _ in range(30):
        delta = (target - td["proprio"][:, :2]).clamp(-CONFIG.max_move, CONFIG.max_move)
        td = act(env, td, dx=delta[:, 0], dy=delta[:, 1])
    return act(env, td, grip=1.0)


def turn(env, td, targets, part_angle_key, **extra):
    """Turn the held part toward per-env target angles, max rate, keeping the grip."""
    for _ in range(30):
        dpsi = (targets - td[part_angle_key][:, 0]).clamp(-CONFIG.max_rotation, CONFIG.max_rotation)
        td = act(env, td, dpsi=dpsi, grip=1.0, **extra)
    return td


def door_with(thresholds, epsilon=0.0, seed=0):
    env = LatchedDoorEnv(LatchedDoorConfig(epsilon=epsilon), num_envs=len(thresholds), seed=seed)
    td = env.reset()
    env.thresholds = torch.tensor(thresholds, dtype=torch.float32)
    return env, td


def test_thresholds_have_both_signs_and_magnitudes_in_range():
    env = LatchedDoorEnv(num_envs=2000, seed=0)
    theta = env.reset()["truth", "thresholds"]
    assert theta.shape == (2000, 2)
    assert ((theta.abs() >= 60) & (theta.abs() <= 90)).all()
    assert 0.45 < (theta > 0).float().mean() < 0.55


def test_handle_blocked_until_latch_past_threshold_in_right_direction():
    # latch thresholds +70, +70, -70, -85 set to +65 (short), -80 (wrong way), -75 (past), -90 (past)
    env, td = door_with([[70.0, 80.0], [70.0, 80.0], [-70.0, 80.0], [-85.0, 80.0]])
    td = grasp(env, td, CONFIG.latch_pos)
    assert (td["grasp"] == 1).all() and (td["metrics", "n_grasp"] == 1).all()
    td = turn(env, td, torch.tensor([65.0, -80.0, -75.0, -90.0]), "latch_angle")
    td = act(env, td)  # release: the latch holds its angle
    torch.testing.assert_close(td["latch_angle"][:, 0], torch.tensor([65.0, -80.0, -75.0, -90.0]))
    td = grasp(env, td, CONFIG.handle_pos)
    assert (td["grasp"] == 2).all()
    td = act(env, td, dpsi=5.0, grip=1.0)
    assert td["attempt_H"].all()
    assert td["o_H"][:, 0].tolist() == [False, False, True, True]
    assert td["handle_angle"][:, 0].tolist() == [0.0, 0.0, 5.0, 5.0]
    td = act(env, td, dpsi=0.5, grip=1.0)  # below static friction: no attempt, no motion
    assert not td["attempt_H"].any() and td["handle_angle"][:, 0].tolist() == [0.0, 0.0, 5.0, 5.0]


def test_door_opens_only_after_latch_and_handle():
    # all latches unlocked at +95; handle thresholds +80; handles turned to +70 (short), -90 (wrong), +85 (past)
    env, td = door_with([[70.0, 80.0]] * 3)
    td = grasp(env, td, CONFIG.latch_pos)
    td = turn(env, td, torch.full((3,), 95.0), "latch_angle")
    td = grasp(env, td, CONFIG.handle_pos)
    td = turn(env, td, torch.tensor([70.0, -90.0, 85.0]), "handle_angle")
    td = act(env, td, grip=1.0, pull=1.0)
    assert td["attempt_D"].all() and td["o_D"][:, 0].tolist() == [False, False, True]
    assert not td["done"].any()  # one pull opens 10 of the 20 degrees
    td = act(env, td, grip=1.0, pull=1.0)
    assert td["terminated"][:, 0].tolist() == [False, False, True]
    assert td["reward"][:, 0].tolist() == [0.0, 0.0, 1.0]
    m = td["metrics"]
    assert m["success"][:, 0].tolist() == [False, False, True]
    torch.testing.assert_close(m["dtheta_L"][:, 0], torch.zeros(3))
    # the unlock error is the farthest turn's residual: turning the wrong way (-90) never came closer than 0
    torch.testing.assert_close(m["dtheta_H"][:, 0], torch.tensor([10.0, 80.0, 0.0]))
    assert m["n_grasp"][:, 0].tolist() == [2, 2, 2]
    # T_exec: 31 (grasp) + 30 (turn) + 31 (grasp) + 30 (turn) + 2 (pulls) steps
    assert m["steps"].dtype == torch.int64 and m["steps"][:, 0].tolist() == [124, 124, 124]


def test_pulls_never_open_a_latched_door_and_the_handle_springs_back():
    env, td = door_with([[70.0, 60.0]])
    td = grasp(env, td, CONFIG.handle_pos)
    for _ in range(20):
        td = act(env, td, dpsi=7.5, grip=1.0, pull=1.0)
        assert not td["o_H"].any() and not td["o_D"].any() and td["handle_angle"][0, 0] == 0.0
    # unlock the latch, turn the handle, release it: it springs back, the latch stays
    td = grasp(env, act(env, td), CONFIG.latch_pos)
    td = turn(env, td, torch.tensor([80.0]), "latch_angle")
    td = grasp(env, act(env, td), CONFIG.handle_pos)
    td = turn(env, td, torch.tensor([40.0]), "handle_angle")
    assert td["handle_angle"][0, 0] == 40.0 and td["proprio"][0, 2] == 40.0  # the wrist senses it
    td = act(env, td)
    assert td["handle_angle"][0, 0] == 0.0 and td["latch_angle"][0, 0] == 80.0
    assert td["metrics", "n_grasp"][0, 0] == 3


def test_unlock_error_is_the_residual_of_the_farthest_turn():
    # handles: threshold -70 turned to -75, then released (it springs back to 0): 0; +80 stopped at 75: 5 short
    # latches: +70 turned to +80 then back to +50 (it holds 50): 0; -85 turned to -60, then +90: 25 short
    env, td = door_with([[70.0, -70.0], [-85.0, 80.0]])
    td = grasp(env, td, CONFIG.latch_pos)
    td = turn(env, td, torch.tensor([80.0, -60.0]), "latch_angle")
    td = turn(env, td, torch.tensor([80.0, 90.0]), "latch_angle")
    td = act(env, td)
    env.thresholds[1, 0] = 85.0  # unlock env 1's latch at +90 so its handle turns; its latch error is checked below
    td = grasp(env, td, CONFIG.handle_pos)
    td = turn(env, td, torch.tensor([-75.0, 75.0]), "handle_angle")
    td = act(env, td)  # release: both handles spring back to 0
    assert td["handle_angle"][:, 0].tolist() == [0.0, 0.0]
    torch.testing.assert_close(td["metrics", "dtheta_H"][:, 0], torch.tensor([0.0, 5.0]))
    env.thresholds[1, 0] = -85.0
    td = grasp(env, td, CONFIG.latch_pos)
    td = turn(env, td, torch.tensor([50.0, 90.0]), "latch_angle")
    assert td["latch_angle"][:, 0].tolist() == [50.0, 90.0]
    torch.testing.assert_close(td["metrics", "dtheta_L"][:, 0], torch.tensor([0.0, 25.0]))
    td = env.reset(td.set("_reset", torch.tensor([[False], [True]])))  # a reset forgets env 1's turns only
    assert td["metrics", "dtheta_H"][0, 0] == 0.0 and td["metrics", "dtheta_H"][1, 0] == env.thresholds[1, 1].abs()


def test_slips_are_false_negatives_at_the_configured_rate():
    eps, B = 0.25, 4000
    env, td = door_with([[60.0, 60.0]] * B, epsilon=eps, seed=3)
    td = grasp(env, td, CONFIG.latch_pos)
    td = turn(env, td, torch.full((B,), 95.0), "latch_angle")
    td = grasp(env, td, CONFIG.handle_pos)
    td = act(env, td, dpsi=7.5, grip=1.0)
    assert td["attempt_H"].all()
    rate_h = 1.0 - td["o_H"].float().mean()
    env.handle_angle = torch.full((B,), 70.0)  # past the handle threshold for every env
    td = act(env, td, grip=1.0, pull=1.0)
    assert td["attempt_D"].all()
    rate_d = 1.0 - td["o_D"].float().mean()
    sd = (eps * (1 - eps) / B) ** 0.5
    assert abs(rate_h - eps) < 4 * sd and abs(rate_d - eps) < 4 * sd


def test_no_false_positives_with_noise():
    env, td = door_with([[-70.0, 60.0]] * 500, epsilon=0.3)
    td = grasp(env, td, CONFIG.latch_pos)
    td = turn(env, td, torch.full((500,), 95.0), "latch_angle")  # wrong way
    td = grasp(env, td, CONFIG.handle_pos)
    for _ in range(5):
        td = act(env, td, dpsi=7.5, grip=1.0, pull=1.0)
        assert td["attempt_H"].all() and not td["o_H"].any() and not td["o_D"].any()


def test_truncation_and_default_horizon():
    assert CONFIG.max_steps == 500
    env = LatchedDoorEnv(LatchedDoorConfig(max_steps=7), num_envs=2, seed=0)
    td = env.reset()
    for t in range(7):
        td = act(env, td)
        assert td["truncated"].all() == (t == 6) and not td["terminated"].any()
    assert (td["metrics", "steps"] == 7).all()


def test_partial_reset_touches_only_masked_envs():
    env = LatchedDoorEnv(num_envs=4, seed=0)
    td = env.reset()
    td = grasp(env, td, CONFIG.latch_pos)
    td = turn(env, td, torch.full((4,), 40.0), "latch_angle")
    before = td.clone()
    td = env.reset(td.set("_reset", torch.tensor([[True], [False], [True], [False]])))
    keep, fresh = [1, 3], [0, 2]
    for key in ("latch_angle", "proprio", ("truth", "thresholds"), ("metrics", "steps"), ("metrics", "n_grasp")):
        torch.testing.assert_close(td[key][keep], before[key][keep])
    assert (td["latch_angle"][fresh] == 0).all() and (td["metrics", "steps"][fresh] == 0).all()
    assert (td["truth", "thresholds"][fresh] != before["truth", "thresholds"][fresh]).all()
    assert (td["grasp"][fresh] == 0).all() and (td["grasp"][keep] == 1).all()


def test_seeding_reproduces_episodes_with_slips():
    def episode(seed):
        env = LatchedDoorEnv(LatchedDoorConfig(epsilon=0.5), num_envs=16)
        env.set_seed(seed)
        td = env.reset()
        td = grasp(env, td, CONFIG.handle_pos)
        env.latch_angle = env.thresholds[:, 0].sign() * 95.0
        outcomes = [act(env, td, dpsi=7.5, grip=1.0)["o_H"] for _ in range(10)]
        return env.thresholds.clone(), torch.cat(outcomes, -1)

    (t1, o1), (t2, o2), (t3, o3) = episode(5), episode(5), episode(6)
    assert torch.equal(t1, t2) and torch.equal(o1, o2)
    assert not torch.equal(t1, t3) and not torch.equal(o1, o3)


@pytest.mark.parametrize("batch", [1, 8])
def test_check_env_specs(batch):
    check_env_specs(LatchedDoorEnv(num_envs=batch, seed=0), seed=0)


def test_render_is_rgb_and_shows_the_state():
    env = LatchedDoorEnv(num_envs=1, seed=0)
    td = env.reset()
    first = env.render()
    assert first.shape == (256, 256, 3) and first.dtype == np.uint8
    grasp(env, td, CONFIG.latch_pos)
    assert (env.render() != first).any()


def test_gymnasium_registration_and_checker():
    env = gymnasium.make(LATCHED_DOOR_GYM_ID, render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info["thresholds"].shape == (2,)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(reward, float) and isinstance(terminated, bool)
    assert env.render().shape == (256, 256, 3)
    with pytest.raises(ValueError, match="shape"):
        env.unwrapped.step(np.zeros(3, np.float32))


def test_bad_inputs_are_clear_errors():
    env = LatchedDoorEnv(num_envs=2, seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(td.clone().set("action", torch.zeros(2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.clone().set("action", torch.full((2, 5), float("nan"))))
    for eps in (1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="epsilon"):
            LatchedDoorConfig(epsilon=eps)
    with pytest.raises(ValueError, match="num_envs"):
        LatchedDoorEnv(num_envs=0)
    with pytest.raises(ValueError, match="threshold"):
        LatchedDoorConfig(threshold_min=80.0, threshold_max=70.0)


def test_belief_reading_probe_solves_the_task(tmp_path, capsys):
    """`beacon demo --domain door`: the task is solvable within 500 steps by reading the belief."""
    import argparse

    from beacon_rl.experiments.filter_probe import probe_door

    assert probe_door(argparse.Namespace(envs=16, seed=0, out=str(tmp_path))) == 0
    summary = [line for line in capsys.readouterr().out.splitlines() if line.startswith("first episodes")][0]
    assert "success 1.00 (16/16)" in summary
    assert (tmp_path / "door_belief.png").stat().st_size > 0 and (tmp_path / "door_frame.png").stat().st_size > 0
