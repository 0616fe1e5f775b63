"""PatrolParallelEnv: the PettingZoo parallel view over PatrolEnv."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo.test import parallel_api_test
from tensordict import TensorDict
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import check_env_specs

from safe_marl.envs import PatrolConfig, PatrolEnv, PatrolParallelEnv

AGENTS = ["patrolman_0", "patrolman_1"]


def fixed_actions(env: PatrolParallelEnv) -> dict[str, np.ndarray]:
    return {a: np.array([0.3 * (i + 1), -0.5], dtype=np.float32) for i, a in enumerate(env.agents)}


def rollout_obs(seed: int, steps: int = 20) -> list[dict[str, np.ndarray]]:
    env = PatrolParallelEnv()
    obs, _ = env.reset(seed=seed)
    trajectory = [obs]
    for _ in range(steps):
        obs, *_ = env.step(fixed_actions(env))
        trajectory.append(obs)
    return trajectory


def test_parallel_api_test_passes() -> None:
    parallel_api_test(PatrolParallelEnv(), num_cycles=200)


def test_agents_and_cached_spaces() -> None:
    env = PatrolParallelEnv(config=PatrolConfig(), a_max=0.5)
    assert env.possible_agents == AGENTS
    assert env.metadata["name"] == "patrol_v0"
    obs, infos = env.reset(seed=0)
    assert env.agents == AGENTS and set(obs) == set(infos) == set(AGENTS)
    for agent in AGENTS:
        obs_space, act_space = env.observation_space(agent), env.action_space(agent)
        assert obs_space is env.observation_space(agent)
        assert act_space is env.action_space(agent)
        assert isinstance(obs_space, spaces.Box) and obs_space.dtype == np.float32
        assert obs_space.shape == (24,) and np.isinf(obs_space.low).all()
        assert obs[agent].shape == (24,) and obs[agent].dtype == np.float32
        assert act_space.shape == (2,) and act_space.dtype == np.float32
        np.testing.assert_array_equal(act_space.low, [-0.5, -0.5])
        np.testing.assert_array_equal(act_space.high, [0.5, 0.5])


def test_overrides_change_the_agent_set() -> None:
    env = PatrolParallelEnv(n_agents=3, checkin_agents=[2])
    obs, _ = env.reset(seed=1)
    assert env.possible_agents == ["patrolman_0", "patrolman_1", "patrolman_2"]
    # 7 own + 5 per other agent + 4 per obstacle
    assert obs["patrolman_2"].shape == (7 + 5 * 2 + 4 * 3,)
    assert obs["patrolman_2"][6] == 1.0 and obs["patrolman_0"][6] == 0.0  # check-in role flag


def test_same_seed_same_trajectory() -> None:
    first, second = rollout_obs(seed=7), rollout_obs(seed=7)
    assert len(first) == len(second) == 21
    for a, b in zip(first, second, strict=True):
        for agent in AGENTS:
            np.testing.assert_array_equal(a[agent], b[agent])
    # the agents really moved (the trajectory is not trivially constant)
    assert not np.allclose(first[0]["patrolman_0"], first[-1]["patrolman_0"])


def test_different_seeds_different_starts() -> None:
    a, _ = PatrolParallelEnv().reset(seed=1)
    b, _ = PatrolParallelEnv().reset(seed=2)
    assert not np.allclose(a["patrolman_0"], b["patrolman_0"])


def test_reset_without_seed_continues_the_generator() -> None:
    env = PatrolParallelEnv()
    a, _ = env.reset(seed=3)
    b, _ = env.reset()
    assert not np.allclose(a["patrolman_0"], b["patrolman_0"])


def test_construction_keeps_global_torch_rng() -> None:
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    PatrolParallelEnv()
    torch.testing.assert_close(torch.rand(3), expected)


def test_view_agrees_with_batched_env() -> None:
    seed, rng = 11, np.random.default_rng(0)
    view = PatrolParallelEnv()
    batched = PatrolEnv(num_envs=1)
    obs, infos = view.reset(seed=seed)
    batched.set_seed(seed)
    td = batched.reset()
    for step in range(30):
        for i, agent in enumerate(AGENTS):
            np.testing.assert_allclose(
                obs[agent], td["agents", "observation"][0, i].numpy(), atol=1e-6, rtol=0
            )
            assert infos[agent]["min_gap"] == pytest.approx(
                td["agents", "min_gap"][0, i, 0].item(), abs=1e-6
            )
            assert infos[agent]["targets_reached"] == td["agents", "targets_reached"][0, i, 0]
        # includes actions longer than a_max, which both must scale onto the ball the same way
        action = rng.uniform(-1.5, 1.5, size=(2, 2)).astype(np.float32)
        obs, rewards, terms, truncs, infos = view.step(dict(zip(AGENTS, action, strict=True)))
        td = batched.step(
            TensorDict({"agents": {"action": torch.as_tensor(action).unsqueeze(0)}}, batch_size=[1])
        )["next"]
        for i, agent in enumerate(AGENTS):
            assert isinstance(rewards[agent], float)
            assert isinstance(terms[agent], bool) and isinstance(truncs[agent], bool)
            assert rewards[agent] == pytest.approx(td["agents", "reward"][0, i, 0].item(), abs=1e-6)
            assert terms[agent] is False and truncs[agent] is False, step
    assert any(r != 0.0 for r in rewards.values())


def test_episode_truncates_at_max_steps() -> None:
    env = PatrolParallelEnv(max_steps=5)
    env.reset(seed=0)
    for _ in range(4):
        _, _, terms, truncs, _ = env.step(fixed_actions(env))
        assert not any(truncs.values()) and env.agents == AGENTS
    obs, rewards, terms, truncs, infos = env.step(fixed_actions(env))
    assert truncs == {a: True for a in AGENTS} and terms == {a: False for a in AGENTS}
    assert set(obs) == set(rewards) == set(infos) == set(AGENTS)
    assert env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    assert env.agents == AGENTS


def test_infos_report_wall_violation() -> None:
    env = PatrolParallelEnv()
    _, infos = env.reset(seed=0)
    assert set(infos["patrolman_0"]) == {
        "min_gap",
        "violation_agent",
        "violation_obstacle",
        "violation_wall",
        "targets_reached",
    }
    push_left = {
        "patrolman_0": np.array([-1.0, 0.0], np.float32),
        "patrolman_1": np.zeros(2, np.float32),
    }
    for _ in range(25):  # 0.5 * a * t^2 = 3.1 > arena width: agent 0 ends on the left wall
        _, _, _, _, infos = env.step(push_left)
    info = infos["patrolman_0"]
    assert info["violation_wall"] is True
    assert info["min_gap"] <= env.config.d_s
    assert info["min_gap"] == pytest.approx(0.0, abs=1e-6)  # resting on the wall
    assert env._env.position[0, 0, 0].item() == pytest.approx(-1.0 + env.config.agent_radius)


def test_missing_or_extra_agent_action_raises() -> None:
    env = PatrolParallelEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="patrolman_1"):
        env.step({"patrolman_0": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="intruder"):
        env.step({**fixed_actions(env), "intruder": np.zeros(2, np.float32)})
    with pytest.raises(ValueError, match="shape"):
        env.step({a: np.zeros(3, np.float32) for a in AGENTS})
    # a rejected step must not advance the episode
    assert env._env.step_count.item() == 0


def test_render_rgb_array() -> None:
    env = PatrolParallelEnv(render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert isinstance(first, np.ndarray) and first.dtype == np.uint8
    assert first.ndim == 3 and first.shape[2] == 3
    assert first.shape[0] > 100 and first.shape[1] > 100
    assert first.min() < first.max()
    for _ in range(5):
        env.step({a: np.array([1.0, 1.0], np.float32) for a in AGENTS})
    assert not np.array_equal(env.render(), first)  # the agents moved in the picture


def test_render_mode_checks() -> None:
    with pytest.raises(ValueError, match="render_mode"):
        PatrolParallelEnv(render_mode="human")
    env = PatrolParallelEnv()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


@pytest.mark.parametrize(
    "kwargs, group",
    [
        ({}, "patrolman"),
        ({"use_mask": True}, "patrolman"),
        ({"group_map": {"agents": AGENTS}}, "agents"),
    ],
)
def test_torchrl_pettingzoo_wrapper(kwargs: dict, group: str) -> None:
    env = PettingZooWrapper(PatrolParallelEnv(), **kwargs)
    assert env.group_map == {group: AGENTS}
    td = env.reset()
    assert td[group, "observation"].shape == (2, 24)
    rollout = env.rollout(10)
    assert rollout.batch_size == (10,)
    assert rollout[group, "action"].shape == (10, 2, 2)
    assert rollout["next", group, "reward"].shape == (10, 2, 1)
    assert rollout["next", group, "info", "min_gap"].shape == (10, 2)
    if kwargs.get("use_mask"):
        assert rollout["next", group, "mask"].all()
    # the observations move with the dynamics
    assert not torch.allclose(rollout[group, "observation"][0], rollout[group, "observation"][-1])
    check_env_specs(env)


def test_through_pettingzoo_wrapper_the_group_is_named_as_patrol_envs():
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    view = PatrolParallelEnv()
    td = PettingZooWrapper(view, group_map={"agents": view.possible_agents}).reset()
    assert td["agents", "observation"].shape[0] == len(view.possible_agents)
