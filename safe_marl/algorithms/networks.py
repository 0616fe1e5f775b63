"""Per-agent MLPs as batched matrix products.

TorchRL's ``MultiAgentMLP`` runs one ``nn.Sequential`` per agent under ``vmap`` over a
``TensorDictParams``; ``torch.compile`` breaks its graph at every parameter swap of a loss's
target networks, so a compiled update cannot fuse it. :class:`BatchedMLP` computes the same
networks (same layers, activations and initialisation) with ``baddbmm`` on stacked weights,
ordinary parameters that ``DDPGLoss`` swaps and compiles like any module's.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class BatchedMLP(nn.Module):
    """``n_agents`` MLPs ``in_features -> hidden x depth -> out_features`` evaluated at once.

    Input ``[*B, n_agents, in]`` (``centralised=False``: agent ``i``'s network reads row ``i``)
    or ``[*B, n_agents, in_per_agent]`` flattened to every agent's network
    (``centralised=True``: each network reads all agents, ``in = n_agents * in_per_agent``).
    Output ``[*B, n_agents, out_features]``. Each layer is initialised like ``nn.Linear``
    (uniform in ``+-1/sqrt(fan_in)``), agent by agent.
    """

    def __init__(
        self,
        n_agents: int,
        in_features: int,
        out_features: int,
        hidden: int,
        depth: int,
        centralised: bool,
        activation: type[nn.Module] = nn.Tanh,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        self.n_agents, self.centralised = n_agents, centralised
        sizes = [in_features * (n_agents if centralised else 1), *[hidden] * depth, out_features]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(
                    torch.empty(n_agents, fan_in, fan_out, device=device).uniform_(-bound, bound)
                )
            )
            self.biases.append(
                nn.Parameter(
                    torch.empty(n_agents, 1, fan_out, device=device).uniform_(-bound, bound)
                )
            )
        self.activation = activation()

    def forward(self, *inputs: Tensor) -> Tensor:
        x = torch.cat(inputs, -1) if len(inputs) > 1 else inputs[0]
        batch = x.shape[:-2]
        if self.centralised:  # every agent's network reads every agent
            x = x.reshape(1, -1, x.shape[-2] * x.shape[-1]).expand(self.n_agents, -1, -1)
        else:
            x = x.reshape(-1, self.n_agents, x.shape[-1]).transpose(0, 1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = self.activation(x)
        return x.transpose(0, 1).reshape(*batch, self.n_agents, x.shape[-1])
