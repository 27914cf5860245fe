"""Sweeps: many teams trained and evaluated in parallel, one CSV row per team.

Kinds (the paper's tables):
    zero-shot      cont-bert, proto-bert, proto-hand, one-hot x 24 holdouts x seeds
    ablation       proto-bert with noise (sigma 0.05) or none, R = paper or identity
    grounding1000  cont-bert, proto-bert, one-hot with 1,000 supervised examples
    binary         cont-bert, proto-bert evaluated with "animal"/"vehicle" labels
    human-study    the five proto-free human-study models (all classes, c = 2)

Sweeps are resumable: rows already in the CSV (by key) are skipped. Workers are
separate processes, each with one torch thread.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import json
import logging
import math
import multiprocessing
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents import direct as directs
from agents import evaluation, registry
from agents import team as teams
from agents.envs.reference import all_holdouts

log = logging.getLogger(__name__)

KINDS: tuple[str, ...] = ("zero-shot", "ablation", "grounding1000", "binary", "human-study")
COLUMNS: tuple[str, ...] = evaluation.CONDITIONS  # the paper's six table columns
LABEL_NAMES = {
    "cont-bert": "Cont (BERT)",
    "proto-bert": "Proto (BERT)",
    "proto-hand": "Proto (Hand)",
    "onehot": "One-hot",
    "proto-free": "Proto (free, human study)",
}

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


@dataclass(frozen=True)
class Job:
    """One team of a sweep."""

    team: teams.TeamConfig
    group: str
    """The table row this team counts towards."""
    trainer: str = "maddpg"
    """"maddpg" (the paper's) or "direct" (:mod:`agents.direct`)."""
    direct: directs.DirectConfig | None = None
    """The direct trainer's settings (None: its defaults)."""

    @property
    def key(self) -> str:
        """Unique within a sweep: recipe name plus the settings that vary."""
        t = self.team
        settings = f"sigma{t.sigma:g}-{t.reward}-g{t.grounding_examples}"
        if self.trainer == "maddpg":
            return f"{t.name}-{settings}-e{t.episodes}"
        key = f"{directs.direct_name(t)}-{settings}"
        if self.direct not in (None, directs.DirectConfig()):
            chosen = json.dumps(asdict(self.direct), sort_keys=True).encode()
            key += "-d" + hashlib.sha256(chosen).hexdigest()[:8]
        return key


@dataclass(frozen=True)
class SweepConfig:
    """Which teams a sweep trains; defaults are the paper's full tables."""

    kind: str = "zero-shot"
    """One of KINDS."""
    seeds: int = 5
    """Teams per holdout (seeds 0..seeds-1)."""
    holdouts: int = 24
    """Use the first this-many of the 24 (animal, vehicle) pairs."""
    episodes: int | None = None
    """Override the self-play episodes (None: the paper's)."""
    trials: int = evaluation.TRIALS
    """Evaluation trials per condition."""
    workers: int = 2
    """Parallel worker processes."""
    save_teams: bool = False
    """Also save every seed-0 team (and every human-study team) to the models directory."""
    methods: tuple[str, ...] | None = None
    """Only these methods (None: all of the table's)."""
    trainer: str = "maddpg"
    """"maddpg" (the paper's) or "direct"."""
    direct: directs.DirectConfig | None = None
    """The direct trainer's settings (None: its defaults)."""

    def __post_init__(self) -> None:
        if self.trainer not in directs.TRAINERS:
            raise ValueError(
                f"unknown trainer {self.trainer!r}; expected one of {', '.join(directs.TRAINERS)}"
            )
        if self.trainer == "direct" and self.episodes is not None:
            raise ValueError("episodes apply to MADDPG; set the direct trainer's steps instead")
        if self.kind not in KINDS:
            raise ValueError(f"unknown sweep {self.kind!r}; expected one of {', '.join(KINDS)}")
        if not 1 <= self.holdouts <= 24:
            raise ValueError(f"holdouts must be 1..24, got {self.holdouts}")
        for name in ("seeds", "trials", "workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        unknown = set(self.methods or ()) - set(teams.METHODS)
        if unknown:
            raise ValueError(
                f"unknown method {', '.join(sorted(unknown))}; expected {', '.join(teams.METHODS)}"
            )


def jobs(cfg: SweepConfig) -> list[Job]:
    """Every team of the sweep, in a fixed order (seed-major, so early rows cover all)."""
    pairs = all_holdouts()[: cfg.holdouts]
    out: list[Job] = []

    def add(group: str, **settings: Any) -> None:
        if cfg.methods is not None and settings["method"] not in cfg.methods:
            return
        team = teams.TeamConfig(**settings)
        if cfg.episodes is not None:
            team = replace(team, episodes=cfg.episodes)
        out.append(Job(team, group, cfg.trainer, cfg.direct))

    if cfg.kind == "human-study":
        for seed in range(cfg.seeds):
            team = teams.human_study_config(seed)
            if cfg.episodes is not None:
                team = replace(team, episodes=cfg.episodes)
            out.append(Job(team, LABEL_NAMES["proto-free"], cfg.trainer, cfg.direct))
        return out
    for seed in range(cfg.seeds):
        for pair in pairs:
            if cfg.kind == "zero-shot":
                for method in ("cont-bert", "proto-bert", "proto-hand", "onehot"):
                    add(LABEL_NAMES[method], method=method, holdout=pair, seed=seed)
            elif cfg.kind == "grounding1000":
                for method in ("cont-bert", "proto-bert", "onehot"):
                    add(
                        LABEL_NAMES[method],
                        method=method,
                        holdout=pair,
                        seed=seed,
                        grounding_examples=1000,
                    )
            elif cfg.kind == "binary":
                for method in ("cont-bert", "proto-bert"):
                    add(LABEL_NAMES[method], method=method, holdout=pair, seed=seed)
            else:  # ablation
                for sigma, reward in (
                    (0.05, "paper"),
                    (0.05, "identity"),
                    (0.0, "paper"),
                    (0.0, "identity"),
                ):
                    noise = "yes" if sigma else "no"
                    group = f"noise {noise}, R {'!=' if reward == 'paper' else '='} I"
                    add(
                        group,
                        method="proto-bert",
                        holdout=pair,
                        seed=seed,
                        sigma=sigma,
                        reward=reward,
                    )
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
    """Load the committed features and both language embedders once per process."""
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
    embedder = teams.EMBEDDERS.get(cfg.method)
    tokens = context.label_tokens[embedder] if embedder else None
    trained = directs.train(cfg, *context.train, tokens, trainer, direct)
    started = time.perf_counter()
    team = trained.team
    if cfg.method == "proto-free":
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


Task = tuple[Job, Path | None, Path | None, int, bool]
"""(job, models dir, captions CSV, trials, save the team)."""


def _work(args: Task) -> tuple[Job, dict[str, Any]]:
    job, models, captions, trials, save = args
    torch.set_num_threads(1)
    context = load_context(models, captions)
    metrics, _ = run_team(job.team, context, trials, save, job.trainer, job.direct)
    return job, metrics


# --- the sweep -----------------------------------------------------------------------------


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows already in a sweep CSV (empty if it does not exist)."""
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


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


def run(
    cfg: SweepConfig,
    out: Path,
    models: Path | None = None,
    captions: Path | None = None,
    progress: Callable[[int, int, dict[str, Any]], None] | None = None,
) -> list[dict[str, str]]:
    """Run the sweep's missing teams, appending one CSV row each; returns all rows.

    Args:
        out: the CSV; rows whose key it already holds are skipped (resume).
        models: models directory (features, language PCA; saved teams); None: the default.
        captions: ``class,text`` CSV for the Caption columns (None: no Caption columns).
        progress: called as ``progress(done, total, row)`` after each team.
    """
    models = models or registry.models_dir()
    _check_header(out)
    features_sha256 = registry.find("features/cifar10", models).sha256
    _check_features(out, features_sha256)
    done = {row["key"] for row in read_rows(out)}
    todo = [job for job in jobs(cfg) if job.key not in done]
    log.info("%s: %d teams done, %d to train", cfg.kind, len(done), len(todo))
    out.parent.mkdir(parents=True, exist_ok=True)
    config = {
        **asdict(cfg),
        "captions": str(captions) if captions else None,
        "features_sha256": features_sha256,
    }
    out.with_suffix(".config.json").write_text(json.dumps(config, indent=2) + "\n")
    tasks: list[Task] = [
        (
            job,
            models,
            captions,
            cfg.trials,
            cfg.save_teams and (job.team.seed == 0 or cfg.kind == "human-study"),
        )
        for job in todo
    ]
    for index, (job, metrics) in enumerate(_results(tasks, cfg.workers), start=1):
        row = _row(job, metrics)
        write_header = not out.exists() or out.stat().st_size == 0
        with out.open("a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=ROW_FIELDS)
            if write_header:
                writer.writeheader()
            writer.writerow(row)
        if progress is not None:
            progress(index, len(tasks), row)
    return read_rows(out)


def _check_header(out: Path) -> None:
    """Refuse to append to a CSV whose columns differ (rows would land under wrong headers)."""
    if not out.exists() or out.stat().st_size == 0:
        return
    with out.open(newline="") as handle:
        header = next(csv.reader(handle), [])
    if tuple(header) != ROW_FIELDS:
        raise ValueError(
            f"{out} has other columns than this version writes; give a new --out or move it"
        )


def _check_features(out: Path, features_sha256: str) -> None:
    """Refuse to extend a CSV whose teams were trained on other image features: its means
    would mix two feature sets (configs written before this check carry no hash)."""
    config = out.with_suffix(".config.json")
    if not out.exists() or out.stat().st_size == 0 or not config.exists():
        return
    recorded = json.loads(config.read_text()).get("features_sha256")
    if recorded not in (None, features_sha256):
        raise ValueError(
            f"{out} holds teams trained on other image features ({recorded[:12]}, now "
            f"{features_sha256[:12]}); give a new --out or move it"
        )


def _results(tasks: list[Task], workers: int) -> Iterator[tuple[Job, dict[str, Any]]]:
    if workers == 1 or len(tasks) <= 1:
        yield from map(_work, tasks)
        return
    with multiprocessing.get_context("spawn").Pool(workers) as pool:
        yield from pool.imap_unordered(_work, tasks)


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
