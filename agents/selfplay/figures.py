"""The particle-world figures: the learned prototypes, seeker paths, token interpolations."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from agents import comm, nets
from agents.envs import particle
from agents.errors import ArtifactError
from agents.selfplay.rows import FIGURE_ROWS, Row
from agents.selfplay.training import (
    TeamScore,
    TrainingConfig,
    load_team,
    save_team,
    team_name,
    train_team,
)

log = logging.getLogger(__name__)

Team = tuple[list[nets.Actor], TeamScore]


class _ForcedMessage(torch.nn.Module):
    """Wraps an actor so that its message is always ``message`` (c,); actions unchanged."""

    def __init__(self, actor: nets.Actor, message: torch.Tensor) -> None:
        super().__init__()
        self.actor, self.message = actor, message
        self.obs_dim, self.comm_dim, self.action_dim = (
            actor.obs_dim,
            actor.comm_dim,
            actor.action_dim,
        )
        self.head, self.action_kind = actor.head, actor.action_kind

    def forward(
        self, obs: torch.Tensor, generator: torch.Generator | None = None, greedy: bool = False
    ) -> torch.Tensor:
        out = self.actor(obs, generator, greedy=greedy).clone()  # (batch, c + 2)
        out[:, : self.comm_dim] = self.message
        return out


def prototype_landmarks(actors: Sequence[nets.Actor], env: particle.TargetWorld) -> torch.Tensor:
    """(n_landmarks,) the prototype the speaker's greedy policy picks for each landmark."""
    speaker = actors[0]
    assert speaker.comm_net is not None and isinstance(speaker.head, comm.PrototypeHead)
    with torch.no_grad():
        logits = speaker.comm_net(speaker.base(env.landmarks / env.cfg.radius))  # (n, z)
    return logits.argmax(dim=-1)


def seeker_paths(
    actors: Sequence[nets.Actor], env: particle.UniformWorld, episodes: int, seed: int
) -> torch.Tensor:
    """(episodes, horizon + 1, 2) seeker positions of greedy noiseless episodes."""
    generator = torch.Generator().manual_seed(seed)
    obs = env.reset(episodes, generator)
    path = [env.position[:, 0].clone()]
    done = False
    with torch.no_grad():
        while not done:
            obs, _, done = env.step([a(o, generator, greedy=True) for a, o in zip(actors, obs)])
            path.append(env.position[:, 0].clone())
    return torch.stack(path, dim=1)


def interpolated_destinations(
    actors: Sequence[nets.Actor],
    env: particle.UniformWorld,
    trials: int = 20,
    steps: int = 10,
    seed: int = 0,
) -> dict[tuple[int, int], torch.Tensor]:
    """Mean seeker end point when the observer's message is forced to (1 - a) T_i + a T_j.

    Returns: (i, j) -> (steps + 1, 2) mean destinations for a = 0, 1/steps, ..., 1.
    """
    observer = actors[1]
    assert isinstance(observer.head, comm.PrototypeHead)
    tokens = observer.head.vocabulary()  # (z, c)
    out = {}
    for i in range(tokens.shape[0]):
        for j in range(i + 1, tokens.shape[0]):
            means = []
            for k in range(steps + 1):
                alpha = k / steps
                message = (1 - alpha) * tokens[i] + alpha * tokens[j]  # (c,)
                forced = [actors[0], _ForcedMessage(observer, message)]
                path = seeker_paths(forced, env, trials, seed)  # type: ignore[arg-type]
                means.append(path[:, -1].mean(dim=0))
            out[(i, j)] = torch.stack(means)
    return out


def figure_teams(
    episode_scale: float = 1.0, seed: int = 0, retrain: bool = False
) -> dict[str, Team]:
    """The prototype teams the figures show (9-points sigma = 0.3; uniform).

    They train with the paper's settings, ``episode_scale`` times its episodes. Loaded
    from the registry when saved before (and ``retrain`` is False); otherwise trained
    and saved.
    """
    training = TrainingConfig(episode_scale=episode_scale)
    return {name: _figure_team(row, seed, training, retrain) for name, row in FIGURE_ROWS.items()}


def _figure_team(row: Row, seed: int, training: TrainingConfig, retrain: bool) -> Team:
    episodes = training.episodes(row)
    if not retrain:
        try:
            team = load_team(row, "proto", seed, episodes)
        except ArtifactError:
            log.info("%s is not saved yet; training it", team_name(row, "proto", seed, episodes))
        else:
            log.info("loaded %s", team_name(row, "proto", seed, episodes))
            return team
    team = train_team(row, "proto", seed, training)
    save_team(row, *team)
    return team


def render_figures(teams: dict[str, Team], out_dir: Path, seed: int = 0) -> list[Path]:
    """Write prototypes.png, uniform_paths.png and interpolation.png into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [render_prototypes(teams["prototypes"][0], out_dir / "prototypes.png")]
    written.append(render_paths(teams["uniform"][0], out_dir / "uniform_paths.png", seed))
    written.append(render_interpolation(teams["uniform"][0], out_dir / "interpolation.png", seed))
    return written


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def render_prototypes(actors: Sequence[nets.Actor], path: Path) -> Path:
    """The speaker's 9 prototypes in the 3-D channel beside the 9-points landmarks."""
    plt = _pyplot()
    colors = plt.get_cmap("tab10")
    env9 = particle.TargetWorld(FIGURE_ROWS["prototypes"].world, channel_noise=False)
    chosen = prototype_landmarks(actors, env9)  # (9,)
    head = actors[0].head
    assert isinstance(head, comm.PrototypeHead)
    vocab = head.vocabulary().numpy()  # (9, 3)
    fig = plt.figure(figsize=(10, 4.5))
    ax3: Any = fig.add_subplot(1, 2, 1, projection="3d")  # an Axes3D
    for k in range(vocab.shape[0]):
        users = [i for i in range(9) if int(chosen[i]) == k]
        color = colors(users[0]) if users else (0.7, 0.7, 0.7)
        x, y, zc = (float(v) for v in vocab[k])
        ax3.scatter([x], [y], [zc], color=color, s=60)
        ax3.text(x, y, zc, ",".join(map(str, users)) or "unused", fontsize=8)
    ax3.set_title("learned prototypes (c = 3, z = 9, sigma = 0.3)")
    ax2 = fig.add_subplot(1, 2, 2)
    points = env9.landmarks.numpy()
    for i in range(9):
        ax2.scatter([points[i, 0]], [points[i, 1]], color=colors(i), s=80)
        ax2.annotate(f"{i} -> p{int(chosen[i])}", (points[i, 0], points[i, 1]), fontsize=8)
    ax2.scatter([0], [0], marker="x", color="black")
    ax2.set_aspect("equal")
    ax2.set_title("9-points landmarks (color = landmark)")
    return _save(fig, path)


def render_paths(actors: Sequence[nets.Actor], path: Path, seed: int = 0) -> Path:
    """Seeker paths (black) and end points (red) over 200 uniform-world episodes."""
    plt = _pyplot()
    env_u = particle.UniformWorld(FIGURE_ROWS["uniform"].world, channel_noise=False)
    paths = seeker_paths(actors, env_u, 200, seed).numpy()  # (200, 101, 2)
    fig, ax = plt.subplots(figsize=(5, 5))
    for line in paths:
        ax.plot(line[:, 0], line[:, 1], color="black", linewidth=0.4, alpha=0.5)
    ax.scatter(paths[:, -1, 0], paths[:, -1, 1], color="red", s=8, zorder=3)
    ax.set_aspect("equal")
    ax.set_title("uniform: seeker paths and end points (200 episodes)")
    return _save(fig, path)


def render_interpolation(actors: Sequence[nets.Actor], path: Path, seed: int = 0) -> Path:
    """Mean seeker destination for pairwise token interpolations at 10% steps (20 trials)."""
    plt = _pyplot()
    env_u = particle.UniformWorld(FIGURE_ROWS["uniform"].world, channel_noise=False)
    means = interpolated_destinations(actors, env_u, trials=20, steps=10, seed=seed)
    fig, ax = plt.subplots(figsize=(5, 5))
    ramp = plt.get_cmap("rainbow_r")
    for line in means.values():
        line_np = line.numpy()
        ax.plot(line_np[:, 0], line_np[:, 1], color="grey", linewidth=0.5)
        ax.scatter(line_np[:, 0], line_np[:, 1], c=[ramp(k / 10) for k in range(11)], s=14)
    ax.set_aspect("equal")
    ax.set_title("mean seeker destination, prototype interpolations\n0% (red) to 100% (purple)")
    return _save(fig, path)


def _save(fig: object, path: Path) -> Path:
    from matplotlib import pyplot as plt

    fig.savefig(path, dpi=110, bbox_inches="tight")  # type: ignore[attr-defined]
    plt.close(fig)  # type: ignore[arg-type]
    return path
