"""The one small environment interface that every game implements and MADDPG trains on.

Environments are cooperative and vectorised: one call steps ``batch`` independent
episodes at once. Each agent's action is one tensor ``(batch, comm_dim + action_dim)``:
its message (what the channel carries to the others) followed by its environment
action. The environment, not the agent, adds channel noise to messages it delivers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import torch

ActionKind = Literal["discrete", "continuous", "none"]


@dataclass(frozen=True)
class AgentSpec:
    """What one agent observes and emits."""

    name: str
    """A readable role name, e.g. "speaker" or "listener"."""
    obs_dim: int
    """Size of the observation vector."""
    comm_dim: int
    """Size of the message this agent sends (0 if it does not speak)."""
    action_dim: int
    """Size of its environment action (0 if it does not act)."""
    action_kind: ActionKind
    """"discrete": a one-hot choice over action_dim; "continuous": in (-1, 1); "none"."""

    @property
    def total_action_dim(self) -> int:
        return self.comm_dim + self.action_dim


class Env(Protocol):
    """A cooperative multi-agent environment, vectorised over episodes."""

    agents: tuple[AgentSpec, ...]
    horizon: int

    def reset(self, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
        """Start ``batch`` episodes. Returns one observation (batch, obs_dim) per agent."""
        ...

    def step(self, actions: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor, bool]:
        """Apply one action (batch, total_action_dim) per agent.

        Returns: next observations, the shared reward (batch,), and whether the
        episodes ended (all episodes in a batch share one horizon).
        """
        ...


def check_env(env: Env, batch: int = 4, seed: int = 0) -> None:
    """Run one random episode and check every shape; raises AssertionError on a mismatch."""
    generator = torch.Generator().manual_seed(seed)
    observations = env.reset(batch, generator)
    assert len(observations) == len(env.agents), "one observation per agent"
    done = False
    steps = 0
    while not done:
        for obs, spec in zip(observations, env.agents):
            assert obs.shape == (batch, spec.obs_dim), f"{spec.name}: obs {tuple(obs.shape)}"
            assert torch.isfinite(obs).all(), f"{spec.name}: non-finite observation"
        actions = [
            torch.rand(batch, spec.total_action_dim, generator=generator) for spec in env.agents
        ]
        observations, reward, done = env.step(actions)
        assert reward.shape == (batch,), f"reward must be (batch,), got {tuple(reward.shape)}"
        steps += 1
        assert steps <= env.horizon, "episode ran past its horizon"
    assert steps == env.horizon, f"episode ended after {steps} steps, horizon is {env.horizon}"
