"""A second team trainer: end-to-end gradients through the discrete channel (no critics).

The paper trains reference-game teams with MADDPG (:mod:`agents.maddpg`): each agent
improves against a learned centralised critic. In a two-step game with a shared reward
the critic is not needed — the listener's choice probability is a differentiable
function of the speaker's message, so the expected reward can be maximized directly,
as emergent-communication toolkits (EGG) do for reference games::

    message = sigmoid(gumbel_st(logits(target)) @ T)        # (batch, c); hard one-hot forward
    p = softmax(listener(candidates, message + noise))       # (batch, 2)
    loss_play = -sum_k p_k * R[target class, class of candidate k]

The gradient of ``loss_play`` reaches the speaker's logits through the straight-through
Gumbel-softmax (the soft relaxation's gradient) and ``T`` when it is learnable; a fixed
``T`` (lexicon-setting) stays bit-identical because it is a buffer, not a parameter.

Two supervised terms ground the agents in language, using only the training classes:

* the speaker's grounding loss on the paper's 100 (image, label token) pairs, exactly as
  the MADDPG teams use it (:mod:`agents.grounding`: pretraining with early stopping, then
  the same loss added every step);
* a *listener* grounding loss: the label token of a grounding image's class, plus
  Gaussian noise of std ``listener_sigma``, must pick that image against an image of
  another training class. This is what carries zero-shot understanding: the listener
  learns to read the *geometry* of the semantic token space, not ten memorised codes,
  so the label token of a never-seen class lands on the right side of its decision.

Execution stays decentralised: the speaker sees only the target's features, the
listener only the two candidates and the noisy message, exactly as in
:class:`agents.envs.reference.ReferenceGame`. The resulting team has the same networks as
a MADDPG team, so it saves, loads, evaluates and serves the same way; its config records
``"trainer": "direct"`` and the :class:`DirectConfig` it was trained with.

Held-out classes never reach training: episodes are drawn from the game's training
classes, the grounding pool from the same classes, and the feature scale is the standard
deviation of the training classes' features only.
"""

from __future__ import annotations

import logging
import time
import typing
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Annotated

import numpy as np
import torch
from pydantic import Field
from torch import nn

from agents import config, grounding, listening, methods, team
from agents.envs.reference import ReferenceGame
from agents.listening import GroundingPool, Objective, Pool, choice_loss, draw_episodes, listen
from agents.nets import Actor

log = logging.getLogger(__name__)

TRAINERS: tuple[str, ...] = typing.get_args(team.Trainer)


@config.settings
class DirectConfig:
    """Settings of the direct trainer (not in the paper; the paper's values where they apply).

    The defaults are the best mode found on 6 holdouts (seed 0) and the tuning caption
    split: soft targets from R, the listener loss on every training-class image; 500 steps
    instead of 300 raised Label In from 93.8% to 95.7% on seed 0 of all 24 holdouts.
    """

    steps: Annotated[int, Field(ge=1)] = 500
    """Gradient steps; each plays batch_size fresh self-play episodes."""
    batch_size: Annotated[int, Field(ge=1)] = 1024
    """Episodes per step (the paper's MADDPG batch)."""
    lr: Annotated[float, Field(gt=0)] = 0.003
    """Adam learning rate for both agents."""
    objective: Objective = "soft"
    """"reward": minus the expected reward under R (sum over both candidates of
    p(choice) * R); "ce": cross-entropy on the target; "soft": cross-entropy to targets
    proportional to R's row."""
    play_weight: Annotated[float, Field(ge=0)] = 1.0
    """Weight of the self-play loss (0 trains the listener on language alone)."""
    listener_weight: Annotated[float, Field(ge=0)] = 1.0
    """Weight of the listener grounding loss (0 disables it)."""
    listener_sigma: Annotated[float, Field(ge=0)] = 0.05
    """Std of the noise on label tokens in the listener grounding loss."""
    listener_pool: Pool = "all"
    """Target images of the listener loss: "grounding" = the speaker's grounding pairs
    (the paper's 100 supervised examples); "all" = every image of the training classes."""
    listener_batch: Annotated[int, Field(ge=1)] = 1024
    """Listener grounding trials per step."""
    grounding_weight: Annotated[float, Field(ge=0)] = 1.0
    """Weight of the speaker's supervised grounding loss during training."""
    pretrain: bool = True
    """Pretrain the speaker on the grounding pairs first (the paper's recipe)."""
    sigma_start: Annotated[float, Field(ge=0)] | None = None
    """Noise schedule: channel noise falls linearly from this to the game's sigma over
    the first half of training; None keeps the game's sigma throughout."""
    grad_clip: Annotated[float, Field(gt=0)] = 1.0
    """Gradient-norm clip over both agents."""

    @classmethod
    def from_options(cls, options: Iterable[str] | None) -> DirectConfig:
        """The defaults with ``KEY=VALUE`` overrides (the CLI's ``--direct`` flags).

        Raises ConfigError naming the bad option (an unknown key, a value of the wrong type).
        """
        return config.build(cls, **config.parse_options(cls, options or (), "--direct"))

    def sigma_at(self, step: int, sigma: float) -> float:
        """Channel noise at ``step`` (0-based) when the game's noise is ``sigma``."""
        if self.sigma_start is None:
            return sigma
        fraction = min(1.0, step / max(1.0, self.steps / 2))
        return self.sigma_start + (sigma - self.sigma_start) * fraction


# --- training ------------------------------------------------------------------------------


@dataclass
class FitResult:
    """Per-step figures of :func:`fit`."""

    rewards: list[float]
    """Mean self-play reward (greedy choice under R) of each step's episodes."""
    losses: list[float]
    """Total loss of each step."""


def fit(
    speaker: Actor,
    listener: Actor,
    game: ReferenceGame,
    cfg: DirectConfig,
    generator: torch.Generator,
    gset: grounding.GroundingSet | None = None,
    class_messages: torch.Tensor | None = None,
    pool: GroundingPool | None = None,
) -> FitResult:
    """Train both agents end to end on the game (see the module docstring).

    Args:
        gset: the speaker's grounding pairs (None: no speaker grounding loss).
        class_messages: (10, c) label token of each class for the listener loss.
        pool: targets of the listener loss (None, or no class_messages: no listener loss).
    """
    params = [p for p in (*speaker.parameters(), *listener.parameters()) if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=cfg.lr)
    result = FitResult([], [])
    for step in range(cfg.steps):
        sigma = cfg.sigma_at(step, game.cfg.sigma)
        target, distractor = game.sampler.pairs(cfg.batch_size, generator)  # (batch,) each
        episodes = draw_episodes(game, target, distractor, generator)
        messages = speaker(game.features[target], generator)[:, : speaker.comm_dim]  # (batch, c)
        noisy = messages + sigma * torch.randn(messages.shape, generator=generator)
        logits = listen(listener, game, episodes, noisy)  # (batch, 2)
        loss = cfg.play_weight * choice_loss(logits, episodes.rewards, cfg.objective)
        if gset is not None and cfg.grounding_weight > 0:
            loss = loss + cfg.grounding_weight * grounding.supervised_loss(speaker, gset, generator)
        if pool is not None and class_messages is not None and cfg.listener_weight > 0:
            label = listening.label_loss(
                listener,
                game,
                pool,
                class_messages,
                cfg.listener_batch,
                cfg.listener_sigma,
                cfg.objective,
                generator,
            )
            loss = loss + cfg.listener_weight * label
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        picked = episodes.rewards.gather(1, logits.detach().argmax(dim=1, keepdim=True))
        result.rewards.append(float(picked.mean()))
        result.losses.append(float(loss.detach()))
    return result


def training_scale(features: np.ndarray, labels: np.ndarray, classes: tuple[int, ...]) -> float:
    """The std of the training classes' features (held-out images do not set the scale)."""
    keep = np.isin(np.asarray(labels), np.asarray(classes))
    return float(np.asarray(features, dtype=np.float32)[keep].std())


def train_team_direct(
    cfg: team.TeamConfig,
    features: np.ndarray,
    labels: np.ndarray,
    label_tokens: np.ndarray | None = None,
    direct: DirectConfig | None = None,
) -> team.TrainedTeam:
    """Ground and train one team with the direct trainer; same contract as ``train_team``.

    Args:
        cfg: the team's recipe (method, holdout, seed, sigma, reward, ...). ``episodes``
            and ``updates_per_round`` are MADDPG's and are ignored; ``direct.steps *
            direct.batch_size`` episodes are played instead.
        features: (n, 10) raw training features; labels: (n,) their classes.
        label_tokens: (10, w) label embeddings for methods that read language (loaded
            if None); a width w other than 3 trains a w-dimensional team (in memory only).
        direct: trainer settings (default :class:`DirectConfig`).

    Returns: a TrainedTeam whose team is named ``<method>-direct-<holdout>-s<seed>``.
    """
    direct = direct or DirectConfig()
    started = time.perf_counter()
    scale = training_scale(features, labels, cfg.game.train_classes)
    setup = team.prepare(cfg, features, labels, label_tokens, feature_scale=scale)
    pre = {"epochs": 0.0, "loss": float("nan")}
    if direct.pretrain:
        pre = grounding.pretrain(
            setup.speaker, setup.grounding_set, cfg.grounding_config, setup.generator
        )
    pool, messages = listener_grounding(cfg, setup, direct)
    fitted = fit(
        setup.speaker,
        setup.listener,
        setup.game,
        direct,
        setup.generator,
        setup.grounding_set,
        messages,
        pool,
    )
    trained = team.trained_team(setup, cfg, "direct", direct)
    wall = time.perf_counter() - started
    final = float(np.mean(fitted.rewards[-max(1, len(fitted.rewards) // 10) :]))
    log.info("%s: direct training %.1f s, final reward %.3f", trained.id, wall, final)
    return team.TrainedTeam(trained, final, pre, wall, fitted.rewards)


def listener_grounding(
    cfg: team.TeamConfig, setup: team.Setup, direct: DirectConfig
) -> tuple[GroundingPool | None, torch.Tensor | None]:
    """The listener loss's target pool and (10, c) label messages, or (None, None)."""
    if not methods.METHODS[cfg.method].grounds_listener or direct.listener_weight == 0:
        return None, None
    pool = listening.pool_of(setup.game, setup.grounding_set.inputs, direct.listener_pool)
    return pool, setup.class_messages.float()


def train(
    cfg: team.TeamConfig,
    features: np.ndarray,
    labels: np.ndarray,
    label_tokens: np.ndarray | None = None,
    trainer: str = "maddpg",
    direct: DirectConfig | None = None,
) -> team.TrainedTeam:
    """Train a team with the named trainer ("maddpg" or "direct"): the CLI's entry point."""
    if trainer not in TRAINERS:
        raise ValueError(f"unknown trainer {trainer!r}; expected one of {', '.join(TRAINERS)}")
    if trainer == "maddpg":
        return team.train_team(cfg, features, labels, label_tokens)
    return train_team_direct(cfg, features, labels, label_tokens, direct)
