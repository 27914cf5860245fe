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
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from agents import comm, grounding, listening, team
from agents.envs.reference import ReferenceGame
from agents.listening import GroundingPool, Objective, choice_loss, draw_episodes, listen
from agents.nets import Actor

log = logging.getLogger(__name__)

TRAINERS: tuple[str, ...] = ("maddpg", "direct")
Pool = Literal["grounding", "all"]


@dataclass(frozen=True)
class DirectConfig:
    """Settings of the direct trainer (not in the paper; the paper's values where they apply).

    The defaults are the best mode found on 6 holdouts (seed 0) and the tuning caption
    split: soft targets from R, the listener loss on every training-class image; 500 steps
    instead of 300 raised Label In from 93.8% to 95.7% on seed 0 of all 24 holdouts.
    """

    steps: int = 500
    """Gradient steps; each plays ``batch_size`` fresh self-play episodes."""
    batch_size: int = 1024
    """Episodes per step (the paper's MADDPG batch)."""
    lr: float = 0.003
    """Adam learning rate for both agents."""
    objective: Objective = "soft"
    """"reward": minus the expected reward under R (sum over both candidates of
    p(choice) * R); "ce": cross-entropy on the target; "soft": cross-entropy to targets
    proportional to R's row."""
    play_weight: float = 1.0
    """Weight of the self-play loss (0 trains the listener on language alone)."""
    listener_weight: float = 1.0
    """Weight of the listener grounding loss (0 disables it)."""
    listener_sigma: float = 0.05
    """Std of the noise on label tokens in the listener grounding loss."""
    listener_pool: Pool = "all"
    """Target images of the listener loss: "grounding" = the speaker's grounding pairs
    (the paper's 100 supervised examples); "all" = every image of the training classes."""
    listener_batch: int = 1024
    """Listener grounding trials per step."""
    grounding_weight: float = 1.0
    """Weight of the speaker's supervised grounding loss during training."""
    pretrain: bool = True
    """Pretrain the speaker on the grounding pairs first (the paper's recipe)."""
    sigma_start: float | None = None
    """Noise schedule: channel noise falls linearly from this to the game's sigma over
    the first half of training; None keeps the game's sigma throughout."""
    grad_clip: float = 1.0
    """Gradient-norm clip over both agents."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "listener_batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"DirectConfig.{name} must be an integer >= 1, got {value!r}")
        if self.objective not in ("reward", "ce", "soft"):
            raise ValueError(
                f"DirectConfig.objective must be 'reward', 'ce' or 'soft', got {self.objective!r}"
            )
        if self.listener_pool not in ("grounding", "all"):
            raise ValueError(
                f"DirectConfig.listener_pool must be 'grounding' or 'all', "
                f"got {self.listener_pool!r}"
            )
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DirectConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("play_weight", "listener_weight", "listener_sigma", "grounding_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"DirectConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.sigma_start is not None and not self.sigma_start >= 0:
            raise ValueError(f"DirectConfig.sigma_start must be >= 0, got {self.sigma_start!r}")

    @classmethod
    def from_options(cls, options: list[str] | None) -> DirectConfig:
        """The defaults with ``KEY=VALUE`` overrides (the CLI's ``--direct`` flags).

        Raises ValueError naming the bad option, e.g. an unknown key or a value of the wrong type.
        """
        known = {f.name: f for f in fields(cls)}
        overrides: dict[str, Any] = {}
        for option in options or []:
            key, sep, text = option.partition("=")
            key = key.strip().replace("-", "_")
            if not sep or key not in known:
                raise ValueError(
                    f"--direct takes KEY=VALUE with KEY one of {', '.join(known)}; got {option!r}"
                )
            overrides[key] = _parse_option(key, text.strip(), getattr(cls(), key))
        return cls(**overrides)

    def sigma_at(self, step: int, sigma: float) -> float:
        """Channel noise at ``step`` (0-based) when the game's noise is ``sigma``."""
        if self.sigma_start is None:
            return sigma
        fraction = min(1.0, step / max(1.0, self.steps / 2))
        return self.sigma_start + (sigma - self.sigma_start) * fraction


_TYPE_NAMES = {int: "an integer", float: "a number", bool: "true or false", str: "a word"}


def _parse_option(key: str, text: str, default: Any) -> Any:
    """Parse ``text`` as the type of the field's default; "none" where the default is None."""
    if text.lower() == "none" and default is None:
        return None
    kind: type = float if default is None else type(default)
    booleans = {"true": True, "false": False, "yes": True, "no": False, "1": True, "0": False}
    try:
        if kind is bool:
            return booleans[text.lower()]
        return kind(text)
    except (KeyError, ValueError):
        raise ValueError(f"--direct {key}= needs {_TYPE_NAMES[kind]}, got {text!r}") from None


# --- the losses --------------------------------------------------------------------------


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


def build_speaker(
    cfg: team.TeamConfig, label_tokens: np.ndarray | None, generator: torch.Generator
) -> tuple[Actor, comm.LexiconMap | None, torch.Tensor, grounding.LossKind]:
    """The team's speaker (as :func:`agents.team.build_speaker`), for any label-token width.

    A (10, c) ``label_tokens`` with c != 3 builds a c-dimensional lexicon speaker (the
    communication-dimension ablation); such a team trains and evaluates in memory but
    cannot be saved, as saved teams of bert/hand methods are 3-D.
    """
    if label_tokens is None or label_tokens.shape[1] == cfg.channel_dim:
        return team.build_speaker(cfg, label_tokens, generator)
    if cfg.method not in ("proto-bert", "proto-hand", "cont-bert"):
        raise ValueError(f"{cfg.method} teams take no label tokens of width {label_tokens.shape}")
    offset = 0.0 if cfg.method == "cont-bert" else 0.5
    lexicon = comm.LexiconMap.fit(label_tokens, offset=offset)
    messages = torch.from_numpy(lexicon(label_tokens))  # (10, c)
    head: nn.Module
    if cfg.method == "cont-bert":
        head = comm.ContinuousHead(messages.shape[1])
    else:
        head = comm.PrototypeHead.lexicon(messages, cfg.temperature)
    return Actor(10, head, temperature=cfg.temperature), lexicon, messages, "mse"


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
        label_tokens: (10, c) label embeddings for bert/hand methods (loaded if None).
        direct: trainer settings (default :class:`DirectConfig`).

    Returns: a TrainedTeam whose team is named ``<method>-direct-<holdout>-s<seed>``.
    """
    direct = direct or DirectConfig()
    started = time.perf_counter()
    generator = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # nn.Linear initialization draws from the global generator
    embedder = team.EMBEDDERS.get(cfg.method)
    if embedder is not None and label_tokens is None:
        label_tokens = team.label_embeddings(embedder)
    game_cfg = cfg.game
    scale = training_scale(features, labels, game_cfg.train_classes)
    if label_tokens is not None and label_tokens.shape[1] != cfg.channel_dim:
        game_cfg = replace(game_cfg, comm_dim=int(label_tokens.shape[1]))
    game = ReferenceGame(features, labels, game_cfg, feature_scale=scale)
    speaker, lexicon, class_messages, loss_kind = build_speaker(cfg, label_tokens, generator)
    listener = Actor(game.agents[1].obs_dim, None, 2, "discrete", temperature=cfg.temperature)
    gset = grounding.make_set(
        game.features.numpy(),
        game.labels.numpy(),
        game_cfg.train_classes,
        class_messages,
        cfg.grounding_examples,
        generator,
        loss_kind,
    )
    gcfg = grounding.GroundingConfig(examples=cfg.grounding_examples)
    pre = {"epochs": 0.0, "loss": float("nan")}
    if direct.pretrain:
        pre = grounding.pretrain(speaker, gset, gcfg, generator)
    pool, messages = listener_grounding(cfg.method, game, gset, class_messages, direct)
    fitted = fit(speaker, listener, game, direct, generator, gset, messages, pool)
    trained = team.Team(
        id=f"{team.KIND}/{direct_name(cfg)}",
        sha256="",
        method=cfg.method,
        holdout=cfg.holdout,
        comm_dim=game_cfg.comm_dim,
        class_tokens=None,
        feature_scale=scale,
        lexicon=lexicon,
        embedder=embedder,
        config=direct_settings(cfg, direct),
        speaker=speaker.eval(),
        listener=listener.eval(),
    )
    wall = time.perf_counter() - started
    final = float(np.mean(fitted.rewards[-max(1, len(fitted.rewards) // 10) :]))
    log.info("%s: direct training %.1f s, final reward %.3f", trained.id, wall, final)
    return team.TrainedTeam(trained, final, pre, wall, fitted.rewards)


def listener_grounding(
    method: str,
    game: ReferenceGame,
    gset: grounding.GroundingSet,
    class_messages: torch.Tensor,
    cfg: DirectConfig,
) -> tuple[GroundingPool | None, torch.Tensor | None]:
    """The listener loss's target pool and (10, c) label messages, or (None, None)."""
    if method not in listening.GROUNDED_METHODS or cfg.listener_weight == 0:
        return None, None
    if cfg.listener_pool == "all":
        rows = torch.nonzero(torch.isin(game.labels, torch.tensor(game.classes))).flatten()
    else:
        rows = listening.rows_of(game, gset.inputs)
    return GroundingPool(game, rows), class_messages.float()


def direct_name(cfg: team.TeamConfig) -> str:
    """Registry name of a direct team, e.g. "proto-bert-direct-cat-truck-s0"."""
    where = "-".join(cfg.holdout) if cfg.holdout else "all"
    return f"{cfg.method}-direct-{where}-s{cfg.seed}"


def direct_settings(cfg: team.TeamConfig, direct: DirectConfig) -> dict[str, Any]:
    """The JSON-able settings of a direct team: recipe, game, trainer and grounding."""
    return {
        "team": asdict(cfg),
        "game": asdict(cfg.game),
        "trainer": "direct",
        "direct": asdict(direct),
        "grounding": asdict(grounding.GroundingConfig(examples=cfg.grounding_examples)),
    }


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
