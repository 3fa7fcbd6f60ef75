"""The two critics of D3P training (not served): V_Θ(o) for the base policy, V_K(o, X^i, i) for the adaptor."""

from __future__ import annotations

import torch
from torch import nn


def _mlp(sizes: list[int], act: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


class ObsCritic(nn.Module):
    """V_Θ(o_t): the environment-step critic of DPPO (an MLP with Mish, as DPPO's robomimic critic)."""

    def __init__(self, obs_dim: int, hidden: tuple[int, ...] = (256, 256, 256)):
        super().__init__()
        self.net = _mlp([obs_dim, *hidden, 1], nn.Mish)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class AdaptorCritic(nn.Module):
    """V_K(o, X^i, i): the critic of the adaptor's MDP, one step per denoising step."""

    def __init__(self, obs_dim: int, horizon_steps: int, action_dim: int, num_levels: int, hidden: tuple[int, ...] = (128, 128)):
        super().__init__()
        self.num_levels = num_levels
        self.net = _mlp([obs_dim + horizon_steps * action_dim + 1, *hidden, 1], nn.Tanh)

    def forward(self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.Tensor:
        h = torch.cat([obs, x.reshape(x.shape[0], -1), (level.float() / self.num_levels)[:, None]], dim=-1)
        return self.net(h).squeeze(-1)
