"""Sweeps: many teams trained and evaluated in parallel, one CSV row per team.

Kinds (the paper's tables), each a row of :data:`KINDS`:
    zero-shot      cont-bert, proto-bert, proto-hand, one-hot x 24 holdouts x seeds
    ablation       proto-bert with noise (sigma 0.05) or none, R = paper or identity
    grounding1000  cont-bert, proto-bert, one-hot with 1,000 supervised examples
    binary         cont-bert, proto-bert evaluated with "animal"/"vehicle" labels
    human-study    the five proto-free human-study models (all classes, c = 2)

Sweeps run on :mod:`agents.runner`: resumable (rows already in the CSV, by key, are
skipped), refusing a CSV made with other settings, on local worker processes or Ray.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import socket
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, model_validator

from agents import direct as directs
from agents import evaluation, registry, runner
from agents import team as teams
from agents.config import settings
from agents.envs.reference import all_holdouts
from agents.errors import ArtifactError
from agents.methods import METHODS, MethodName

log = logging.getLogger(__name__)

COLUMNS: tuple[str, ...] = evaluation.CONDITIONS  # the paper's six table columns
Holdout = tuple[str, str]

# The paper's tables: mean % (standard error), in COLUMNS order; None where not reported.
Cell = tuple[float, float] | None
PAPER: dict[str, dict[str, list[Cell]]] = {
    "zero-shot": {
        "Cont (BERT)": [(91, 0.7), (55, 1.0), (91, 0.7), (68, 1.0), (73, 0.4), (53, 0.6)],
        "Proto (BERT)": [(93, 0.7), (58, 1.0), (93, 0.7), (66, 0.9), (70, 0.4), (56, 0.6)],
        "Proto (Hand)": [(75, 1.1), (62, 1.2), (80, 0.6), (58, 1.0), None, None],
        "One-hot": [(96, 0.2), (50, 0.8), (96, 0.2), (69, 1.0), None, None],
    },
    "grounding1000": {
        "Cont (BERT)": [(92, 0.7), (55, 0.9), (93, 0.7), (67, 1.0), (72, 0.3), (52, 0.6)],
        "Proto (BERT)": [(94, 0.5), (57, 1.0), (92, 0.8), (67, 1.0), (75, 0.3), (57, 0.5)],
        "One-hot": [(98, 0.2), (50, 0.4), (96, 0.4), (68, 0.9), None, None],
    },
    "ablation": {
        "noise yes, R != I": [(93, 0.7), (58, 1.0), (93, 0.7), (66, 0.9), (70, 0.4), (56, 0.6)],
        "noise yes, R = I": [(96, 0.4), (53, 1.0), (96, 0.4), (68, 1.0), (76, 0.2), (54, 0.7)],
        "noise no, R != I": [(91, 0.7), (55, 1.0), (91, 0.7), (65, 1.0), (71, 0.4), (54, 0.5)],
        "noise no, R = I": [(96, 0.4), (53, 0.8), (96, 0.4), (67, 1.0), (74, 0.3), (53, 0.5)],
    },
    "binary": {
        "Cont (BERT)": [(91, 0.7), (55, 1.0)],
        "Cont (BERT) - binary": [(59, 0.2), (56, 1.0)],
        "Proto (BERT)": [(93, 0.7), (58, 1.0)],
        "Proto (BERT) - binary": [(61, 0.3), (60, 1.0)],
    },
}


# --- the sweep kinds, as data --------------------------------------------------------------


@dataclass(frozen=True)
class Variant:
    """One group of a table: a method and how its recipe differs from the kind's."""

    method: MethodName
    group: str = ""
    """The table row its teams count towards (default: the method's label)."""
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """TeamConfig fields that differ from the kind's recipe."""

    @property
    def label(self) -> str:
        return self.group or METHODS[self.method].label


def holdout_recipe(seed: int, holdout: Holdout | None) -> teams.TeamConfig:
    """The paper's zero-shot recipe for one holdout."""
    return teams.TeamConfig(holdout=holdout, seed=seed)


def human_study_recipe(seed: int, holdout: Holdout | None) -> teams.TeamConfig:
    """The human-study recipe (all ten classes)."""
    return teams.human_study_config(seed)


@dataclass(frozen=True)
class Kind:
    """One table: its variants and the recipe they change."""

    variants: tuple[Variant, ...]
    recipe: Callable[[int, Holdout | None], teams.TeamConfig] = holdout_recipe
    per_holdout: bool = True
    """One team per holdout and seed; False: one per seed, on all ten classes."""
    save_every_seed: bool = False
    """``save_teams`` saves every seed's team (else only seed 0's)."""


def _ablation(sigma: float, reward: str) -> Variant:
    noise = "yes" if sigma else "no"
    relation = "!=" if reward == "paper" else "="
    overrides = {"sigma": sigma, "reward": reward}
    return Variant("proto-bert", f"noise {noise}, R {relation} I", overrides)


KindName = Literal["zero-shot", "ablation", "grounding1000", "binary", "human-study"]
KINDS: dict[KindName, Kind] = {
    "zero-shot": Kind(
        tuple(Variant(m) for m in ("cont-bert", "proto-bert", "proto-hand", "onehot"))
    ),
    "ablation": Kind(
        tuple(
            _ablation(s, r)
            for s, r in ((0.05, "paper"), (0.05, "identity"), (0.0, "paper"), (0.0, "identity"))
        )
    ),
    "grounding1000": Kind(
        tuple(
            Variant(m, overrides={"grounding_examples": 1000})
            for m in ("cont-bert", "proto-bert", "onehot")
        )
    ),
    "binary": Kind((Variant("cont-bert"), Variant("proto-bert"))),
    "human-study": Kind(
        (Variant("proto-free"),), human_study_recipe, per_holdout=False, save_every_seed=True
    ),
}


@dataclass(frozen=True)
class Job:
    """One team of a sweep."""

    team: teams.TeamConfig
    group: str
    """The table row this team counts towards."""
    trainer: teams.Trainer = "maddpg"
    """"maddpg" (the paper's) or "direct" (:mod:`agents.direct`)."""
    direct: directs.DirectConfig | None = None
    """The direct trainer's settings (None: its defaults)."""
    save: bool = False
    """Keep the trained team in the models directory."""

    @property
    def key(self) -> str:
        """Unique within a sweep: recipe name plus the settings that vary."""
        t = self.team
        settings = f"sigma{t.sigma:g}-{t.reward}-g{t.grounding_examples}"
        if self.trainer == "maddpg":
            return f"{teams.team_name(t)}-{settings}-e{t.episodes}"
        key = f"{teams.team_name(t, 'direct')}-{settings}"
        if self.direct not in (None, directs.DirectConfig()):
            chosen = json.dumps(asdict(self.direct), sort_keys=True).encode()
            key += "-d" + hashlib.sha256(chosen).hexdigest()[:8]
        return key


@settings
class SweepConfig:
    """Which teams a sweep trains; defaults are the paper's full tables."""

    kind: KindName = "zero-shot"
    """The table: one of KINDS."""
    seeds: Annotated[int, Field(ge=1)] = 5
    """Teams per holdout (seeds 0..seeds-1)."""
    holdouts: Annotated[int, Field(ge=1, le=24)] = 24
    """Use the first this-many of the 24 (animal, vehicle) pairs."""
    episodes: Annotated[int, Field(ge=1)] | None = None
    """Override the self-play episodes (None: the paper's)."""
    trials: Annotated[int, Field(ge=1)] = evaluation.TRIALS
    """Evaluation trials per condition."""
    save_teams: bool = False
    """Also save every seed-0 team (and every human-study team) to the models directory."""
    methods: tuple[MethodName, ...] | None = None
    """Only these methods (None: all of the table's)."""
    trainer: teams.Trainer = "maddpg"
    """"maddpg" (the paper's) or "direct"."""
    direct: directs.DirectConfig | None = None
    """The direct trainer's settings (None: its defaults)."""

    @model_validator(mode="after")
    def _trainer_settings_match(self) -> SweepConfig:
        if self.trainer == "direct" and self.episodes is not None:
            raise ValueError("episodes apply to MADDPG; set the direct trainer's steps instead")
        if self.trainer == "maddpg" and self.direct is not None:
            raise ValueError("direct settings need the direct trainer (trainer=direct)")
        return self


def jobs(cfg: SweepConfig) -> list[Job]:
    """Every team of the sweep, in a fixed order (seed-major, so early rows cover all)."""
    kind = KINDS[cfg.kind]
    pairs: list[Holdout | None] = (
        list(all_holdouts()[: cfg.holdouts]) if kind.per_holdout else [None]
    )
    variants = [v for v in kind.variants if cfg.methods is None or v.method in cfg.methods]
    out: list[Job] = []
    for seed in range(cfg.seeds):
        for pair in pairs:
            for variant in variants:
                team = replace(kind.recipe(seed, pair), method=variant.method, **variant.overrides)
                if cfg.episodes is not None:
                    team = replace(team, episodes=cfg.episodes)
                save = cfg.save_teams and (seed == 0 or kind.save_every_seed)
                out.append(Job(team, variant.label, cfg.trainer, cfg.direct, save))
    return out


# --- one team ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Context:
    """What every team of a run needs: features, label tokens, embedders, captions."""

    train: tuple[np.ndarray, np.ndarray]
    test: tuple[np.ndarray, np.ndarray]
    label_tokens: dict[str, np.ndarray]
    embed: dict[str, Callable[[list[str]], np.ndarray]]
    captions: dict[int, list[str]] | None
    models: Path | None


@functools.cache
def load_context(models: Path | None, captions: Path | None) -> Context:
    """Load the committed features and both language embedders once per process.

    Reads ``features/cifar10`` and ``language/pca`` from ``models`` and the captions CSV:
    what every machine that trains teams needs (not the CIFAR-10 images).
    """
    from agents import features, language

    feats = features.load_features(models)
    embedders = {name: language.load_embedder(name, models) for name in ("bert", "hand")}
    return Context(
        train=(feats.train, feats.train_labels),
        test=(feats.test, feats.test_labels),
        label_tokens={name: language.label_tokens(e) for name, e in embedders.items()},
        embed={name: e.embed for name, e in embedders.items()},
        captions=evaluation.load_captions(captions) if captions else None,
        models=models,
    )


def run_team(
    cfg: teams.TeamConfig,
    context: Context,
    trials: int = evaluation.TRIALS,
    save: bool = False,
    trainer: str = "maddpg",
    direct: directs.DirectConfig | None = None,
) -> tuple[dict[str, Any], teams.Team]:
    """Train (with "maddpg" or "direct"), evaluate and optionally save one team."""
    embedder = METHODS[cfg.method].embedder
    tokens = context.label_tokens[embedder] if embedder else None
    trained = directs.train(cfg, *context.train, tokens, trainer, direct)
    started = time.perf_counter()
    team = trained.team
    if METHODS[cfg.method].head == "learned-prototype":  # its class tokens are what it says
        team = replace(team, class_tokens=teams.most_frequent_tokens(team, *context.test))
    results = evaluation.evaluate(
        team,
        *context.test,
        context.captions,
        context.embed[embedder] if embedder else None,
        trials=trials,
        seed=0,
    )
    metrics: dict[str, Any] = {
        **{k: round(v, 4) for k, v in results.items()},
        "train_reward": round(trained.train_reward, 4),
        "pretrain_epochs": int(trained.pretrain["epochs"]),
        "train_s": round(trained.wall_s, 2),
        "eval_s": round(time.perf_counter() - started, 2),
    }
    if save:
        team = teams.save_team(team, metrics, context.models)
    return metrics, team


def team_artifact(team: teams.Team, metrics: dict[str, Any]) -> runner.Artifact:
    """The team as the artifact :func:`agents.team.save_team` writes, for the driver to save."""
    with tempfile.TemporaryDirectory(prefix="protocomm-team-") as scratch:
        saved = teams.save_team(team, metrics, Path(scratch))
        meta, tensors = registry.load(saved.id, root=Path(scratch))
    return runner.Artifact(meta.kind, meta.name, tensors, meta.config, meta.metrics)


@dataclass(frozen=True)
class Task:
    """A job with what a worker needs to run it (the runner's job)."""

    job: Job
    models: Path
    """The driver's models directory: every node reads the features and PCA at this path."""
    captions: Path | None
    trials: int
    features_sha256: str
    """The driver's image features, which every node must hold."""

    @property
    def key(self) -> str:
        return self.job.key


def train_and_evaluate(task: Task) -> runner.Outcome:
    """One team, in a worker: its CSV row, and its weights when the job keeps them."""
    job = task.job
    features = registry.find("features/cifar10", task.models)
    if features.sha256 != task.features_sha256:
        raise ArtifactError(
            f"{features.path} on {socket.gethostname()} is not the driver's image features "
            f"({features.sha256[:12]}, the driver's {task.features_sha256[:12]}); "
            "copy the driver's models folder to every node"
        )
    context = load_context(task.models, task.captions)
    metrics, team = run_team(job.team, context, task.trials, False, job.trainer, job.direct)
    artifacts = (team_artifact(team, metrics),) if job.save else ()
    return runner.Outcome(_row(job, metrics), artifacts)


# --- the sweep -----------------------------------------------------------------------------


ROW_FIELDS = (
    "key",
    "group",
    "method",
    "trainer",
    "animal",
    "vehicle",
    "seed",
    "sigma",
    "reward",
    "examples",
    "episodes",
    "listener_grounding",
    *COLUMNS,
    "binary_in",
    "binary_out",
    "train_reward",
    "pretrain_epochs",
    "train_s",
    "eval_s",
)


def _row(job: Job, metrics: dict[str, Any]) -> dict[str, Any]:
    t = job.team
    row = {
        "key": job.key,
        "group": job.group,
        "method": t.method,
        "trainer": job.trainer,
        "animal": t.holdout[0] if t.holdout else "",
        "vehicle": t.holdout[1] if t.holdout else "",
        "seed": t.seed,
        "sigma": t.sigma,
        "reward": t.reward,
        "examples": t.grounding_examples,
        "episodes": t.episodes,
        "listener_grounding": t.listener_grounding if job.trainer == "maddpg" else "",
    }
    row.update({k: metrics.get(k, "") for k in ROW_FIELDS if k not in row})
    return row


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def recorded_settings(cfg: SweepConfig, models: Path, captions: Path | None) -> dict[str, Any]:
    """What every row of a sweep's CSV shares; the scope (seeds, holdouts, methods) may grow."""
    direct = (cfg.direct or directs.DirectConfig()) if cfg.trainer == "direct" else None
    return {
        "kind": cfg.kind,
        "trials": cfg.trials,
        "trainer": cfg.trainer,
        "episodes": cfg.episodes,
        "direct": asdict(direct) if direct else None,
        "features_sha256": registry.find("features/cifar10", models).sha256,
        "captions": str(captions.resolve()) if captions else None,
        "captions_sha256": _sha256(captions) if captions else None,
    }


def describe_row(row: Mapping[str, Any]) -> str:
    """One line per finished team: its key, scores and training time."""
    return (
        f"{row['key']}: label in {row['label_in']} out {row['label_out']}"
        f" self in {row['self_in']} ({row['train_s']} s)"
    )


def run(
    cfg: SweepConfig,
    out: Path,
    models: Path | None = None,
    captions: Path | None = None,
    executor: runner.ExecutorConfig = runner.LOCAL,
    describe: Callable[[Mapping[str, Any]], str] | None = None,
) -> list[dict[str, str]]:
    """Run the sweep's missing teams, appending one CSV row each; returns its teams' rows.

    Args:
        out: the CSV; rows whose key it already holds are skipped (resume). A CSV with
            other columns, or made with other settings (:func:`recorded_settings`), is refused.
        models: models directory (features, language PCA; saved teams); None: the default.
        captions: ``class,text`` CSV for the Caption columns (None: no Caption columns).
        executor: local worker processes or a Ray cluster.
        describe: a line to print per finished team (e.g. :func:`describe_row`).
    """
    models = models or registry.models_dir()
    settings = recorded_settings(cfg, models, captions)
    features = settings["features_sha256"]
    tasks = [Task(job, models, captions, cfg.trials, features) for job in jobs(cfg)]
    return runner.run(
        tasks, train_and_evaluate, out, ROW_FIELDS, settings, executor,
        describe=describe, models=models,
    )  # fmt: skip


# --- the table -----------------------------------------------------------------------------


def summarize(values: list[float]) -> tuple[float, float] | None:
    """Mean and standard error in percent, or None for no values."""
    if not values:
        return None
    array = np.asarray(values, dtype=float) * 100
    se = float(array.std(ddof=1) / math.sqrt(len(array))) if len(array) > 1 else 0.0
    return float(array.mean()), se


def _cell(value: tuple[float, float] | None) -> str:
    return "" if value is None else f"{value[0]:.0f}% ({value[1]:.1f})"


def table(kind: str, rows: list[dict[str, str]]) -> str:
    """A Markdown table: per group, ours and the paper's mean % (standard error)."""
    binary = kind == "binary"
    columns = ["label_in", "label_out"] if binary else list(COLUMNS)
    groups: dict[str, list[dict[str, str]]] = {}
    for row in rows:
        groups.setdefault(row["group"], []).append(row)
        if binary:
            groups.setdefault(f"{row['group']} - binary", []).append(
                {**row, "label_in": row["binary_in"], "label_out": row["binary_out"]}
            )
    header = ["Method", "teams", *(c.replace("_", " ").title() for c in columns)]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    paper = PAPER.get(kind, {})
    for group in sorted(groups, key=lambda g: (list(paper).index(g) if g in paper else 99, g)):
        members = groups[group]
        ours = [
            summarize([float(r[c]) for r in members if r.get(c) not in (None, "")]) for c in columns
        ]
        lines.append(f"| {group} (ours) | {len(members)} | " + " | ".join(map(_cell, ours)) + " |")
        if group in paper:
            cells = [_cell(v) for v in paper[group]]
            lines.append(f"| {group} (paper) | 120 | " + " | ".join(cells) + " |")
    wall = [float(r["train_s"]) for r in rows if r.get("train_s")]
    if wall:
        lines.append("")
        lines.append(
            f"train time per team: mean {np.mean(wall):.1f} s, max {np.max(wall):.1f} s "
            f"over {len(wall)} teams (paper: about 90 s per team on an RTX 2080 desktop)"
        )
    return "\n".join(lines)
