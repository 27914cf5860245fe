"""Does a trained team use its channel? Its return when some agents' messages are shuffled.

A message is worth to a team what the team loses when that message reaches the others
from another episode instead of its own: the listener still hears a message the speaker
could have sent, so the words stay in the language, but what they tell no longer fits
the episode. Comparing against the silent oracle floor mixes in how well a team steers;
this measures the channel alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from agents import maddpg, nets
from agents.envs.base import AgentSpec, Env


class ShuffledMessages:
    """``env``, except that the messages of the agents in ``senders`` come from another
    episode of the batch (episode i hears what the speaker of episode i + 1 sent, every step).

    Episodes of a batch are drawn independently, so the neighbour's message is one the
    same speaker sends about an unrelated target.
    """

    def __init__(self, env: Env, senders: Sequence[int]) -> None:
        unknown = [i for i in senders if not 0 <= i < len(env.agents)]
        if unknown:
            raise ValueError(f"senders {unknown} are not agents of this env ({len(env.agents)})")
        self.env, self.senders = env, tuple(senders)
        self.agents: tuple[AgentSpec, ...] = env.agents
        self.horizon: int = env.horizon

    def reset(self, batch: int, generator: torch.Generator) -> list[torch.Tensor]:
        return self.env.reset(batch, generator)

    def step(self, actions: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor, bool]:
        shuffled = list(actions)
        for i in self.senders:
            c = self.agents[i].comm_dim
            action = actions[i]
            shuffled[i] = torch.cat([action[:, :c].roll(-1, dims=0), action[:, c:]], dim=-1)
        return self.env.step(shuffled)


@dataclass(frozen=True)
class ChannelValue:
    """A team's evaluation return as it plays, and with each speaker's messages shuffled."""

    reward: float
    shuffled: dict[str, float]
    """Speaking agent's role name -> the return with its messages shuffled."""

    def loss(self, role: str) -> float:
        """What shuffling ``role``'s messages costs the team (0: the team ignores them)."""
        return self.reward - self.shuffled[role]


def channel_value(env: Env, actors: Sequence[nets.Actor], episodes: int, seed: int) -> ChannelValue:
    """Greedy evaluation returns (as ``training.evaluate`` plays them) of the team as it is
    and with each speaking agent's messages shuffled; every run sees the same episodes."""

    def mean_return(world: Env) -> float:
        returns = maddpg.rollout(
            world, actors, episodes, torch.Generator().manual_seed(seed), greedy=True
        )
        return float(returns.mean())

    speakers = [i for i, spec in enumerate(env.agents) if spec.comm_dim]
    return ChannelValue(
        mean_return(env),
        {env.agents[i].name: mean_return(ShuffledMessages(env, [i])) for i in speakers},
    )
