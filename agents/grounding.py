"""Grounding: a small supervised set of image -> communication pairs (paper section 3.4).

The speaker is pretrained on the set (up to 5,000 full-batch epochs, early stopping with
patience 50 on the training loss; with 100 examples there is no data to spare for a
validation split), and the same supervised loss is then added to its policy loss at
every MADDPG update (:func:`hook`).

Two losses:
    "mse": mean squared error between the emitted message and the target message
           (prototype and continuous agents: the class's label embedding mapped into the
           channel; one-hot agents: the class's one-hot label);
    "ce":  cross-entropy between the prototype logits (the softmax layer) and the class,
           leaving the token matrix unguided (the human-study models).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
import torch
from pydantic import Field
from torch.nn import functional as F

from agents.config import settings
from agents.maddpg import ExtraLoss
from agents.nets import Actor

log = logging.getLogger(__name__)

LossKind = Literal["mse", "ce"]


@settings
class GroundingConfig:
    """Supervised grounding settings; defaults are the paper's."""

    examples: Annotated[int, Field(ge=1)] = 100
    """Supervised (image, communication) pairs (1,000 in the appendix variant)."""
    max_epochs: Annotated[int, Field(ge=1)] = 5000
    """Upper bound on speaker pretraining epochs (full batch)."""
    patience: Annotated[int, Field(ge=1)] = 50
    """Stop pretraining after this many epochs without a lower loss."""
    lr: Annotated[float, Field(gt=0)] = 0.01
    """Adam learning rate of the pretraining."""
    weight: Annotated[float, Field(ge=0)] = 1.0
    """Weight of the supervised loss when added to the speaker's policy loss."""


@dataclass(frozen=True)
class GroundingSet:
    """Supervised pairs for one speaker."""

    inputs: torch.Tensor
    """(n, 10) image features."""
    classes: torch.Tensor
    """(n,) class index of each image."""
    targets: torch.Tensor
    """(n, c) desired messages ("mse"), or (n, z) one-hot classes ("ce")."""
    loss: LossKind


def make_set(
    features: np.ndarray | torch.Tensor,
    labels: np.ndarray | torch.Tensor,
    allowed: tuple[int, ...],
    class_messages: torch.Tensor,
    examples: int,
    generator: torch.Generator,
    loss: LossKind = "mse",
) -> GroundingSet:
    """Draw ``examples`` images of the allowed classes and pair each with its class message.

    Args:
        features: (n, 10) features; labels: (n,) classes.
        allowed: class indices the pairs may come from (never held-out ones).
        class_messages: (10, c) desired message per class ("mse") — ignored for "ce".
        examples: how many pairs.
        generator: which images are drawn.
    """
    feats = torch.as_tensor(np.asarray(features), dtype=torch.float32)
    labs = torch.as_tensor(np.asarray(labels), dtype=torch.long)
    pool = torch.nonzero(torch.isin(labs, torch.tensor(allowed))).flatten()
    if len(pool) < examples:
        raise ValueError(f"only {len(pool)} images of the allowed classes, need {examples}")
    chosen = pool[torch.randperm(len(pool), generator=generator)[:examples]]
    classes = labs[chosen]
    if loss == "ce":
        targets = F.one_hot(classes, int(class_messages.shape[0])).float()
    else:
        targets = class_messages[classes].float()
    return GroundingSet(feats[chosen], classes, targets, loss)


def supervised_loss(
    actor: Actor, gset: GroundingSet, generator: torch.Generator | None
) -> torch.Tensor:
    """The speaker's supervised loss on the whole set (a scalar tensor)."""
    if gset.loss == "ce":
        logits = actor.policy(gset.inputs, generator).comm_raw  # (n, z)
        if logits is None or logits.shape[1] != gset.targets.shape[1]:
            raise ValueError("cross-entropy grounding needs a speaker with one logit per class")
        return F.cross_entropy(logits, gset.classes)
    message = actor(gset.inputs, generator)[:, : actor.comm_dim]  # (n, c)
    if message.shape != gset.targets.shape:
        raise ValueError(
            f"grounding targets are {tuple(gset.targets.shape)}, the speaker emits "
            f"{tuple(message.shape)}"
        )
    return F.mse_loss(message, gset.targets)


def pretrain(
    actor: Actor, gset: GroundingSet, cfg: GroundingConfig, generator: torch.Generator
) -> dict[str, float]:
    """Fit the speaker to the set with early stopping; keeps the best weights.

    Returns: {"epochs": epochs run, "loss": best training loss}.
    """
    optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.lr)
    best, best_state, since_best, epochs = float("inf"), None, 0, 0
    for epochs in range(1, cfg.max_epochs + 1):  # noqa: B007 - the count is reported
        loss = supervised_loss(actor, gset, generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        value = loss.item()
        if value < best - 1e-6:
            best, since_best = value, 0
            best_state = {k: v.detach().clone() for k, v in actor.state_dict().items()}
        else:
            since_best += 1
            if since_best >= cfg.patience:
                break
    if best_state is not None:
        actor.load_state_dict(best_state)
    log.info("grounding pretraining stopped after %d epochs, loss %.4f", epochs, best)
    return {"epochs": float(epochs), "loss": best}


def hook(gset: GroundingSet, weight: float, speaker: int = 0) -> ExtraLoss:
    """An ``extra_loss`` for :func:`agents.maddpg.train` adding the supervised loss."""

    def extra(index: int, actor: Actor, generator: torch.Generator) -> torch.Tensor | None:
        if index != speaker:
            return None
        return weight * supervised_loss(actor, gset, generator)

    return extra
