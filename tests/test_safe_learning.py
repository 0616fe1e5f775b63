"""Beyond the paper: the correction penalty and the shield-off evaluation."""

import torch
from tensordict.nn import TensorDictModule
from test_configs import composed

from safe_marl.training import evaluations, penalised


def test_the_penalty_charges_each_agent_its_squared_correction():
    reward = torch.tensor([[[200.0], [230.0]]])  # [B, n, 1]
    correction = torch.tensor([[[0.0], [0.5]]])  # the shield moved agent 1's action by 0.5
    torch.testing.assert_close(
        penalised(reward, correction, 40.0), torch.tensor([[[200.0], [220.0]]])
    )
    torch.testing.assert_close(penalised(reward, correction, 0.0), reward)


def test_shield_off_evaluation_catches_a_policy_that_leans_on_the_shield():
    cfg = composed("+experiment=patrol_cbf", "train.eval_episodes=4", "env.max_steps=40")
    into_the_wall = TensorDictModule(
        lambda p: torch.ones_like(p),
        in_keys=[("agents", "position")],
        out_keys=[("agents", "action")],
    )
    stats, _ = evaluations(cfg, into_the_wall, seed=0)
    assert stats["collision"] == 0 and stats["shield_interventions"] > 0
    assert stats["shield_off_collision"] == 1 and stats["shield_off_violations_wall"] > 0
