"""Beyond the paper: the correction penalty and the shield-off evaluation."""

import torch
from tensordict.nn import TensorDictModule
from test_configs import composed

from safe_marl.algorithms.maddpg import (
    SAFE_SET_KEYS,
    ProjectionLoss,
    make_maddpg,
    projection_distance,
)
from safe_marl.builders import make_env, make_safe_set_rows, make_shield_module
from safe_marl.config import ShieldConfig
from safe_marl.envs import PatrolEnv
from safe_marl.training import evaluations, penalised


def test_the_penalty_charges_each_agent_its_squared_correction():
    reward = torch.tensor([[[200.0], [230.0]]])  # [B, n, 1]
    correction = torch.tensor([[[0.0], [0.5]]])  # the shield moved agent 1's action by 0.5
    torch.testing.assert_close(
        penalised(reward, correction, 40.0), torch.tensor([[[200.0], [220.0]]])
    )
    torch.testing.assert_close(penalised(reward, correction, 0.0), reward)
    torch.testing.assert_close(  # power 1: 40 * 0.5
        penalised(reward, correction, 40.0, power=1.0), torch.tensor([[[200.0], [210.0]]])
    )


def test_shield_off_evaluation_catches_a_policy_that_leans_on_the_shield():
    cfg = composed(
        "+experiment=patrol_cbf",
        "train.eval_episodes=4",
        "env.max_steps=40",
        "shield.compile=false",  # compiling is tested on its own (tests/test_shield.py)
    )
    into_the_wall = TensorDictModule(
        lambda p: torch.ones_like(p),
        in_keys=[("agents", "position")],
        out_keys=[("agents", "action")],
    )
    stats, _ = evaluations(cfg, into_the_wall, seed=0)
    assert stats["collision"] == 0 and stats["shield_interventions"] > 0
    assert stats["shield_off_collision"] == 1 and stats["shield_off_violations_wall"] > 0


def test_the_projection_loss_is_the_squared_distance_with_its_exact_gradient():
    action = torch.tensor([[1.0, 0.0], [0.0, 0.5]], requires_grad=True)
    projected = torch.tensor([[0.5, 0.0], [0.0, 0.5]], requires_grad=True)
    distance = projection_distance(action, projected)
    torch.testing.assert_close(distance, torch.tensor(0.125))  # (0.5^2 + 0) / 2 agents
    distance.backward()
    torch.testing.assert_close(action.grad, torch.tensor([[0.5, 0.0], [0.0, 0.0]]))
    assert projected.grad is None  # the safe action is a target, the QP is not differentiated


def test_the_projection_loss_teaches_the_actor_what_the_shield_lets_through():
    # agents pressed against the +x wall and moving into it, an actor that pushes further in:
    # the projection loss alone, on these states, pulls its actions into the shield's safe set
    torch.manual_seed(0)
    cfg = composed("+experiment=patrol_cbf", "shield.compile=false", "algorithm.compile=false")
    env = make_env(cfg.env, ShieldConfig(enabled=False), 64, 0)
    algo = make_maddpg(env, cfg.algorithm)
    batch = env.reset()
    batch["agents", "position"][..., 0] = 0.8
    batch["agents", "position"][..., 1] = torch.linspace(-0.8, 0.8, 64).unsqueeze(-1)
    batch["agents", "velocity"][..., 0] = 0.5
    with torch.no_grad():
        algo.policy.module[0].module.biases[-1][..., 0] += 3.0  # tanh(3) ~ full thrust along +x
    batch = make_safe_set_rows(cfg.env, cfg.shield)(batch)
    projection = ProjectionLoss(10.0, cfg.env.a_max)

    def distance() -> torch.Tensor:
        action = algo.policy(batch.select(("agents", "observation")))["agents", "action"]
        return projection_distance(action, projection.target(batch, action))

    before = float(distance().detach())
    optimiser = torch.optim.Adam(algo.policy.parameters(), 1e-2)
    for _ in range(100):
        distance().backward()
        optimiser.step()
        optimiser.zero_grad()
    assert before > 0.5 and float(distance()) < 0.05 * before


def _shielded_transitions(cfg, envs: int = 16, steps: int = 5):
    env = make_env(cfg.env, cfg.shield, envs, 0)
    with torch.no_grad():
        batch = env.rollout(steps, break_when_any_done=False).reshape(-1)
    return env, make_safe_set_rows(cfg.env, cfg.shield)(batch)


def test_the_safe_set_a_transition_carries_is_the_one_its_shield_projects_onto():
    # the rows written once per transition: projecting a nominal action onto them gives the
    # shield's safe action for it at that state (actions within the bound, which the shield
    # would first clip to)
    torch.manual_seed(0)
    cfg = composed("+experiment=patrol_cbf", "shield.compile=false")
    _, batch = _shielded_transitions(cfg, steps=20)
    A, b, weight = (batch.get(key) for key in SAFE_SET_KEYS)
    assert A.shape[:-2] == b.shape[:-1] == (len(batch), 2) and A.shape[-1] == 2
    nominal = torch.nn.functional.normalize(torch.randn(len(batch), 2, 2), dim=-1)
    nominal = nominal * torch.rand(len(batch), 2, 1)
    shielded = make_shield_module(cfg.env, cfg.shield)(
        batch.clone().set(("agents", "action"), nominal)
    )
    assert shielded["agents", "shield_intervened"].float().mean() > 0.05  # the rows bind
    projected = ProjectionLoss(10.0, cfg.env.a_max).target(batch, nominal)
    torch.testing.assert_close(projected, shielded["agents", "action"], atol=1e-5, rtol=0)


def test_the_projection_loss_on_a_minibatchs_first_samples():
    # shield.projection_samples: the QP runs on the first samples only; their safe actions are
    # those the whole minibatch's projection gives them, and the update's projection term is
    # the first 8 actions' distance to them
    torch.manual_seed(0)
    cfg = composed("+experiment=patrol_cbf", "shield.compile=false", "algorithm.compile=false")
    env, batch = _shielded_transitions(cfg)
    batch["agents", "velocity"][..., 0] = 1.0  # everyone toward the +x wall: it binds
    batch = make_safe_set_rows(cfg.env, cfg.shield)(batch)
    projection = ProjectionLoss(10.0, cfg.env.a_max, 8)
    algo = make_maddpg(env, cfg.algorithm, projection=projection)
    with torch.no_grad():
        algo.policy.module[0].module.biases[-1][..., 0] += 3.0  # full thrust along +x
        action = algo.policy(batch.select(("agents", "observation")))["agents", "action"]
    first = projection.target(batch, action[:8])
    torch.testing.assert_close(first, projection.target(batch, action)[:8])
    expected = projection_distance(action[:8], first)
    assert expected > 0.01
    losses = algo.update(batch.clone())
    torch.testing.assert_close(losses["loss_projection"], expected)


def test_the_projection_margin_aims_inside_the_shields_safe_set():
    # agents moving toward the +x wall at full thrust: the shield brakes them; the projection
    # loss's target with a margin brakes harder, and the shield lets that target through as is
    cfg = composed(
        "+experiment=patrol_cbf",
        "shield.compile=false",
        "shield.projection_margin=0.02",
        "env.n_obstacles=0",
        "env.obstacle_positions=[]",
    )
    batch = PatrolEnv(num_envs=32, config=cfg.env, seed=0).reset()
    batch["agents", "position"][..., 0] = torch.linspace(0.3, 0.7, 32).unsqueeze(-1)
    batch["agents", "position"][..., 1] = torch.tensor([-0.5, 0.5])
    batch["agents", "velocity"][..., 0] = 0.5
    batch["agents", "action"] = torch.tensor([1.0, 0.0]).expand(32, 2, 2).clone()
    shield = make_shield_module(cfg.env, cfg.shield)
    own = shield(batch.clone())["agents", "action"]
    with_safe_set = make_safe_set_rows(cfg.env, cfg.shield)(batch.clone())
    target = ProjectionLoss(10.0, cfg.env.a_max).target(with_safe_set, batch["agents", "action"])
    braked = (own[..., 0] < 1 - 1e-3) & (own[..., 0] > -1 + 1e-3)  # the row binds, unsaturated
    assert braked.sum() > 10 and (target[..., 0][braked] < own[..., 0][braked] - 1e-3).all()
    through = shield(batch.clone().set(("agents", "action"), target))
    assert not through["agents", "shield_intervened"].any()
