"""The paper's agent networks: a 3-layer ReLU MLP base (width 64) with two-layer heads.

An :class:`Actor` is one agent's decentralised policy: its base feeds a two-layer
communication network whose output goes through a channel head (:mod:`agents.comm`) and
a two-layer action network (Gumbel-softmax one-hot for discrete actions, tanh for
continuous ones). A :class:`Critic` is MADDPG's centralised Q-function.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from agents import comm
from agents.envs.base import ActionKind

HIDDEN = 64


def mlp(in_dim: int, out_dim: int, hidden: int = HIDDEN, layers: int = 3) -> nn.Sequential:
    """``layers`` Linear+ReLU blocks of width ``hidden`` followed by a linear output."""
    blocks: list[nn.Module] = []
    width = in_dim
    for _ in range(layers):
        blocks += [nn.Linear(width, hidden), nn.ReLU()]
        width = hidden
    blocks.append(nn.Linear(width, out_dim))
    return nn.Sequential(*blocks)


def base(in_dim: int, hidden: int = HIDDEN) -> nn.Sequential:
    """The policy base: three Linear+ReLU layers, (batch, in_dim) -> (batch, hidden)."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
    )


def two_layer_head(hidden: int, out_dim: int) -> nn.Sequential:
    """(batch, hidden) -> (batch, out_dim) through one hidden ReLU layer."""
    return nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


class PolicyOutput(NamedTuple):
    """One forward pass of an actor."""

    action: torch.Tensor
    """(batch, comm_dim + action_dim): message followed by environment action."""
    comm_raw: torch.Tensor | None
    """(batch, head.in_dim) pre-channel outputs (the prototype logits), or None."""
    action_raw: torch.Tensor | None
    """(batch, action_dim) pre-activation action outputs, or None."""


class Actor(nn.Module):
    """A decentralised policy: observation -> message and action.

    Args:
        obs_dim: observation width.
        head: the communication channel, or None for an agent that does not speak.
        action_dim: environment action width (0 for none).
        action_kind: "discrete" (one-hot over action_dim), "continuous" (tanh) or "none".
        temperature: Gumbel-softmax temperature for discrete actions.
        hidden: width of every hidden layer (the paper's 64).
        norm_in: batch-normalize the observations first, as maddpg-pytorch's MLPNetwork
            does by default (``norm_in=True``); batch statistics while training, running
            ones in ``eval()`` mode.
    """

    def __init__(
        self,
        obs_dim: int,
        head: nn.Module | None,
        action_dim: int = 0,
        action_kind: ActionKind = "none",
        temperature: float = 1.0,
        hidden: int = HIDDEN,
        norm_in: bool = False,
    ) -> None:
        super().__init__()
        if obs_dim < 1:
            raise ValueError(f"obs_dim must be >= 1, got {obs_dim}")
        if (action_dim > 0) != (action_kind != "none"):
            raise ValueError(f"action_kind {action_kind!r} does not fit action_dim {action_dim}")
        if head is None and action_dim == 0:
            raise ValueError("an actor must speak, act, or both")
        self.obs_dim, self.action_dim, self.action_kind = obs_dim, action_dim, action_kind
        self.temperature = temperature
        self.norm_in = nn.BatchNorm1d(obs_dim) if norm_in else None
        self.base = base(obs_dim, hidden)
        self.head = head
        self.comm_dim: int = getattr(head, "out_dim", 0)
        comm_in: int = getattr(head, "in_dim", 0)
        self.comm_net = two_layer_head(hidden, comm_in) if head is not None else None
        self.action_net = two_layer_head(hidden, action_dim) if action_dim else None

    def policy(
        self, obs: torch.Tensor, generator: torch.Generator | None = None, greedy: bool = False
    ) -> PolicyOutput:
        """(batch, obs_dim) -> message and action, with the raw outputs behind them."""
        if obs.dim() != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(
                f"observations must be (batch, {self.obs_dim}), got {tuple(obs.shape)}"
            )
        hidden = self.base(obs if self.norm_in is None else self.norm_in(obs))  # (batch, hidden)
        parts, comm_raw, action_raw = [], None, None
        if self.head is not None and self.comm_net is not None:
            comm_raw = self.comm_net(hidden)  # (batch, head.in_dim)
            parts.append(self.head(comm_raw, generator, greedy))  # (batch, c)
        if self.action_net is not None:
            action_raw = self.action_net(hidden)  # (batch, action_dim)
            if self.action_kind == "discrete":
                parts.append(comm.gumbel_softmax(action_raw, self.temperature, generator, greedy))
            else:
                parts.append(torch.tanh(action_raw))
        return PolicyOutput(torch.cat(parts, dim=-1), comm_raw, action_raw)

    def forward(
        self, obs: torch.Tensor, generator: torch.Generator | None = None, greedy: bool = False
    ) -> torch.Tensor:
        """(batch, obs_dim) -> (batch, comm_dim + action_dim)."""
        return self.policy(obs, generator, greedy).action


class Critic(nn.Module):
    """Centralised Q(all observations, all actions) -> (batch,); ``norm_in`` as the Actor's."""

    def __init__(self, in_dim: int, hidden: int = HIDDEN, norm_in: bool = False) -> None:
        super().__init__()
        self.norm_in = nn.BatchNorm1d(in_dim) if norm_in else None
        self.net = mlp(in_dim, 1, hidden, layers=3)

    def forward(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(batch, sum obs_dim), (batch, sum action_dim) -> (batch,)."""
        joint = torch.cat([observations, actions], dim=-1)
        return self.net(joint if self.norm_in is None else self.norm_in(joint)).squeeze(-1)
