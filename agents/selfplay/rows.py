"""The rows of the paper's particle-world tables: a world setting and the methods it compares."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

from agents.envs import particle

Method = Literal["proto", "one-hot", "cont"]
METHODS: tuple[Method, ...] = ("proto", "one-hot", "cont")


@dataclass(frozen=True)
class Row:
    """One row of a paper table: a world setting and the methods compared in it."""

    key: str
    """Short identifier, e.g. "tri-unif"."""
    table: Literal["robustness", "uniform"]
    """Which table of the paper the row belongs to."""
    label: str
    """How the row is printed (Env., Dist., sigma, c)."""
    world: particle.ParticleConfig
    """The world every team of this row trains in (c is the prototype agents' c)."""
    z: int
    """Prototypes of the prototype agents."""
    one_hot_c: int
    """Channel dimensions (= tokens) of the one-hot agents: the row's c in the robustness
    table, z (5) in the uniform world."""
    episodes: int
    """Training episodes (the paper's)."""
    episodes_per_update: int
    """Episodes between MADDPG updates."""
    paper: dict[Method, tuple[float, float]]
    """The paper's (median, standard error) per method."""
    best_checkpoint_every: dict[Method, int] = field(default_factory=dict)
    """Methods scored at their best checkpoint, saved every this many episodes."""

    def world_for(self, method: Method) -> particle.ParticleConfig:
        """The world as ``method``'s agents see it (one-hot agents: c = ``one_hot_c``)."""
        if method == "one-hot":
            return replace(self.world, c=self.one_hot_c)
        return self.world


def _target_row(
    key: str,
    label: str,
    world: particle.ParticleConfig,
    z: int,
    episodes: int,
    paper: tuple[tuple[float, float], tuple[float, float]],
    best_one_hot: int | None = None,
) -> Row:
    return Row(
        key=key,
        table="robustness",
        label=label,
        world=world,
        z=z,
        one_hot_c=world.c,
        episodes=episodes,
        episodes_per_update=2,
        paper={"proto": paper[0], "one-hot": paper[1]},
        best_checkpoint_every={"one-hot": best_one_hot} if best_one_hot else {},
    )


ROWS: tuple[Row, ...] = (
    _target_row(
        "tri-unif",
        "Tri.  Unif.  0.9  9",
        particle.ParticleConfig("triangle", c=9, sigma=0.9),
        z=3,
        episodes=10_000,
        paper=((-124, 12), (-201, 10)),
    ),
    _target_row(
        "tri-skew",
        "Tri.  Skew.  0.9  9",
        particle.ParticleConfig("triangle", c=9, sigma=0.9, prior=particle.SKEWED_PRIOR),
        z=3,
        episodes=10_000,
        paper=((-100, 4), (-136, 9)),
    ),
    _target_row(
        "9p-c3",
        "9-P.  Unif.  0.0  3",
        particle.ParticleConfig("nine-points", c=3, sigma=0.0),
        z=9,
        episodes=5_000,
        paper=((-60, 7), (-96, 10)),
        best_one_hot=1000,
    ),
    _target_row(
        "9p-c9",
        "9-P.  Unif.  0.0  9",
        particle.ParticleConfig("nine-points", c=9, sigma=0.0),
        z=9,
        episodes=5_000,
        paper=((-65, 2), (-66, 6)),
    ),
    _target_row(
        "9p-s05",
        "9-P.  Unif.  0.5  9",
        particle.ParticleConfig("nine-points", c=9, sigma=0.5),
        z=9,
        episodes=5_000,
        paper=((-100, 10), (-132, 2)),
    ),
    Row(
        key="uniform",
        table="uniform",
        label="Uniform  0.0  3",
        world=particle.ParticleConfig("uniform", c=3, sigma=0.0),
        z=5,
        one_hot_c=5,
        episodes=5_000,
        episodes_per_update=1,
        paper={"cont": (-97.8, 3.8), "proto": (-113.6, 3.8), "one-hot": (-111.8, 3.4)},
    ),
)
ROWS_BY_KEY = {row.key: row for row in ROWS}

FIGURE_ROWS: dict[str, Row] = {
    "prototypes": replace(
        ROWS_BY_KEY["9p-c3"],
        key="9p-c3-s03",
        label="9-P.  Unif.  0.3  3",
        world=particle.ParticleConfig("nine-points", c=3, sigma=0.3),
    ),
    "uniform": ROWS_BY_KEY["uniform"],
}
"""The teams the figures need: 9-points c = 3, z = 9, sigma = 0.3, and uniform prototypes."""
