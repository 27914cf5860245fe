"""Teams: a trained speaker + listener pair for the reference game — build, train, save, load.

This module is the contract the web service codes against::

    team = load_team("teams/proto-bert-cat-truck-s0")
    messages = team.speak(features)                 # (n, 10) -> (n, comm_dim), greedy
    probs = team.listen(messages, candidates)       # (n, comm_dim), (n, 2, 10) -> (n, 2)

A team's method (``TeamConfig.method``) is a row of the method table, :mod:`agents.methods`.
Both trainers, MADDPG (:func:`train_team`) and the direct one (:mod:`agents.direct`),
start from :func:`prepare` (seeding, game, agents, grounding pairs) and end with
:func:`trained_team`; :func:`team_name` and :func:`team_settings` name and describe the result.

Teams are registry artifacts of kind "teams": the actors' weights plus a JSON config with
method, holdout, settings and metrics. Features given to ``speak``/``listen`` are the raw
10-D features of :func:`agents.features.load_features`; the team rescales them itself.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import torch
from pydantic import Field, field_validator, model_validator
from torch import nn

from agents import comm, data, grounding, listening, maddpg, methods, registry
from agents.config import settings
from agents.envs.reference import (
    FEATURE_DIM,
    ReferenceConfig,
    ReferenceGame,
    RewardKind,
    check_holdout,
    listener_observation,
)
from agents.nets import Actor

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

log = logging.getLogger(__name__)

KIND = "teams"
# Two views of the method table (agents.methods), for the sweeps, the CLI and bench/.
Trainer = Literal["maddpg", "direct"]
"""How a team is trained: MADDPG (the paper's, here) or end to end (:mod:`agents.direct`)."""


@settings
class TeamConfig:
    """One team's recipe; defaults are the paper's zero-shot proto-bert team."""

    method: methods.MethodName = "proto-bert"
    """How the speaker talks and is grounded (one row of the table in agents.methods)."""
    holdout: tuple[str, str] | None = None
    """(animal, vehicle) never seen in training; None trains on all ten classes."""
    seed: Annotated[int, Field(ge=0)] = 0
    """Seeds initialization, episodes, noise and the grounding set."""
    z: Annotated[int, Field(ge=1)] = 10
    """Number of prototypes (prototype methods)."""
    comm_dim: Annotated[int, Field(ge=1)] | None = None
    """Channel dimension c; none: the method's (10 for onehot, else 3)."""
    sigma: Annotated[float, Field(ge=0)] = 0.05
    """Training channel noise."""
    reward: RewardKind = "paper"
    """Reward matrix: "paper" (1 / 0.75 same group / 0) or "identity"."""
    temperature: Annotated[float, Field(gt=0)] = 1.0
    """Gumbel-softmax temperature (1.0 in the human-agent experiments)."""
    episodes: Annotated[int, Field(ge=1)] = 20_000
    """Self-play episodes."""
    grounding_examples: Annotated[int, Field(ge=1)] = 100
    """Supervised image -> communication pairs."""
    updates_per_round: Annotated[int, Field(ge=1)] = 1
    """MADDPG updates after every 50 episodes."""
    critic_target: maddpg.CriticTarget = "td"
    """MADDPG critic target: "td" (the paper's, through target networks) or "monte-carlo"."""
    tau: Annotated[float, Field(gt=0, le=1)] = 1e-4
    """MADDPG soft-update rate of the target networks (the paper's human-agent 1e-4)."""
    listener_grounding: Annotated[float, Field(ge=0)] = 1.0
    """MADDPG only: weight of the listener's loss on the grounding pairs (each pair's label
    message, through the noisy channel, must pick its image against another training
    class; see agents.listening); 0 grounds the speaker alone."""

    @field_validator("holdout")
    @classmethod
    def _one_animal_then_one_vehicle(
        cls, holdout: tuple[str, str] | None
    ) -> tuple[str, str] | None:
        return check_holdout(holdout)

    @model_validator(mode="after")
    def _fits_the_method(self) -> TeamConfig:
        method = methods.METHODS[self.method]
        classes = len(data.CLASSES)
        if method.one_token_per_class and self.z != classes:
            raise ValueError(
                f"{self.method} grounds one prototype per class, so z must be {classes}"
            )
        # Fixed class messages (label tokens, one-hot labels) set the channel's width.
        if method.grounds_listener and self.channel_dim != method.channel_dim:
            raise ValueError(
                f"{self.method} sends {method.channel_dim}-D class messages, "
                f"so comm_dim must be {method.channel_dim}"
            )
        return self

    @property
    def channel_dim(self) -> int:
        """The resolved channel dimension c."""
        if self.comm_dim is not None:
            return self.comm_dim
        return methods.METHODS[self.method].channel_dim

    @property
    def game(self) -> ReferenceConfig:
        """The game this team trains in."""
        return ReferenceConfig(self.channel_dim, self.sigma, self.holdout, self.reward)

    @property
    def maddpg_config(self) -> maddpg.MADDPGConfig:
        # With the paper's tau = 1e-4 the target critics barely move in 400 to 1,000
        # updates: grounded speakers learn their messages from the grounding loss, the
        # listener from its critic (its step is terminal, so its target is the reward).
        return maddpg.MADDPGConfig(
            episodes=self.episodes,
            updates_per_round=self.updates_per_round,
            critic_target=self.critic_target,
            tau=self.tau,
        )

    @property
    def grounding_config(self) -> grounding.GroundingConfig:
        return grounding.GroundingConfig(examples=self.grounding_examples)


def team_name(cfg: TeamConfig, trainer: Trainer = "maddpg") -> str:
    """Registry name, e.g. "proto-bert-cat-truck-s0", "proto-bert-direct-cat-truck-s0" or
    "proto-free-all-s3" (the paper's trainer, MADDPG, goes unnamed)."""
    where = "-".join(cfg.holdout) if cfg.holdout else "all"
    trained_by = "" if trainer == "maddpg" else f"-{trainer}"
    return f"{cfg.method}{trained_by}-{where}-s{cfg.seed}"


HUMAN_STUDY_TAU = 0.01
"""The human-study recipe's soft-update rate: the paper's agent-only value, not its printed
human-agent 1e-4. The free tokens learn only through the speaker's critic, whose target at
t = 0 is the target critic at t = 1; with 1e-4 that target stays near its random start for
all 1,000 updates and the listener ends near chance (Self In 47-63%). docs/results.md has
the measurements."""


def human_study_config(seed: int) -> TeamConfig:
    """The human-study recipe: c = 2, all ten classes, sigma 0.2, 50,000 episodes, and
    :data:`HUMAN_STUDY_TAU`."""
    return TeamConfig(
        method="proto-free",
        comm_dim=2,
        sigma=0.2,
        episodes=50_000,
        seed=seed,
        tau=HUMAN_STUDY_TAU,
    )


@dataclass(frozen=True)
class Team:
    """A trained team, ready to speak and listen (greedy, no channel noise)."""

    id: str
    """Registry id, "teams/<name>"."""
    sha256: str
    """Checkpoint hash (provenance)."""
    method: str
    holdout: tuple[str, str] | None
    comm_dim: int
    class_tokens: dict[str, list[float]] | None
    """Per-class most frequent token (human-study models), else None."""
    feature_scale: float = 1.0
    """Raw features are divided by this before the actors see them."""
    lexicon: comm.LexiconMap | None = None
    """Maps language embeddings into this team's channel (bert/hand methods)."""
    embedder: str | None = None
    """"bert" or "hand": the language embedder the lexicon maps from."""
    config: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    metrics: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    speaker: Actor | None = field(default=None, repr=False, compare=False)
    listener: Actor | None = field(default=None, repr=False, compare=False)

    def speak(self, features: np.ndarray) -> np.ndarray:
        """(n, 10) raw features -> (n, comm_dim) messages, greedy, no noise."""
        x = _features(features, "features")  # (n, 10)
        assert self.speaker is not None
        with torch.no_grad():
            out = self.speaker(x / self.feature_scale, greedy=True)  # (n, comm_dim)
        return out.numpy()

    def listen(self, messages: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """(n, comm_dim) messages, (n, 2, 10) raw candidate features -> (n, 2) probabilities."""
        msgs = torch.as_tensor(np.asarray(messages, dtype=np.float32))
        cands = torch.as_tensor(np.asarray(candidates, dtype=np.float32))
        if msgs.dim() != 2 or msgs.shape[1] != self.comm_dim:
            raise ValueError(f"messages must be (n, {self.comm_dim}), got {tuple(msgs.shape)}")
        if cands.shape != (msgs.shape[0], 2, 10):
            raise ValueError(
                f"candidates must be ({msgs.shape[0]}, 2, 10), got {tuple(cands.shape)}"
            )
        assert self.listener is not None
        obs = listener_observation(cands / self.feature_scale, msgs)
        with torch.no_grad():
            logits = self.listener.policy(obs, greedy=True).action_raw  # (n, 2)
        assert logits is not None
        return torch.softmax(logits, dim=-1).numpy()

    def language_messages(self, embeddings: np.ndarray) -> np.ndarray:
        """(n, 3) language embeddings (of ``self.embedder``) -> (n, comm_dim) messages."""
        if self.lexicon is None:
            raise ValueError(f"a {self.method} team has no language channel")
        return self.lexicon(embeddings)


def _features(features: np.ndarray, what: str) -> torch.Tensor:
    x = torch.as_tensor(np.asarray(features, dtype=np.float32))
    if x.dim() != 2 or x.shape[1] != 10:
        raise ValueError(f"{what} must be (n, 10), got {tuple(x.shape)}")
    return x


# --- building ----------------------------------------------------------------------------


def label_embeddings(embedder: str, models: Path | None = None) -> np.ndarray:
    """The (10, 3) label tokens of the "bert" or "hand" embedder."""
    from agents import language  # sentence-transformers: imported only when needed

    return np.asarray(language.label_tokens(language.load_embedder(embedder, models)))


def build_speaker(
    cfg: TeamConfig, label_tokens: np.ndarray | None, generator: torch.Generator
) -> tuple[Actor, comm.LexiconMap | None, torch.Tensor]:
    """The speaker, its lexicon map, and the grounding target of each class.

    Args:
        label_tokens: (10, w) label embeddings for methods that read language, else None.
            A width other than the method's 3 builds a w-dimensional speaker (the
            communication-dimension ablation); such a team trains and evaluates in memory
            but cannot be saved, as saved teams of these methods are 3-D.
        generator: draws the initial tokens of learnable prototypes.

    Returns: (speaker, lexicon, class_messages): (10, c) the message each class's
        grounding pairs target, or (z, z) one-hot prototype indices for cross-entropy
        grounding.
    """
    method = methods.METHODS[cfg.method]
    lexicon, messages = _class_messages(method, cfg, label_tokens)
    head = _head(method, cfg, messages, generator)
    return Actor(FEATURE_DIM, head, temperature=cfg.temperature), lexicon, messages


def _class_messages(
    method: methods.Method, cfg: TeamConfig, label_tokens: np.ndarray | None
) -> tuple[comm.LexiconMap | None, torch.Tensor]:
    """The lexicon map (None: no language channel) and each class's grounding target."""
    if method.lexicon_offset is None:
        if label_tokens is not None:
            raise ValueError(f"{method.name} teams take no label tokens")
        return None, torch.eye(cfg.z if method.head == "learned-prototype" else cfg.channel_dim)
    if label_tokens is None or label_tokens.ndim != 2 or len(label_tokens) != len(data.CLASSES):
        shape = None if label_tokens is None else label_tokens.shape
        raise ValueError(f"{method.name} teams need (10, w) label tokens, got {shape}")
    lexicon = comm.LexiconMap.fit(label_tokens, offset=method.lexicon_offset)
    return lexicon, torch.from_numpy(lexicon(label_tokens))  # (10, w)


def _head(
    method: methods.Method, cfg: TeamConfig, messages: torch.Tensor, generator: torch.Generator
) -> nn.Module:
    """The speaker's communication head; ``messages`` are the (10, c) class messages."""
    if method.head == "lexicon-prototype":
        return comm.PrototypeHead.lexicon(messages, cfg.temperature)
    if method.head == "continuous":
        return comm.ContinuousHead(messages.shape[1])
    if method.head == "one-hot":
        return comm.OneHotHead(cfg.channel_dim, cfg.temperature)
    return comm.PrototypeHead(cfg.z, cfg.channel_dim, cfg.temperature, generator=generator)


@dataclass(frozen=True)
class Setup:
    """What both trainers start from: the game, the untrained agents, their grounding."""

    game: ReferenceGame
    speaker: Actor
    listener: Actor
    lexicon: comm.LexiconMap | None
    class_messages: torch.Tensor
    """(10, c) each class's label message (see :func:`build_speaker`)."""
    grounding_set: grounding.GroundingSet
    """The speaker's supervised (image, message) pairs, from training classes only."""
    embedder: str | None
    """The language embedder the lexicon maps from, or None."""
    generator: torch.Generator
    """Seeded with the team's seed; training goes on drawing from it."""


def prepare(
    cfg: TeamConfig,
    features: np.ndarray,
    labels: np.ndarray,
    label_tokens: np.ndarray | None = None,
    feature_scale: float | None = None,
) -> Setup:
    """Seed, build the game and both agents, and draw the speaker's grounding pairs.

    Args:
        features: (n, 10) raw training features; labels: (n,) their classes.
        label_tokens: (10, w) label embeddings for methods that read language (loaded
            when None); their width sets the channel's.
        feature_scale: features are divided by this (default: the std of all of them).
    """
    generator = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # nn.Linear initialization draws from the global generator
    embedder = methods.METHODS[cfg.method].embedder
    if embedder is not None and label_tokens is None:
        label_tokens = label_embeddings(embedder)
    game_cfg = cfg.game
    if label_tokens is not None:
        game_cfg = replace(game_cfg, comm_dim=int(label_tokens.shape[1]))
    game = ReferenceGame(features, labels, game_cfg, feature_scale=feature_scale)
    speaker, lexicon, class_messages = build_speaker(cfg, label_tokens, generator)
    listener = Actor(game.agents[1].obs_dim, None, 2, "discrete", temperature=cfg.temperature)
    gset = grounding.make_set(
        game.features.numpy(),
        game.labels.numpy(),
        game_cfg.train_classes,
        class_messages,
        cfg.grounding_examples,
        generator,
        methods.METHODS[cfg.method].grounding_loss,
    )
    return Setup(game, speaker, listener, lexicon, class_messages, gset, embedder, generator)


def trained_team(
    setup: Setup, cfg: TeamConfig, trainer: Trainer, direct: DataclassInstance | None = None
) -> Team:
    """The setup's agents, trained by ``trainer``, as a usable (unsaved) Team."""
    return Team(
        id=f"{KIND}/{team_name(cfg, trainer)}",
        sha256="",
        method=cfg.method,
        holdout=cfg.holdout,
        comm_dim=setup.game.cfg.comm_dim,
        class_tokens=None,
        feature_scale=setup.game.feature_scale,
        lexicon=setup.lexicon,
        embedder=setup.embedder,
        config=team_settings(cfg, trainer, direct),
        speaker=setup.speaker.eval(),
        listener=setup.listener.eval(),
    )


def team_settings(
    cfg: TeamConfig, trainer: Trainer = "maddpg", direct: DataclassInstance | None = None
) -> dict[str, Any]:
    """The JSON-able settings of a team: its recipe, its game, its trainer's and grounding's.

    ``direct`` is the direct trainer's config (``agents.direct.DirectConfig``), taken as any
    dataclass so that this module, which the trainer builds on, never imports it.
    """
    if trainer == "maddpg":
        trained_by: dict[str, Any] = {"maddpg": asdict(cfg.maddpg_config)}
    else:
        if direct is None:
            raise ValueError(f"the settings of a {trainer} team need its trainer's config")
        trained_by = {"trainer": trainer, "direct": asdict(direct)}
    return {
        "team": asdict(cfg),
        "game": asdict(cfg.game),
        **trained_by,
        "grounding": asdict(cfg.grounding_config),
    }


@dataclass
class TrainedTeam:
    """What the trainers return: a usable Team plus training figures."""

    team: Team
    train_reward: float
    pretrain: dict[str, float]
    wall_s: float
    rewards: list[float]


def train_team(
    cfg: TeamConfig,
    features: np.ndarray,
    labels: np.ndarray,
    label_tokens: np.ndarray | None = None,
) -> TrainedTeam:
    """Ground, pretrain and self-play one team with MADDPG on training features.

    Args:
        features: (n, 10) raw training features; labels: (n,) their classes.
        label_tokens: (10, w) label embeddings for methods that read language (loaded if None).
    """
    started = time.perf_counter()
    setup = prepare(cfg, features, labels, label_tokens)
    gcfg = cfg.grounding_config
    pre = grounding.pretrain(setup.speaker, setup.grounding_set, gcfg, setup.generator)
    hooks = [grounding.hook(setup.grounding_set, gcfg.weight)]
    if cfg.listener_grounding > 0 and methods.METHODS[cfg.method].grounds_listener:
        pool = listening.pool_of(setup.game, setup.grounding_set.inputs, "grounding")
        messages = setup.class_messages.float()
        hooks.append(listening.hook(setup.game, pool, messages, cfg.listener_grounding))
    actors = [setup.speaker, setup.listener]
    result = maddpg.train(
        setup.game, actors, cfg.maddpg_config, setup.generator, maddpg.combine(*hooks)
    )
    team = trained_team(setup, cfg, "maddpg")
    wall = time.perf_counter() - started
    return TrainedTeam(team, result.final_reward(), pre, wall, result.rewards)


def most_frequent_tokens(
    team: Team, features: np.ndarray, labels: np.ndarray, runs: int = 1000, seed: int = 0
) -> dict[str, list[float]]:
    """Per class, the token the speaker emits most often over ``runs`` random test images."""
    generator = np.random.default_rng(seed)
    pick = generator.choice(len(labels), size=runs, replace=runs > len(labels))
    messages = team.speak(features[pick])  # (runs, c)
    tokens: dict[str, list[float]] = {}
    for index, name in enumerate(data.CLASSES):
        rows = messages[labels[pick] == index]
        if len(rows):
            counts = Counter(tuple(np.round(r, 6)) for r in rows)
            tokens[name] = [float(v) for v in counts.most_common(1)[0][0]]
    return tokens


# --- persistence -------------------------------------------------------------------------


def save_team(team: Team, metrics: dict[str, Any], models: Path | None = None) -> Team:
    """Write the team as the registry artifact ``teams/<name>``; returns it with its hash."""
    assert team.speaker is not None and team.listener is not None
    tensors = {f"speaker.{k}": v for k, v in team.speaker.state_dict().items()}
    tensors.update({f"listener.{k}": v for k, v in team.listener.state_dict().items()})
    config = {
        **team.config,
        "method": team.method,
        "holdout": list(team.holdout) if team.holdout else None,
        "comm_dim": team.comm_dim,
        "feature_scale": team.feature_scale,
        "lexicon": asdict(team.lexicon) if team.lexicon else None,
        "embedder": team.embedder,
        "class_tokens": team.class_tokens,
    }
    name = team.id.partition("/")[2]
    artifact = registry.save(KIND, name, tensors, config, metrics, models)
    return replace(team, sha256=artifact.sha256, config=config, metrics=artifact.metrics)


def load_team(team_id: str, models: Path | None = None) -> Team:
    """Load ``teams/<name>`` (or just ``<name>``) from the models directory."""
    if "/" not in team_id:
        team_id = f"{KIND}/{team_id}"
    if not team_id.startswith(f"{KIND}/"):
        raise registry.ArtifactError(f"{team_id!r} is not a team id (teams/<name>)")
    meta, tensors = registry.load(team_id, root=models)
    return _team_from(meta, tensors)


def list_teams(models: Path | None = None) -> list[Team]:
    """Every team in the models directory, sorted by id."""
    return [
        _team_from(*registry.load(a, root=models)) for a in registry.list_artifacts(KIND, models)
    ]


def _team_from(meta: registry.Artifact, tensors: dict[str, torch.Tensor]) -> Team:
    config = meta.config
    try:
        cfg = TeamConfig(**config["team"])
        lexicon = comm.LexiconMap(**config["lexicon"]) if config.get("lexicon") else None
        if lexicon is not None:
            lexicon = replace(lexicon, center=tuple(lexicon.center))
        generator = torch.Generator().manual_seed(0)
        speaker, _, _ = build_speaker(cfg, _placeholder_tokens(cfg), generator)
        listener_obs = 2 * FEATURE_DIM + cfg.channel_dim + 1
        listener = Actor(listener_obs, None, 2, "discrete", cfg.temperature)
        speaker.load_state_dict(_prefixed(tensors, "speaker."))
        listener.load_state_dict(_prefixed(tensors, "listener."))
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise registry.ArtifactError(f"{meta.id} is not a loadable team ({exc})") from exc
    holdout = config.get("holdout")
    return Team(
        id=meta.id,
        sha256=meta.sha256,
        method=cfg.method,
        holdout=(holdout[0], holdout[1]) if holdout else None,
        comm_dim=cfg.channel_dim,
        class_tokens=config.get("class_tokens"),
        feature_scale=float(config["feature_scale"]),
        lexicon=lexicon,
        embedder=config.get("embedder"),
        config=config,
        metrics=meta.metrics,
        speaker=speaker.eval(),
        listener=listener.eval(),
    )


def _placeholder_tokens(cfg: TeamConfig) -> np.ndarray | None:
    """Distinct (10, c) label tokens to build a lexicon speaker whose saved state replaces them."""
    if methods.METHODS[cfg.method].lexicon_offset is None:
        return None
    tokens = np.zeros((len(data.CLASSES), cfg.channel_dim), dtype=np.float32)
    tokens[:, 0] = np.linspace(0, 1, len(data.CLASSES))
    return tokens


def _prefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
