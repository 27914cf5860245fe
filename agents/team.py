"""Teams: a trained speaker + listener pair for the reference game — build, train, save, load.

This module is the contract the web service codes against::

    team = load_team("teams/proto-bert-cat-truck-s0")
    messages = team.speak(features)                 # (n, 10) -> (n, comm_dim), greedy
    probs = team.listen(messages, candidates)       # (n, comm_dim), (n, 2, 10) -> (n, 2)

Methods (``TeamConfig.method``):
    proto-bert  prototype tokens fixed to the Sentence-BERT label tokens, MSE grounding
    proto-hand  prototype tokens fixed to the paper's hand-crafted label tokens
    cont-bert   continuous (tanh) messages grounded on the Sentence-BERT label tokens
    onehot      one-hot messages (c = 10) grounded on the class labels
    proto-free  learnable tokens, cross-entropy grounding of the softmax layer only
                (the human-study models: c = 2, all ten classes, sigma 0.2)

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
from typing import Any

import numpy as np
import torch
from torch import nn

from agents import comm, data, grounding, listening, maddpg, registry
from agents.envs.reference import (
    ReferenceConfig,
    ReferenceGame,
    check_holdout,
    listener_observation,
)
from agents.nets import Actor

log = logging.getLogger(__name__)

KIND = "teams"
METHODS: tuple[str, ...] = ("proto-bert", "proto-hand", "cont-bert", "onehot", "proto-free")
EMBEDDERS = {"proto-bert": "bert", "proto-hand": "hand", "cont-bert": "bert"}


@dataclass(frozen=True)
class TeamConfig:
    """One team's recipe; defaults are the paper's zero-shot proto-bert team."""

    method: str = "proto-bert"
    """One of METHODS."""
    holdout: tuple[str, str] | None = None
    """(animal, vehicle) never seen in training; None trains on all ten classes."""
    seed: int = 0
    """Seeds initialization, episodes, noise and the grounding set."""
    z: int = 10
    """Number of prototypes (prototype methods)."""
    comm_dim: int | None = None
    """Channel dimension; None means the method's paper value (10 one-hot, else 3)."""
    sigma: float = 0.05
    """Training channel noise."""
    reward: str = "paper"
    """Reward matrix: "paper" or "identity"."""
    temperature: float = 1.0
    """Gumbel-softmax temperature (1.0 in the human-agent experiments)."""
    episodes: int = 20_000
    """Self-play episodes."""
    grounding_examples: int = 100
    """Supervised image -> communication pairs."""
    updates_per_round: int = 1
    """MADDPG updates after every 50 episodes."""
    critic_target: str = "td"
    """MADDPG critic target: "td" (the paper's, through target networks) or "monte-carlo"."""
    listener_grounding: float = 1.0
    """MADDPG only: weight of the listener's loss on the grounding pairs (each pair's label
    message, through the noisy channel, must pick its image against another training
    class; :mod:`agents.listening`); 0 grounds the speaker alone."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(
                f"unknown method {self.method!r}; expected one of {', '.join(METHODS)}"
            )
        if not isinstance(self.z, int) or self.z < 1:
            raise ValueError(f"z must be an integer >= 1, got {self.z!r}")
        if self.comm_dim is not None and self.comm_dim < 1:
            raise ValueError(f"comm_dim must be >= 1, got {self.comm_dim}")
        if self.method == "onehot" and self.comm_dim not in (None, len(data.CLASSES)):
            raise ValueError("one-hot teams are grounded on the 10 class labels, so comm_dim is 10")
        if self.method == "proto-free" and self.z != len(data.CLASSES):
            raise ValueError("proto-free teams ground one prototype per class, so z must be 10")
        if self.method in ("proto-bert", "proto-hand", "cont-bert") and self.channel_dim != 3:
            raise ValueError(f"{self.method} uses 3-D label embeddings, so comm_dim must be 3")
        if self.method in ("proto-bert", "proto-hand") and self.z != len(data.CLASSES):
            raise ValueError(f"{self.method} fixes one token per class label, so z must be 10")
        if not self.listener_grounding >= 0:
            raise ValueError(f"listener_grounding must be >= 0, got {self.listener_grounding!r}")
        object.__setattr__(self, "holdout", check_holdout(self.holdout))
        _ = self.game  # validates sigma and reward

    @property
    def channel_dim(self) -> int:
        """The resolved channel dimension c."""
        if self.comm_dim is not None:
            return self.comm_dim
        return len(data.CLASSES) if self.method == "onehot" else 3

    @property
    def game(self) -> ReferenceConfig:
        return ReferenceConfig(self.channel_dim, self.sigma, self.holdout, self.reward)  # type: ignore[arg-type]

    @property
    def trainer(self) -> maddpg.MADDPGConfig:
        # The paper's TD targets with tau = 1e-4: the target critics barely move in 400
        # updates, so the speaker learns its messages from the grounding loss, the
        # listener from its critic (its step is terminal, so its target is the reward).
        return maddpg.MADDPGConfig(
            episodes=self.episodes,
            updates_per_round=self.updates_per_round,
            critic_target=self.critic_target,
        )

    @property
    def name(self) -> str:
        """Registry name, e.g. "proto-bert-cat-truck-s0" or "proto-free-all-s3"."""
        where = "-".join(self.holdout) if self.holdout else "all"
        return f"{self.method}-{where}-s{self.seed}"


def human_study_config(seed: int) -> TeamConfig:
    """The paper's human-study recipe: c = 2, all ten classes, sigma 0.2, 50,000 episodes."""
    return TeamConfig(method="proto-free", comm_dim=2, sigma=0.2, episodes=50_000, seed=seed)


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
    cfg: TeamConfig, labels: np.ndarray | None, generator: torch.Generator
) -> tuple[Actor, comm.LexiconMap | None, torch.Tensor, grounding.LossKind]:
    """The speaker, its lexicon map, and the grounding target message of each class.

    Args:
        labels: (10, 3) label embeddings for bert/hand methods, else None.

    Returns: (speaker, lexicon, class_messages (10, c), grounding loss kind).
    """
    c = cfg.channel_dim
    head: nn.Module
    lexicon = None
    if cfg.method in ("proto-bert", "proto-hand"):
        assert labels is not None
        lexicon = comm.LexiconMap.fit(labels, offset=0.5)
        tokens = torch.from_numpy(lexicon(labels))  # (10, 3) inside (0, 1)
        head = comm.PrototypeHead.lexicon(tokens, cfg.temperature)
        messages = tokens
    elif cfg.method == "cont-bert":
        assert labels is not None
        lexicon = comm.LexiconMap.fit(labels, offset=0.0)
        head = comm.ContinuousHead(c)
        messages = torch.from_numpy(lexicon(labels))
    elif cfg.method == "onehot":
        head = comm.OneHotHead(c, cfg.temperature)
        messages = torch.eye(c)
    else:  # proto-free
        head = comm.PrototypeHead(cfg.z, c, cfg.temperature, generator=generator)
        messages = torch.eye(cfg.z)
    speaker = Actor(10, head, temperature=cfg.temperature)
    loss: grounding.LossKind = "ce" if cfg.method == "proto-free" else "mse"
    return speaker, lexicon, messages, loss


@dataclass
class TrainedTeam:
    """What :func:`train_team` returns: a usable Team plus training figures."""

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
    """Ground, pretrain and self-play one team on training features.

    Args:
        features: (n, 10) raw training features; labels: (n,) their classes.
        label_tokens: (10, 3) label embeddings for bert/hand methods (loaded if None).
    """
    started = time.perf_counter()
    generator = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # nn.Linear initialization draws from the global generator
    embedder = EMBEDDERS.get(cfg.method)
    if embedder is not None and label_tokens is None:
        label_tokens = label_embeddings(embedder)
    env = ReferenceGame(features, labels, cfg.game)
    speaker, lexicon, class_messages, loss_kind = build_speaker(cfg, label_tokens, generator)
    listener = Actor(env.agents[1].obs_dim, None, 2, "discrete", temperature=cfg.temperature)
    gset = grounding.make_set(
        env.features.numpy(),
        env.labels.numpy(),
        cfg.game.train_classes,
        class_messages,
        cfg.grounding_examples,
        generator,
        loss_kind,
    )
    gcfg = grounding.GroundingConfig(examples=cfg.grounding_examples)
    pre = grounding.pretrain(speaker, gset, gcfg, generator)
    hooks = [grounding.hook(gset, gcfg.weight)]
    if cfg.listener_grounding > 0 and cfg.method in listening.GROUNDED_METHODS:
        pool = listening.GroundingPool(env, listening.rows_of(env, gset.inputs))
        messages = class_messages.float()
        hooks.append(listening.hook(env, pool, messages, cfg.listener_grounding))
    result = maddpg.train(env, [speaker, listener], cfg.trainer, generator, maddpg.combine(*hooks))
    team = Team(
        id=f"{KIND}/{cfg.name}",
        sha256="",
        method=cfg.method,
        holdout=cfg.holdout,
        comm_dim=cfg.channel_dim,
        class_tokens=None,
        feature_scale=env.feature_scale,
        lexicon=lexicon,
        embedder=embedder,
        config=team_settings(cfg),
        speaker=speaker.eval(),
        listener=listener.eval(),
    )
    wall = time.perf_counter() - started
    return TrainedTeam(team, result.final_reward(), pre, wall, result.rewards)


def team_settings(cfg: TeamConfig) -> dict[str, Any]:
    """The JSON-able settings of a team: its recipe and the trainer's values."""
    return {
        "team": asdict(cfg),
        "game": asdict(cfg.game),
        "maddpg": asdict(cfg.trainer),
        "grounding": asdict(grounding.GroundingConfig(examples=cfg.grounding_examples)),
    }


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
        cfg = TeamConfig(**{**config["team"], "holdout": config["team"]["holdout"]})
        lexicon = comm.LexiconMap(**config["lexicon"]) if config.get("lexicon") else None
        if lexicon is not None:
            lexicon = replace(lexicon, center=tuple(lexicon.center))
        generator = torch.Generator().manual_seed(0)
        labels = None
        if cfg.method in EMBEDDERS:
            labels = np.zeros((10, 3), dtype=np.float32)
            labels[:, 0] = np.linspace(0, 1, 10)  # placeholder values; the state dict overwrites
        speaker, _, _, _ = build_speaker(cfg, labels, generator)
        listener = Actor(2 * 10 + cfg.channel_dim + 1, None, 2, "discrete", cfg.temperature)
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


def _prefixed(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
