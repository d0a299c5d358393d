"""MLP networks of the flat-observation agents (GCIQL, HIQL), as in the reference.

All take flat vectors: the observation and the goal are flattened and concatenated, [s ; g] (and
[s ; g ; a] for Q). Four hidden layers of 512 with GELU; the value networks put a LayerNorm *after*
each activation, the actors none. PyTorch's default initialisation.
"""

from __future__ import annotations

import torch
from torch import nn

HIDDEN = 512
DEPTH = 4


class Float32Linear(nn.Linear):
    """An output layer that always computes in float32, also inside a bfloat16 autocast region
    (values of about -100 need more than bfloat16's 8 mantissa bits)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.autocast(x.device.type, enabled=False):
            return super().forward(x.float())


def mlp(
    in_dim: int, out_dim: int, layer_norm: bool, hidden: int = HIDDEN, depth: int = DEPTH
) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(depth):
        layers += [nn.Linear(width, hidden), nn.GELU()]
        if layer_norm:
            layers.append(nn.LayerNorm(hidden))
        width = hidden
    layers.append(Float32Linear(width, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy a = tanh(f([s ; g])) in [-1, 1]^A."""

    def __init__(
        self, obs_dim: int, goal_dim: int, action_dim: int, hidden: int = HIDDEN, depth: int = DEPTH
    ):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim, action_dim, layer_norm=False, hidden=hidden, depth=depth)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(torch.cat([obs, goal], dim=-1)))


class GoalActor(nn.Module):
    """HIQL's high level: a deterministic subgoal (a normalised observation) ĝ = f([s ; g])."""

    def __init__(self, obs_dim: int, goal_dim: int, hidden: int = HIDDEN, depth: int = DEPTH):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim, obs_dim, layer_norm=False, hidden=hidden, depth=depth)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, goal], dim=-1))


class ValueNet(nn.Module):
    """V(s, g)."""

    def __init__(self, obs_dim: int, goal_dim: int, hidden: int = HIDDEN, depth: int = DEPTH):
        super().__init__()
        self.net = mlp(obs_dim + goal_dim, 1, layer_norm=True, hidden=hidden, depth=depth)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, goal], dim=-1)).squeeze(-1)


class TwinQ(nn.Module):
    """Two independent critics Q_k(s, a, g), k = 1, 2; ``forward`` returns both, shape (2, B)."""

    def __init__(
        self, obs_dim: int, goal_dim: int, action_dim: int, hidden: int = HIDDEN, depth: int = DEPTH
    ):
        super().__init__()
        self.critics = nn.ModuleList(
            mlp(obs_dim + goal_dim + action_dim, 1, layer_norm=True, hidden=hidden, depth=depth)
            for _ in range(2)
        )

    def forward(self, obs: torch.Tensor, action: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, goal, action], dim=-1)
        return torch.stack([critic(x).squeeze(-1) for critic in self.critics])

    def q1(self, obs: torch.Tensor, action: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.critics[0](torch.cat([obs, goal, action], dim=-1)).squeeze(-1)


class _FlatEntityNet(nn.Module):
    """Entity arrays (B, M, F) flattened to (B, M * F) for a flat network inside an entity-centric agent
    (the diagnosis switches ``EITConfig.actor`` and ``EITConfig.value_networks``), so it takes
    only the M it was built for."""

    def __init__(self, entities: int, feature_dim: int):
        super().__init__()
        self.entities, self.feature_dim = entities, feature_dim

    def flatten(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if obs.shape[1:] != (self.entities, self.feature_dim) or goal.shape[1:] != obs.shape[1:]:
            raise ValueError(
                f"a flat network built for {self.entities} entities got observations {tuple(obs.shape)} "
                f"and goals {tuple(goal.shape)}; an 'mlp' switch ties the agent to its training entity count"
            )
        return obs.flatten(1), goal.flatten(1)


class FlatEntityActor(_FlatEntityNet):
    """``Actor`` on flattened entity arrays (``EITConfig.actor = "mlp"``)."""

    def __init__(self, entities: int, feature_dim: int, action_dim: int, hidden: int, depth: int):
        super().__init__(entities, feature_dim)
        dim = entities * feature_dim
        self.actor = Actor(dim, dim, action_dim, hidden=hidden, depth=depth)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.actor(*self.flatten(obs, goal))


class FlatEntityValue(_FlatEntityNet):
    """``ValueNet`` on flattened entity arrays (``EITConfig.value_networks`` mlp or mlp_v)."""

    def __init__(self, entities: int, feature_dim: int, hidden: int, depth: int):
        super().__init__(entities, feature_dim)
        dim = entities * feature_dim
        self.value = ValueNet(dim, dim, hidden=hidden, depth=depth)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        return self.value(*self.flatten(obs, goal))


class FlatEntityTwinQ(_FlatEntityNet):
    """``TwinQ`` on flattened entity arrays (``EITConfig.value_networks`` mlp or mlp_q)."""

    def __init__(self, entities: int, feature_dim: int, action_dim: int, hidden: int, depth: int):
        super().__init__(entities, feature_dim)
        dim = entities * feature_dim
        self.twin_q = TwinQ(dim, dim, action_dim, hidden=hidden, depth=depth)

    def forward(self, obs: torch.Tensor, action: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        obs, goal = self.flatten(obs, goal)
        return self.twin_q(obs, action, goal)

    def q1(self, obs: torch.Tensor, action: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        obs, goal = self.flatten(obs, goal)
        return self.twin_q.q1(obs, action, goal)
