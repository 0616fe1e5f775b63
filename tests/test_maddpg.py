"""MADDPG's parts: per-agent networks, what each loss trains, the update and its compiled form."""

import dataclasses

import pytest
import torch
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from safe_marl.algorithms.maddpg import (
    SAFE_SET_KEYS,
    MADDPGConfig,
    Networks,
    ProjectionLoss,
    make_maddpg,
)
from safe_marl.algorithms.networks import BatchedMLP
from safe_marl.builders import make_env
from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolConfig

KEYS = [
    ("agents", "observation"),
    ("agents", "action"),
    *(("next", "agents", k) for k in ("observation", "reward", "done", "terminated")),
]


@pytest.fixture(scope="module")
def env_and_data():
    env = make_env(PatrolConfig(), ShieldConfig(enabled=False), 4, 0)
    algo = make_maddpg(env, MADDPGConfig())
    with torch.no_grad():
        data = env.rollout(20, algo.explore, break_when_any_done=False)
    return env, data.reshape(-1).select(*KEYS)


@pytest.mark.parametrize("activation", [nn.Tanh, nn.ReLU])
@pytest.mark.parametrize("centralised", [False, True])
def test_batched_mlp_computes_one_linear_stack_per_agent(centralised, activation):
    torch.manual_seed(0)
    n, d_in, d_out = 3, 5, 2
    net = BatchedMLP(n, d_in, d_out, 8, 2, centralised, activation)
    x = torch.randn(4, 7, n, d_in)
    out = net(x)
    assert out.shape == (4, 7, n, d_out)
    for i in range(n):
        layers = []
        for k, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            linear = nn.Linear(*w.shape[1:])
            linear.weight.data, linear.bias.data = w[i].T, b[i, 0]
            layers += [linear] + ([activation()] if k < len(net.weights) - 1 else [])
        agent_in = x.flatten(-2) if centralised else x[..., i, :]
        torch.testing.assert_close(out[..., i, :], nn.Sequential(*layers)(agent_in))


@pytest.mark.parametrize("networks", list(Networks))
def test_the_value_loss_does_not_train_the_actor(env_and_data, networks):
    # the TD target reads the target actor: were it the online one, the critic's loss would
    # move the policy toward actions whose value matches the target instead of maximising Q
    env, data = env_and_data
    algo = make_maddpg(env, MADDPGConfig(networks=networks))
    losses = algo.loss(data[:64])
    actor = list(algo.loss.actor_network_params.values(True, True))
    assert all(
        g is None for g in torch.autograd.grad(losses["loss_value"], actor, allow_unused=True)
    )
    assert all(
        g is not None and g.abs().sum() > 0
        for g in torch.autograd.grad(losses["loss_actor"], actor, allow_unused=True)
    )


def test_learn_takes_one_optimiser_step_per_update_and_moves_the_targets(env_and_data):
    env, data = env_and_data
    algo = make_maddpg(env, MADDPGConfig(batch_size=32))
    replay = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)))
    replay.extend(data)
    targets = algo.loss.target_value_network_params.clone()
    algo.learn(replay, updates=3, batch_size=32)
    steps = {int(s["step"]) for s in algo.optimiser.state.values()}
    assert steps == {3}
    moved = (algo.loss.target_value_network_params - targets).abs().sum()
    assert float(sum(moved.values(True, True))) > 0


@pytest.mark.slow
def test_the_compiled_update_follows_the_eager_one(env_and_data):
    env, data = env_and_data
    # with the projection loss, on the safe set u_x <= 0.2 of every agent
    rows = torch.zeros(*data["agents", "action"].shape[:-1], 1, 2)
    rows[..., 0] = 1.0
    data = data.clone()
    for key, value in zip(SAFE_SET_KEYS, (rows, rows[..., 0] * 0.2, rows[..., 0]), strict=True):
        data.set(key, value)
    projection = ProjectionLoss(weight=10.0, a_max=env.config.a_max)
    g = torch.Generator().manual_seed(0)
    # a second batch size midway: the compiled update skips its guards only for sizes it has
    # compiled for, so each size must reach its own graphs
    sizes = [64] * 10 + [48] * 5 + [64] * 5
    batches = [data[torch.randint(len(data), (size,), generator=g)] for size in sizes]
    params = {}
    torch.manual_seed(1)  # another compiled MADDPG first, without the loss: its graphs are not
    other = make_maddpg(env, dataclasses.replace(MADDPGConfig(), compile=True))
    for batch in batches[:3]:  # warm: it skips its guards
        other.update(batch.clone())
    for compile in (False, True):
        torch.manual_seed(0)
        algo = make_maddpg(
            env, dataclasses.replace(MADDPGConfig(), compile=compile), projection=projection
        )
        for batch in batches:
            losses = algo.update(batch.clone())
        assert float(losses["loss_projection"]) >= 0
        params[compile] = torch.cat([p.detach().flatten() for p in algo.loss.parameters()])
    # float32: the compiled losses, fused with the projection's QP, round differently from
    # eager; 20 Adam steps carry that to ~1e-5 (a wrong graph is off by far more)
    torch.testing.assert_close(params[True], params[False], rtol=1e-3, atol=1e-5)


def test_n_step_targets_sum_each_agents_rewards_and_bootstrap_n_steps_later():
    """algorithm.n_steps: on a collected [envs, time] batch, each agent's reward becomes the
    discounted sum of its next n rewards (fewer at the episode's end), its next observation the
    one n steps later, and the TD target bootstraps with gamma ** steps from there."""
    from safe_marl.algorithms.maddpg import make_multi_step

    gamma, n = 0.9, 3
    env = make_env(PatrolConfig(max_steps=6), ShieldConfig(enabled=False), 2, 0)
    algo = make_maddpg(env, MADDPGConfig(gamma=gamma, n_steps=n))
    with torch.no_grad():
        batch = env.rollout(6, algo.explore, break_when_any_done=False)
    # rewards ~1, as scaled for the loss: float32 then resolves the bootstrap term below
    batch["next", "agents", "reward"] = batch["next", "agents", "reward"] * 0.01
    reward = batch["next", "agents", "reward"].clone()  # [envs, time, agents, 1]
    out = make_multi_step(gamma, n)(batch.clone())
    for t in range(6):
        k = min(n, 6 - t)
        expected = sum(gamma**j * reward[:, t + j] for j in range(k))
        torch.testing.assert_close(out["next", "agents", "reward"][:, t], expected)
        torch.testing.assert_close(
            out["next", "agents", "observation"][:, t],
            batch["next", "agents", "observation"][:, t + k - 1],
        )
        assert (out["agents", "steps_to_next_obs"][:, t] == k).all()
    # the loss's target is reward + gamma ** k Q'(s_{t+k}, pi'(s_{t+k})): the same Q' whatever k
    flat = out.reshape(-1).select(*KEYS, ("agents", "steps_to_next_obs"))
    summed = flat["next", "agents", "reward"]
    steps = flat["agents", "steps_to_next_obs"]
    with torch.no_grad():
        q_next = (algo.loss.value_estimator.value_estimate(flat.clone()) - summed) / gamma**steps
        flat["agents", "steps_to_next_obs"] = torch.ones_like(steps)
        q_one = (algo.loss.value_estimator.value_estimate(flat) - summed) / gamma
    assert (steps > 1).any()
    torch.testing.assert_close(q_next, q_one)
