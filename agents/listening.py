"""The listener's supervised loss: a class's label message must pick an image of that class.

Shared by both trainers. The direct trainer (:mod:`agents.direct`) adds it at every step;
MADDPG teams (:mod:`agents.team`) add it to the listener's policy loss through
:func:`hook`, on the paper's 100 grounding pairs: the pairs that teach the speaker which
token an image calls for also teach the listener which image a token calls for (the
paper interleaves the supervised data with self-play "in training agents").

Targets come from the training classes only; held-out images never reach this loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch.nn import functional as F

from agents import data
from agents.envs.reference import ReferenceGame, listener_observation
from agents.maddpg import ExtraLoss
from agents.nets import Actor

Objective = Literal["reward", "ce", "soft"]
Pool = Literal["grounding", "all"]
"""Targets of the listener loss: the speaker's grounding images, or every training image."""


def choice_loss(logits: torch.Tensor, rewards: torch.Tensor, objective: Objective) -> torch.Tensor:
    """The listener's loss for (batch, 2) choice logits and (batch, 2) rewards of each pick.

    ``rewards[b, k]`` is ``R[target class, class of candidate k]``; the target's entry is 1.
    """
    if objective == "reward":
        return -(torch.softmax(logits, dim=-1) * rewards).sum(dim=-1).mean()
    if objective == "soft":
        targets = rewards / rewards.sum(dim=-1, keepdim=True)  # (batch, 2)
    else:
        targets = (rewards == rewards.max(dim=-1, keepdim=True).values).float()
    return -(targets * F.log_softmax(logits, dim=-1)).sum(dim=-1).mean()


@dataclass(frozen=True)
class Episodes:
    """A batch of reference-game trials, as rows of the game's (scaled) features."""

    target: torch.Tensor  # (batch,) image rows
    slots: torch.Tensor  # (batch, 2) image rows in the order the listener sees them
    rewards: torch.Tensor  # (batch, 2) R[target class, class in slot k]


def draw_episodes(
    game: ReferenceGame, target: torch.Tensor, distractor: torch.Tensor, generator: torch.Generator
) -> Episodes:
    """Shuffle (batch,) target and distractor rows into slots and score each slot."""
    slot = torch.randint(2, target.shape, generator=generator)  # (batch,) where the target is
    first = torch.where(slot == 0, target, distractor)
    second = torch.where(slot == 0, distractor, target)
    slots = torch.stack([first, second], dim=1)  # (batch, 2)
    rewards = game.rewards[game.labels[target][:, None], game.labels[slots]]  # (batch, 2)
    return Episodes(target, slots, rewards)


def listen(
    listener: Actor, game: ReferenceGame, episodes: Episodes, messages: torch.Tensor
) -> torch.Tensor:
    """(batch, c) received messages -> (batch, 2) choice logits of the listener."""
    obs = listener_observation(game.features[episodes.slots], messages)  # (batch, 2*10+c+1)
    logits = listener.policy(obs).action_raw
    assert logits is not None  # the listener acts
    return logits


class GroundingPool:
    """Targets for the listener grounding loss: images of training classes with a label.

    Args:
        game: the reference game (its sampler draws distractors of other training classes).
        rows: (n,) image rows that may be targets; all from the game's training classes.
    """

    def __init__(self, game: ReferenceGame, rows: torch.Tensor) -> None:
        classes = set(game.labels[rows].tolist())
        if not classes <= set(game.classes):
            raise ValueError("grounding targets must come from the training classes")
        self.game, self.rows = game, rows
        self.class_row = torch.full((len(data.CLASSES),), -1, dtype=torch.long)
        self.class_row[torch.tensor(game.classes)] = torch.arange(len(game.classes))

    def draw(self, n: int, generator: torch.Generator) -> Episodes:
        """``n`` trials: a pool target and an image of another training class."""
        target = self.rows[torch.randint(len(self.rows), (n,), generator=generator)]
        row = self.class_row[self.game.labels[target]]  # (n,) sampler row of the class
        offset = torch.randint(1, len(self.game.classes), (n,), generator=generator)
        distractor = self.game.sampler.image((row + offset) % len(self.game.classes), generator)
        return draw_episodes(self.game, target, distractor, generator)


def training_rows(game: ReferenceGame) -> torch.Tensor:
    """(n,) row index of every image of the game's training classes."""
    return torch.nonzero(torch.isin(game.labels, torch.tensor(game.classes))).flatten()


def rows_of(game: ReferenceGame, inputs: torch.Tensor) -> torch.Tensor:
    """(n,) row index in the game's features of each of the (n, 10) grounding inputs."""
    rows = training_rows(game)
    distance = torch.cdist(inputs, game.features[rows])  # (n, training images)
    return rows[distance.argmin(dim=1)]


def pool_of(game: ReferenceGame, grounding_inputs: torch.Tensor, pool: Pool) -> GroundingPool:
    """The listener loss's targets: the rows of the (n, 10) grounding inputs, or all
    training images."""
    rows = training_rows(game) if pool == "all" else rows_of(game, grounding_inputs)
    return GroundingPool(game, rows)


def label_loss(
    listener: Actor,
    game: ReferenceGame,
    pool: GroundingPool,
    class_messages: torch.Tensor,
    batch: int,
    sigma: float,
    objective: Objective,
    generator: torch.Generator,
) -> torch.Tensor:
    """The choice loss of ``batch`` pool trials whose message is the target class's label
    message (``class_messages``, (10, c)) plus Gaussian noise of std ``sigma``."""
    trials = pool.draw(batch, generator)
    heard = class_messages[game.labels[trials.target]]  # (batch, c)
    heard = heard + sigma * torch.randn(heard.shape, generator=generator)
    return choice_loss(listen(listener, game, trials, heard), trials.rewards, objective)


def hook(
    game: ReferenceGame,
    pool: GroundingPool,
    class_messages: torch.Tensor,
    weight: float,
    batch: int = 1024,
    listener: int = 1,
) -> ExtraLoss:
    """An ``extra_loss`` for :func:`agents.maddpg.train`: ``weight`` times the soft
    :func:`label_loss` of ``batch`` trials, the label messages sent through the game's
    noisy channel (std ``game.cfg.sigma``)."""

    def extra(index: int, actor: Actor, generator: torch.Generator) -> torch.Tensor | None:
        if index != listener:
            return None
        sigma = game.cfg.sigma
        return weight * label_loss(
            actor, game, pool, class_messages, batch, sigma, "soft", generator
        )

    return extra
