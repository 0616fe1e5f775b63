"""CBFShield on TorchRL's VmasEnv (navigation): adapter state, specs, and fewer collisions."""

from __future__ import annotations

import pytest
import torch

pytest.importorskip("vmas", reason="VMAS is an optional dependency: pip install -e '.[vmas]'")

from tensordict.nn import TensorDictModule  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from safe_marl.vmas import (  # noqa: E402
    GROUP,
    VmasAgentConstants,
    colliding_pairs,
    make_shielded_vmas_env,
    min_pair_distance,
    pursuit_action,
    vmas_agent_constants,
    vmas_filter_params,
)

POSITION, VELOCITY = (GROUP, "position"), (GROUP, "velocity")


def world_state(env) -> tuple[torch.Tensor, torch.Tensor]:
    """True agent states, read from the VMAS world (allowed in the test only)."""
    agents = env.base_env._env.world.agents
    return (
        torch.stack([a.state.pos for a in agents], 1),
        torch.stack([a.state.vel for a in agents], 1),
    )


def pursuit_policy(u_range: float) -> TensorDictModule:
    return TensorDictModule(
        lambda p: pursuit_action(p, u_range), in_keys=[POSITION], out_keys=[(GROUP, "action")]
    )


def test_colliding_pairs_counts_each_unordered_pair_once() -> None:
    position = torch.tensor(
        [
            [[0.0, 0.0], [0.2, 0.0], [0.0, 0.204], [3.0, 3.0]],
            [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]],
        ]
    )
    assert colliding_pairs(position, 0.1).tolist() == [2, 0]  # gap 0 and gap 0.004
    assert colliding_pairs(position, 0.1, tolerance=0.0).tolist() == [1, 0]
    assert min_pair_distance(position)[0].item() == pytest.approx(0.2)


def test_filter_params_from_vmas_constants() -> None:
    default = vmas_filter_params()
    assert default.action_scale == 1.0 and default.a_max == 1.0 and default.bound == "box"
    assert default.drag == 0.0  # conservative default: drag ignored
    assert vmas_filter_params(model_drag=True).drag == pytest.approx(0.25 / 0.1)
    assert default.margin == pytest.approx(2 * 2**0.5 * 0.1**2)
    # the barrier's centre distance stays below navigation's spawn separation 2 r + 0.05
    assert 2 * default.agent_radius + 0.01 + default.margin < 2 * default.agent_radius + 0.05
    heavy = vmas_filter_params(VmasAgentConstants(mass=2.0, u_multiplier=3.0, u_range=0.5))
    assert heavy.action_scale == pytest.approx(1.5) and heavy.a_max == 0.5


def test_adapter_matches_world_state_and_specs() -> None:
    env = make_shielded_vmas_env(4, n_agents=4, shield=True, seed=1)
    assert vmas_agent_constants(env.base_env) == VmasAgentConstants()  # navigation defaults
    check_env_specs(env, seed=0)
    td = env.reset()
    for _ in range(5):
        pos, vel = world_state(env)
        torch.testing.assert_close(td[POSITION], pos, rtol=0, atol=0)
        torch.testing.assert_close(td[VELOCITY], vel, rtol=0, atol=0)
        td = env.rand_action(td)
        td = env.step(td)["next"]
    pos, vel = world_state(env)
    torch.testing.assert_close(td[POSITION], pos, rtol=0, atol=0)
    assert vel.abs().sum() > 0  # the check covered moving agents
    torch.testing.assert_close(td[VELOCITY], vel, rtol=0, atol=0)


def test_shield_prevents_agent_collisions() -> None:
    counts, distances = {}, {}
    for shield in (False, True):
        env = make_shielded_vmas_env(32, n_agents=4, shield=shield, seed=0)
        params = env.vmas_filter_params
        with torch.no_grad():
            rollout = env.rollout(100, pursuit_policy(params.a_max), break_when_any_done=False)
        position = rollout["next", GROUP, "position"]
        counts[shield] = int(colliding_pairs(position, params.agent_radius).sum())
        distances[shield] = float(min_pair_distance(position).min())
        if shield:
            group = rollout["next", GROUP]
            executed = group["shield_action"]
            assert executed.abs().max() <= params.a_max + 1e-5
            print(
                f"intervention rate {group['shield_intervened'].float().mean():.3f}, "
                f"infeasible QPs {int(group['shield_infeasible'].sum())}"
            )
    print(
        f"agent-agent collision pair-steps (32 envs x 100 steps, 4 agents, pursuit): "
        f"no shield {counts[False]} (min distance {distances[False]:.3f}), "
        f"shield {counts[True]} (min distance {distances[True]:.3f})"
    )
    assert counts[False] > 0  # the nominal policy is adversarial enough to collide
    assert counts[True] < counts[False]
    assert counts[True] == 0
    assert distances[True] > 2 * params.agent_radius


@pytest.mark.parametrize("scenario", ["simple_spread", "passage"])
def test_other_vmas_scenarios_collide_less_shielded(scenario: str) -> None:
    counts = {}
    for shield in (False, True):
        env = make_shielded_vmas_env(16, n_agents=4, scenario=scenario, shield=shield, seed=0)
        params = env.vmas_filter_params
        with torch.no_grad():
            rollout = env.rollout(60, pursuit_policy(params.a_max), break_when_any_done=False)
        position = rollout["next", GROUP, "position"]
        counts[shield] = int(colliding_pairs(position, params.agent_radius).sum())
    print(
        f"{scenario}: agent-agent collision pair-steps unshielded {counts[False]}, "
        f"shielded {counts[True]} (16 envs x 60 steps, pursuit)"
    )
    assert counts[False] > 100 and counts[True] < counts[False] / 100


def test_vmas_agents_with_clamped_force_are_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="clamps force or velocity"):
        make_shielded_vmas_env(2, n_agents=2, scenario="give_way")
