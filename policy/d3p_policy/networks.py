"""The base noise-prediction network and the stride adaptor.

``DiffusionMLP`` follows DPPO's robomimic state-based network: a sinusoidal time embedding through a
small MLP, concatenated with the flattened noisy chunk and the observation, then a residual MLP with
Mish activations. ``Adaptor`` is the paper's K_ω: a Gaussian over the stride k given (o, X^i, i).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn


@dataclass(frozen=True)
class NetworkConfig:
    """Shape of the base network. Stored in the checkpoint manifest."""

    obs_dim: int
    action_dim: int
    horizon_steps: int  # Tp
    hidden_dim: int = 512
    num_blocks: int = 1  # residual blocks of two layers each (DPPO's [512, 512, 512] MLP has one)
    time_dim: int = 16
    # A consistency student (d3p_policy.consistency): the network also takes the level its output
    # jumps to, through a second level embedding added to the first layer's output.
    consistency: bool = False

    def __post_init__(self) -> None:
        for name in ("obs_dim", "action_dim", "horizon_steps", "hidden_dim", "num_blocks", "time_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"NetworkConfig.{name} must be >= 1, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)


class SinusoidalEmbedding(nn.Module):
    """Transformer-style sinusoidal embedding of a (B,) tensor of timesteps → (B, dim)."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / (half - 1))
        args = t.float()[:, None] * freqs[None, :]
        return torch.cat([args.sin(), args.cos()], dim=-1)


def time_embedding(dim: int) -> nn.Sequential:
    """A level or timestep → (B, dim): the sinusoidal embedding through a two-layer Mish MLP."""
    return nn.Sequential(SinusoidalEmbedding(dim), nn.Linear(dim, 2 * dim), nn.Mish(), nn.Linear(2 * dim, dim))


class ResidualBlock(nn.Module):
    """x + W2·mish(W1·mish(x)), the pre-activation two-layer block of DPPO's ResidualMLP."""

    def __init__(self, dim: int):
        super().__init__()
        self.l1 = nn.Linear(dim, dim)
        self.l2 = nn.Linear(dim, dim)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.l2(self.act(self.l1(self.act(x))))


class DiffusionMLP(nn.Module):
    """ε_θ(X^t, t, o): predicts the noise in a chunk.

    forward(x (B, Tp, Da), t (B,) int DDPM timesteps, obs (B, obs_dim), target (B,) int levels) →
    eps (B, Tp, Da). ``target``, the level the caller steps to, is read only by a consistency
    student (``NetworkConfig.consistency``), which needs it; the base network ignores it.
    """

    def __init__(self, config: NetworkConfig):
        super().__init__()
        self.config = config
        c = config
        self.time_mlp = time_embedding(c.time_dim)
        in_dim = c.horizon_steps * c.action_dim + c.time_dim + c.obs_dim
        self.inp = nn.Linear(in_dim, c.hidden_dim)
        self.blocks = nn.Sequential(*[ResidualBlock(c.hidden_dim) for _ in range(c.num_blocks)])
        self.out = nn.Sequential(nn.Mish(), nn.Linear(c.hidden_dim, c.horizon_steps * c.action_dim))
        self.target_mlp: nn.Module | None = None
        self.target_in: nn.Linear | None = None
        if c.consistency:
            self.target_mlp = time_embedding(c.time_dim)
            self.target_in = nn.Linear(c.time_dim, c.hidden_dim, bias=False)
            nn.init.zeros_(self.target_in.weight)  # switched off at first: the student starts as its teacher

    def forward(self, x: torch.Tensor, t: torch.Tensor, obs: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
        b = x.shape[0]
        h = self.inp(torch.cat([x.reshape(b, -1), self.time_mlp(t), obs], dim=-1))
        if self.target_in is not None:
            if target is None:
                raise ValueError("a consistency network needs the target level of its jump (forward's target)")
            assert self.target_mlp is not None
            h = h + self.target_in(self.target_mlp(target))
        h = self.blocks(h)
        return self.out(h).reshape(b, self.config.horizon_steps, self.config.action_dim)


@dataclass(frozen=True)
class AdaptorConfig:
    """Shape and initial behaviour of the stride adaptor. Stored in the checkpoint manifest."""

    obs_dim: int
    action_dim: int
    horizon_steps: int
    num_levels: int = 10
    hidden_dims: tuple[int, ...] = field(default=(128, 128))
    init_stride: float = 1.5  # initial mean stride: floor(1.5) = 1, i.e. all N levels (NFE = N)
    init_log_std: float = -1.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden_dims"] = list(self.hidden_dims)
        return d


class Adaptor(nn.Module):
    """K_ω(k | o, X^i, i): a Gaussian over the stride with a state-independent log-std.

    forward(obs (B, obs_dim), x (B, Tp, Da), level (B,) int) → (mean (B,), log_std (B,)).
    The level enters as i / N so the network sees where the chain is.
    """

    def __init__(self, config: AdaptorConfig):
        super().__init__()
        self.config = config
        c = config
        dims = [c.obs_dim + c.horizon_steps * c.action_dim + 1, *c.hidden_dims]
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(a, b), nn.Tanh()]
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(dims[-1], 1)
        self.log_std = nn.Parameter(torch.tensor(float(c.init_log_std)))
        nn.init.zeros_(self.head.weight)
        nn.init.constant_(self.head.bias, c.init_stride)

    def forward(self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = x.shape[0]
        h = torch.cat([obs, x.reshape(b, -1), (level.float() / self.config.num_levels)[:, None]], dim=-1)
        mean = self.head(self.body(h)).squeeze(-1)
        return mean, self.log_std.expand(b)

    def stride_distribution(self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor) -> torch.distributions.Normal:
        """The Gaussian over the stride k for each row: what is sampled and what PPO re-evaluates."""
        mean, log_std = self(obs, x, level)
        return torch.distributions.Normal(mean, log_std.exp())

    def sample_stride(
        self, obs: torch.Tensor, x: torch.Tensor, level: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A stride per row, k ~ N(mean, std) drawn from ``generator``, and its log-likelihood."""
        d = self.stride_distribution(obs, x, level)
        k = d.mean + d.stddev * torch.randn(d.mean.shape, generator=generator).to(d.mean.device)
        return k, d.log_prob(k)


def next_level(level: torch.Tensor, stride: torch.Tensor) -> torch.Tensor:
    """j = max(i − max(⌊k⌋, 1), 0): at least one level of progress per step. (B,) → (B,) int64."""
    step = torch.clamp(torch.floor(stride), min=1).to(torch.int64)
    return torch.clamp(level - step, min=0)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
