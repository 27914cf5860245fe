"""Self-play sweeps in the particle worlds: the paper's robustness and uniform tables.

A *team* is one MADDPG training run of one method (prototype, one-hot or continuous
communication) in one world setting with one seed (seed = trial index, as in the paper),
scored as its mean episode return over 500 evaluation episodes without channel noise and
with greedy (argmax / noiseless) policies. A table cell is the median and the standard
error (sample std / sqrt(n)) of its teams' scores.

Sweeps run teams in worker processes and append each finished team to a CSV file, so an
interrupted sweep resumes where it stopped.
"""

from __future__ import annotations

import copy
import csv
import logging
import math
import multiprocessing
import statistics
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import torch

from agents import comm, maddpg, nets, registry
from agents.envs import particle

log = logging.getLogger(__name__)

Method = Literal["proto", "one-hot", "cont"]
METHODS: tuple[Method, ...] = ("proto", "one-hot", "cont")
GUMBEL_TEMPERATURE = 0.1
"""The paper's agent-only Gumbel-softmax temperature."""
CSV_FIELDS = ("row", "method", "seed", "episodes", "reward", "wall_s")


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


@dataclass(frozen=True)
class SweepConfig:
    """A sweep over table rows, methods and seeds; defaults are the paper's protocol."""

    rows: tuple[str, ...] = tuple(ROWS_BY_KEY)
    """Row keys to run (see ``ROWS``)."""
    seeds: int = 5
    """Teams per cell; team i uses seed i."""
    eval_episodes: int = 500
    """Evaluation episodes per team (no channel noise, greedy policies)."""
    episode_scale: float = 1.0
    """Fraction of the paper's training episodes (for quick looks; 1.0 reproduces)."""
    workers: int = 2
    """Worker processes (teams train one per process, one thread each)."""
    buffer_size: int = 100_000
    """Replay buffer, in transitions (the uniform world's stated value; used for all)."""
    batch_size: int = 1024
    """Transitions per MADDPG update."""
    tau: float = 0.01
    """Agent-only soft-update rate."""
    threads: int = 1
    """Torch threads while a team trains (these MLPs are fastest on one)."""

    def __post_init__(self) -> None:
        unknown = [key for key in self.rows if key not in ROWS_BY_KEY]
        if unknown:
            raise ValueError(f"unknown row(s) {unknown}; expected some of {list(ROWS_BY_KEY)}")
        if min(self.seeds, self.eval_episodes, self.workers, self.threads) < 1:
            raise ValueError("seeds, eval_episodes, workers and threads must be >= 1")
        if not 0 < self.episode_scale <= 1:
            raise ValueError(f"episode_scale must be in (0, 1], got {self.episode_scale}")

    def episodes(self, row: Row) -> int:
        """Training episodes of a team in ``row``."""
        return max(row.episodes_per_update, round(row.episodes * self.episode_scale))


@dataclass(frozen=True)
class Job:
    """One team to train and score."""

    row: str
    method: Method
    seed: int
    sweep: SweepConfig

    @property
    def key(self) -> tuple[str, str, int, int]:
        """(row, method, seed, training episodes): what the CSV records a team under."""
        return (self.row, self.method, self.seed, self.sweep.episodes(ROWS_BY_KEY[self.row]))


@dataclass(frozen=True)
class TeamScore:
    """A finished team: its job's identity and its evaluation score."""

    row: str
    method: Method
    seed: int
    episodes: int
    reward: float
    """Mean episode return over the evaluation episodes (= minus the mean distance)."""
    wall_s: float
    """Training wall time in seconds."""


def make_head(method: Method, z: int, c: int, generator: torch.Generator) -> torch.nn.Module:
    """The communication head of one agent: prototype (z tokens in c dims), one-hot, cont."""
    if method == "proto":
        return comm.PrototypeHead(z, c, GUMBEL_TEMPERATURE, generator=generator)
    if method == "one-hot":
        return comm.OneHotHead(c, GUMBEL_TEMPERATURE)
    if method == "cont":
        return comm.ContinuousHead(c)
    raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")


def make_team(
    env: particle.ParticleWorld, method: Method, z: int, generator: torch.Generator
) -> list[nets.Actor]:
    """One actor per agent of ``env``; speaking agents get a ``method`` head."""
    actors = []
    for spec in env.agents:
        head = make_head(method, z, spec.comm_dim, generator) if spec.comm_dim else None
        actors.append(nets.Actor(spec.obs_dim, head, spec.action_dim, spec.action_kind))
    return actors


def evaluate(
    env: particle.ParticleWorld, actors: Sequence[nets.Actor], episodes: int, seed: int
) -> float:
    """Mean episode return of greedy policies over ``episodes`` (env without noise)."""
    returns = maddpg.rollout(
        env, actors, episodes, torch.Generator().manual_seed(seed), greedy=True
    )
    return float(returns.mean())


EVAL_SEED_OFFSET = 1_000_000
"""Evaluation episodes use seed + this, checkpoint selection seed + 2 * this."""


def train_team(
    row: Row,
    method: Method,
    seed: int,
    sweep: SweepConfig,
    on_round: maddpg.RoundCallback | None = None,
) -> tuple[list[nets.Actor], TeamScore]:
    """Train one team with MADDPG and score it on noiseless evaluation episodes.

    ``torch.nn`` layers draw their initial weights from torch's global generator, so the
    whole run happens inside ``torch.random.fork_rng`` seeded with ``seed``: a team is
    reproducible and the caller's global random state is left untouched. Torch's thread
    count is set to ``sweep.threads`` for the run and restored afterwards.
    """
    if method not in row.paper:
        raise ValueError(f"row {row.key} compares {', '.join(row.paper)}, not {method!r}")
    threads = torch.get_num_threads()
    torch.set_num_threads(sweep.threads)
    try:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return _train_team(row, method, seed, sweep, on_round)
    finally:
        torch.set_num_threads(threads)


def _train_team(
    row: Row,
    method: Method,
    seed: int,
    sweep: SweepConfig,
    on_round: maddpg.RoundCallback | None,
) -> tuple[list[nets.Actor], TeamScore]:
    world = row.world_for(method)
    env = particle.make_world(world, channel_noise=True)
    eval_env = particle.make_world(world, channel_noise=False)
    generator = torch.Generator().manual_seed(seed)
    actors = make_team(env, method, row.z, generator)
    episodes = sweep.episodes(row)
    cfg = maddpg.MADDPGConfig(
        episodes=episodes,
        episodes_per_update=row.episodes_per_update,
        batch_size=sweep.batch_size,
        buffer_size=sweep.buffer_size,
        tau=sweep.tau,
    )
    keeper = _BestCheckpoint(actors, eval_env, row.best_checkpoint_every.get(method), row, sweep)

    def callback(round_index: int, reward: float) -> None:
        keeper((round_index + 1) * row.episodes_per_update, seed)
        if on_round is not None:
            on_round(round_index, reward)

    result = maddpg.train(env, actors, cfg, generator, on_round=callback)
    keeper.restore()
    score = evaluate(eval_env, actors, sweep.eval_episodes, seed + EVAL_SEED_OFFSET)
    return actors, TeamScore(row.key, method, seed, episodes, score, result.wall_s)


class _BestCheckpoint:
    """Keeps the best-scoring weights seen every ``every`` episodes (None: keep the last)."""

    def __init__(
        self,
        actors: list[nets.Actor],
        env: particle.ParticleWorld,
        every: int | None,
        row: Row,
        sweep: SweepConfig,
    ) -> None:
        self.actors, self.env, self.sweep = actors, env, sweep
        self.every = max(1, round(every * sweep.episode_scale)) if every else None
        self.best: tuple[float, list[dict[str, torch.Tensor]]] | None = None

    def __call__(self, episodes_done: int, seed: int) -> None:
        if self.every is None or episodes_done % self.every:
            return
        score = evaluate(
            self.env, self.actors, self.sweep.eval_episodes, seed + 2 * EVAL_SEED_OFFSET
        )
        log.info("checkpoint at %d episodes: %.1f", episodes_done, score)
        if self.best is None or score > self.best[0]:
            self.best = (score, [copy.deepcopy(a.state_dict()) for a in self.actors])

    def restore(self) -> None:
        if self.best is not None:
            for actor, state in zip(self.actors, self.best[1], strict=True):
                actor.load_state_dict(state)


def run_job(job: Job) -> TeamScore:
    """Worker entry point: one team."""
    _, score = train_team(ROWS_BY_KEY[job.row], job.method, job.seed, job.sweep)
    return score


def jobs_for(sweep: SweepConfig) -> list[Job]:
    """Every (row, method, seed) of the sweep, seed-major so every cell fills evenly."""
    return [
        Job(key, method, seed, sweep)
        for seed in range(sweep.seeds)
        for key in sweep.rows
        for method in ROWS_BY_KEY[key].paper
    ]


def read_scores(path: Path) -> list[TeamScore]:
    """Teams already recorded in a sweep CSV (missing file: none)."""
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames is None or tuple(reader.fieldnames) != CSV_FIELDS:
            raise ValueError(
                f"{path} is not a sweep CSV (expected columns {', '.join(CSV_FIELDS)})"
            )
        return [
            TeamScore(
                r["row"], r["method"], int(r["seed"]), int(r["episodes"]),  # type: ignore[arg-type]
                float(r["reward"]), float(r["wall_s"]),
            )
            for r in reader
        ]  # fmt: skip


def _append(path: Path, score: TeamScore) -> None:
    new = not path.exists()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CSV_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow({k: v for k, v in asdict(score).items() if k in CSV_FIELDS})


def run_sweep(
    sweep: SweepConfig, path: Path, progress: Callable[[TeamScore, int, int], None] | None = None
) -> list[TeamScore]:
    """Train every team not yet in ``path`` (resumable), appending each as it finishes.

    Returns: every recorded team of the sweep's jobs (old and new).
    """
    done = {(s.row, s.method, s.seed, s.episodes): s for s in read_scores(path)}
    jobs = jobs_for(sweep)
    todo = [job for job in jobs if job.key not in done]
    log.info(
        "%d of %d teams already in %s; training %d",
        len(jobs) - len(todo),
        len(jobs),
        path,
        len(todo),
    )
    results = _map(todo, sweep.workers)
    for count, score in enumerate(results, start=1):
        _append(path, score)
        done[(score.row, score.method, score.seed, score.episodes)] = score
        if progress is not None:
            progress(score, count, len(todo))
    return [done[job.key] for job in jobs if job.key in done]


def _map(jobs: list[Job], workers: int) -> Iterable[TeamScore]:
    if workers == 1 or len(jobs) <= 1:
        yield from (run_job(job) for job in jobs)
        return
    context = multiprocessing.get_context("spawn")
    with context.Pool(min(workers, len(jobs))) as pool:
        yield from pool.imap_unordered(run_job, jobs)


@dataclass(frozen=True)
class Cell:
    """Median and standard error of one (row, method) over its teams."""

    median: float
    stderr: float
    teams: int


def summarize(scores: Iterable[TeamScore]) -> dict[tuple[str, str], Cell]:
    """(row, method) -> Cell; the standard error is the sample std / sqrt(n)."""
    groups: dict[tuple[str, str], list[float]] = {}
    for score in scores:
        groups.setdefault((score.row, score.method), []).append(score.reward)
    cells = {}
    for key, values in groups.items():
        se = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
        cells[key] = Cell(statistics.median(values), se, len(values))
    return cells


def format_tables(cells: dict[tuple[str, str], Cell], rows: Sequence[str]) -> str:
    """Both tables as text, each method's median (standard error) n=teams beside the paper's."""
    lines: list[str] = []
    layout: tuple[tuple[str, tuple[Method, ...]], ...] = (
        ("robustness", ("proto", "one-hot")),
        ("uniform", ("cont", "proto", "one-hot")),
    )
    for table, methods in layout:
        chosen = [ROWS_BY_KEY[k] for k in rows if ROWS_BY_KEY[k].table == table]
        if not chosen:
            continue
        lines.append(f"{table} table: median (standard error) over n teams, beside the paper's")
        header = "".join(f"{m:<20s}{'paper':<14s}" for m in methods)
        lines.append(f"{'env  dist.  sigma  c':22s}{header}".rstrip())
        for row in chosen:
            parts = []
            for method in methods:
                cell = cells.get((row.key, method))
                ours = _format_cell(cell)
                median, se = row.paper[method]
                parts.append(f"{ours:<20s}{f'{median:g} ({se:g})':<14s}")
            lines.append(f"{row.label:22s}" + "".join(parts).rstrip())
        lines.append("")
    return "\n".join(lines).rstrip()


def _format_cell(cell: Cell | None) -> str:
    if cell is None:
        return "-"
    se = f"{cell.stderr:.1f}" if cell.teams > 1 else "-"  # one team has no standard error
    return f"{cell.median:.1f} ({se}) n={cell.teams}"


# --- figures ----------------------------------------------------------------------------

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


TEAM_KIND = "selfplay"
"""Registry kind of saved self-play teams (kept apart from the service's reference-game teams)."""


def team_name(row: Row, method: Method, seed: int, episodes: int) -> str:
    """Registry name of a saved team, e.g. "selfplay-uniform-proto-s0-e5000"."""
    return f"selfplay-{row.key}-{method}-s{seed}-e{episodes}"


def save_team(row: Row, actors: Sequence[nets.Actor], score: TeamScore) -> registry.Artifact:
    """Store a team's weights under models/selfplay/ with its setting and score."""
    tensors = {
        f"agent{i}.{key}": value
        for i, actor in enumerate(actors)
        for key, value in actor.state_dict().items()
    }
    config = {
        "row": row.key,
        "method": score.method,
        "seed": score.seed,
        "episodes": score.episodes,
    }
    return registry.save(
        TEAM_KIND,
        team_name(row, score.method, score.seed, score.episodes),
        tensors,
        config,
        {"reward": score.reward, "wall_s": score.wall_s},
    )


def load_team(
    row: Row, method: Method, seed: int, episodes: int
) -> tuple[list[nets.Actor], TeamScore]:
    """Rebuild a saved team; raises registry.ArtifactError when it is not installed."""
    meta, tensors = registry.load(f"{TEAM_KIND}/{team_name(row, method, seed, episodes)}")
    env = particle.make_world(row.world_for(method), channel_noise=False)
    actors = make_team(env, method, row.z, torch.Generator().manual_seed(seed))
    for i, actor in enumerate(actors):
        prefix = f"agent{i}."
        actor.load_state_dict(
            {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
        )
    metrics = meta.metrics
    score = TeamScore(
        row.key, method, seed, episodes, float(metrics["reward"]), float(metrics["wall_s"])
    )
    return actors, score


def figure_teams(
    episode_scale: float = 1.0, seed: int = 0, retrain: bool = False
) -> dict[str, tuple[list[nets.Actor], TeamScore]]:
    """The prototype teams the figures show (9-points sigma = 0.3; uniform).

    Loaded from the registry when saved before (and ``retrain`` is False); otherwise
    trained and saved.
    """
    sweep = SweepConfig(rows=("uniform",), episode_scale=episode_scale)
    teams = {}
    for name, row in FIGURE_ROWS.items():
        episodes = sweep.episodes(row)
        try:
            if retrain:
                raise registry.ArtifactError("retraining requested")
            teams[name] = load_team(row, "proto", seed, episodes)
            log.info("loaded %s", team_name(row, "proto", seed, episodes))
        except registry.ArtifactError:
            teams[name] = train_team(row, "proto", seed, sweep)
            save_team(row, *teams[name])
    return teams


def render_figures(
    teams: dict[str, tuple[list[nets.Actor], TeamScore]], out_dir: Path, seed: int = 0
) -> list[Path]:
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
