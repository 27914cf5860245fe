"""Zero-shot benchmarks of the direct trainer (issue 7): variants, ablations, speed.

Every subcommand trains teams on the real 10-D CIFAR-10 features (``protocomm features
build`` must have run), evaluates each with the paper's protocol (500 trials per
condition, test split, no channel noise) and appends one CSV row per team, so an
interrupted run resumes where it stopped. It then prints a Markdown table: mean and
standard error (sample std / sqrt(n)) over teams, in percent. The zero-shot table itself
is ``protocomm sweep zero-shot --trainer direct``.

Captions: ``bench/data/captions-tune.csv`` may be used to choose settings;
``bench/data/captions-test.csv`` is the held-out caption split, reported as Caption
In/Out and never used for tuning. Neither file is in any language-PCA sentence set.

    python bench/direct.py variants --holdouts 6 --seeds 1      # compare trainer candidates
    python bench/direct.py ablate-c --dims 2,3,5,8              # communication dimension
    python bench/direct.py ablate-pca                           # 68 vs the larger set
    python bench/direct.py speed                                # seconds per team

Runs go through :mod:`agents.runner`: ``--workers`` local processes with one torch thread
each (default 2), or ``--executor ray [--address auto]``; a CSV made on other features or
caption files is refused.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import statistics
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents import (  # noqa: E402
    config,
    direct,
    evaluation,
    features,
    language,
    methods,
    registry,
    runner,
    sweep,
    team,
)
from agents.data import CLASSES  # noqa: E402
from agents.envs.reference import all_holdouts  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
TUNE_CAPTIONS = DATA / "captions-tune.csv"
TEST_CAPTIONS = DATA / "captions-test.csv"
OUT = ROOT / "runs" / "direct"
METHODS = tuple(v.method for v in sweep.KINDS["zero-shot"].variants)
CONDITIONS = evaluation.CONDITIONS

FIRST = direct.DirectConfig(steps=600, objective="reward", listener_pool="grounding")
"""The first candidate: expected reward, listener loss on the 100 grounding images."""
VARIANTS: dict[str, direct.DirectConfig] = {
    "e2e": replace(FIRST, listener_weight=0.0),
    "e2e-ce": replace(FIRST, listener_weight=0.0, objective="ce"),
    "e2e-schedule": replace(FIRST, listener_weight=0.0, sigma_start=0.3),
    "listener": FIRST,
    "listener-ce": replace(FIRST, objective="ce"),
    "listener-soft": replace(FIRST, objective="soft"),
    "listener-all": replace(FIRST, listener_pool="all"),
    "listener-noise": replace(FIRST, listener_sigma=0.15),
    "listener-schedule": replace(FIRST, sigma_start=0.3),
    "listener-only": replace(FIRST, play_weight=0.0),
    "listener-300": replace(FIRST, steps=300),
    "soft-300": replace(FIRST, steps=300, objective="soft"),
    "soft-all-300": replace(direct.DirectConfig(), steps=300),
    "soft-all-500": direct.DirectConfig(),
    "soft-noise-300": replace(FIRST, steps=300, objective="soft", listener_sigma=0.15),
    "soft-only-300": replace(FIRST, steps=300, objective="soft", play_weight=0.0),
}
"""Trainer candidates, in the order they were tried; "soft-all-500" is DirectConfig()."""
BEST = "soft-all-500"

# Extra stems for the larger language-PCA set: everyday phrasings of "a picture of X".
# None of these sentences is a caption of either caption file (checked at run time).
LARGE_STEMS: tuple[str, ...] = (
    "",
    "The ",
    "A ",
    "Pick the ",
    "a photo of a ",
    "a picture of the ",
    "an image showing a ",
    "this is a ",
    "look at the ",
    "I can see a ",
    "there is a ",
    "a blurry photo of a ",
    "a close-up of a ",
    "choose the ",
    "it looks like a ",
    "my favourite ",
)


def large_sentences() -> list[str]:
    """The larger PCA sentence set: every class name x LARGE_STEMS (17 x 16 = 272)."""
    return [
        stem + name for names in language.NAMES.values() for name in names for stem in LARGE_STEMS
    ]


@dataclass(frozen=True)
class Job:
    """One team to train and evaluate."""

    trainer: team.Trainer
    method: methods.MethodName
    holdout: tuple[str, str]
    seed: int
    variant: str = BEST
    dims: int = 3
    pca: str = "paper"

    @property
    def key(self) -> str:
        where = "-".join(self.holdout)
        parts = (self.trainer, self.variant, self.method, where, f"s{self.seed}")
        return "|".join((*parts, f"c{self.dims}", self.pca))


FIELDS = (
    "key",
    "trainer",
    "variant",
    "method",
    "holdout",
    "seed",
    "dims",
    "pca",
    *CONDITIONS,
    "tune_caption_in",
    "tune_caption_out",
    "train_reward",
    "wall_s",
)


# --- language: MiniLM once per process, then any fixed PCA -----------------------------


@cache
def encoder() -> language.SentenceEncoder:
    return language.SentenceEncoder()


@cache
def sentence_vectors(texts: tuple[str, ...]) -> dict[str, np.ndarray]:
    """MiniLM (384,) vector of each text."""
    return dict(zip(texts, encoder().encode(list(texts))))


def all_texts() -> tuple[str, ...]:
    captions = [
        t
        for path in (TUNE_CAPTIONS, TEST_CAPTIONS)
        for ts in evaluation.load_captions(path).values()
        for t in ts
    ]
    paper = [s for _, s in language.pca_sentences()]
    return tuple(
        sorted(set([*language.LABELS, *captions, *paper, *large_sentences(), "animal", "vehicle"]))
    )


@cache
def projection(pca: str, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """(384,) mean and (dims, 384) components of a language PCA."""
    if pca == "paper" and dims == 3:
        embedder = language.load_embedder("bert")
        assert isinstance(embedder, language.BertEmbedder)
        return embedder.mean, embedder.components
    if pca == "paper":
        sentences = [s for _, s in language.pca_sentences()]
    elif pca == "large":
        sentences = large_sentences()
    else:
        raise ValueError(f"unknown PCA sentence set {pca!r}; expected 'paper' or 'large'")
    vectors = sentence_vectors(all_texts())
    mean, components, _ = features.fit_pca(np.stack([vectors[s] for s in sentences]), dims)
    return mean, components


def bert_embed(pca: str, dims: int) -> Callable[[list[str]], np.ndarray]:
    """texts -> (n, dims) through MiniLM and the named PCA."""
    mean, components = projection(pca, dims)
    vectors = sentence_vectors(all_texts())

    def embed(texts: list[str]) -> np.ndarray:
        missing = [t for t in texts if t not in vectors]
        extra = dict(zip(missing, encoder().encode(missing))) if missing else {}
        rows = np.stack([vectors[t] if t in vectors else extra[t] for t in texts])
        return features.project(rows, mean, components)

    return embed


# --- one team ----------------------------------------------------------------------------


@cache
def image_features() -> features.ImageFeatures:
    return features.load_features()


def run_job(job: Job) -> runner.Outcome:
    """Train and evaluate one team; returns its CSV row."""
    feats = image_features()
    embedder = methods.METHODS[job.method].embedder
    embed = None
    tokens = None
    if embedder == "bert":
        embed = bert_embed(job.pca, job.dims)
        tokens = embed(list(language.LABELS))
    elif embedder == "hand":
        embed = language.load_embedder("hand").embed
        tokens = language.label_tokens(language.load_embedder("hand"))
    cfg = team.TeamConfig(method=job.method, holdout=job.holdout, seed=job.seed)
    trained = direct.train(
        cfg, feats.train, feats.train_labels, tokens, job.trainer, VARIANTS[job.variant]
    )
    row: dict[str, Any] = {
        "key": job.key,
        "trainer": job.trainer,
        "variant": job.variant if job.trainer == "direct" else "",
        "method": job.method,
        "holdout": "-".join(job.holdout),
        "seed": job.seed,
        "dims": job.dims,
        "pca": job.pca,
        "train_reward": round(trained.train_reward, 4),
        "wall_s": round(trained.wall_s, 2),
    }
    for split, path in (("", TEST_CAPTIONS), ("tune_", TUNE_CAPTIONS)):
        captions = evaluation.load_captions(path)
        scores = evaluation.evaluate(trained.team, feats.test, feats.test_labels, captions, embed)
        if split:
            row["tune_caption_in"] = scores.get("caption_in", "")
            row["tune_caption_out"] = scores.get("caption_out", "")
        else:
            row.update({c: scores.get(c, "") for c in CONDITIONS})
    return runner.Outcome(row)


def recorded_settings() -> dict[str, Any]:
    """What every row of a benchmark CSV shares: image features, trials, caption files."""
    return {
        "features_sha256": registry.find("features/cifar10").sha256,
        "trials": evaluation.TRIALS,
        **{
            f"{path.stem}_sha256": hashlib.sha256(path.read_bytes()).hexdigest()
            for path in (TUNE_CAPTIONS, TEST_CAPTIONS)
        },
    }


def describe(row: Mapping[str, Any]) -> str:
    return f"{row['key']}: label in/out {row['label_in']}/{row['label_out']} ({row['wall_s']} s)"


def run(jobs: Sequence[Job], out: Path, executor: runner.ExecutorConfig) -> list[dict[str, str]]:
    """Run the jobs not yet in ``out``; returns every row of ``out`` for these jobs."""
    settings = recorded_settings()
    return runner.run(jobs, run_job, out, FIELDS, settings, executor, describe=describe)


# --- tables --------------------------------------------------------------------------------


def cell(values: Sequence[str | float]) -> str:
    """Mean (standard error) in percent of the non-empty values; "–" if none."""
    xs = [float(v) for v in values if v not in ("", None)]
    if not xs:
        return "–"
    mean = 100 * statistics.fmean(xs)
    if len(xs) < 2:
        return f"{mean:.1f}"
    se = 100 * statistics.stdev(xs) / math.sqrt(len(xs))
    return f"{mean:.1f} ({se:.1f})"


def table(
    rows: Sequence[Mapping[str, Any]], group: Sequence[str], columns: Sequence[str] = CONDITIONS
) -> str:
    """Markdown: one row per distinct value of the ``group`` fields."""
    head = [*group, "teams", *columns, "s/team"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    groups: dict[tuple[str, ...], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(str(r[g]) for g in group), []).append(r)
    for values, members in groups.items():
        wall = statistics.fmean(float(m["wall_s"]) for m in members)
        cells = [cell([m[c] for m in members]) for c in columns]
        lines.append("| " + " | ".join([*values, str(len(members)), *cells, f"{wall:.1f}"]) + " |")
    return "\n".join(lines)


def holdouts(n: int) -> list[tuple[str, str]]:
    """The first ``n`` holdouts in an order that spreads animals and vehicles evenly."""
    # all_holdouts() iterates frozensets, so its order changes with PYTHONHASHSEED: sort.
    pairs = sorted(all_holdouts(), key=lambda p: (CLASSES.index(p[0]), CLASSES.index(p[1])))
    order = sorted(range(len(pairs)), key=lambda i: ((i % 4 + i // 4) % 4, i))
    return [pairs[i] for i in order][:n]


# --- subcommands -------------------------------------------------------------------------


def cmd_variants(args: argparse.Namespace) -> None:
    names = args.variants.split(",") if args.variants else list(VARIANTS)
    jobs = [
        Job("direct", args.method, h, s, v)
        for s in range(args.seeds)
        for h in holdouts(args.holdouts)
        for v in names
    ]
    rows = run(jobs, Path(args.out), config.from_args(runner.ExecutorConfig, args))
    cols = ("label_in", "label_out", "self_in", "self_out", "tune_caption_in", "tune_caption_out")
    print(table(rows, ("variant", "method"), cols))


def cmd_ablate_c(args: argparse.Namespace) -> None:
    dims = [int(d) for d in args.dims.split(",")]
    jobs = [
        Job("direct", "proto-bert", h, s, args.variant, d)
        for s in range(args.seeds)
        for h in holdouts(args.holdouts)
        for d in dims
    ]
    rows = run(jobs, Path(args.out), config.from_args(runner.ExecutorConfig, args))
    print(table(rows, ("dims", "method")))


def cmd_ablate_pca(args: argparse.Namespace) -> None:
    captions = {
        t
        for p in (TUNE_CAPTIONS, TEST_CAPTIONS)
        for ts in evaluation.load_captions(p).values()
        for t in ts
    }
    overlap = captions & set(large_sentences())
    if overlap:
        raise SystemExit(f"the larger PCA set contains evaluation captions: {sorted(overlap)}")
    jobs = [
        Job("direct", "proto-bert", h, s, args.variant, 3, p)
        for s in range(args.seeds)
        for h in holdouts(args.holdouts)
        for p in ("paper", "large")
    ]
    rows = run(jobs, Path(args.out), config.from_args(runner.ExecutorConfig, args))
    print(
        f"PCA sentence sets: paper {len(language.pca_sentences())}, large {len(large_sentences())}"
    )
    print(table(rows, ("pca", "method")))


def cmd_speed(args: argparse.Namespace) -> None:
    """Seconds per proto-bert team, both trainers, in this process (one thread)."""
    import torch

    torch.set_num_threads(1)  # as the runner's workers train
    jobs = [Job(t, "proto-bert", ("cat", "truck"), 0) for t in ("direct", "maddpg")]
    for job in jobs:
        row = run_job(job).row
        print(
            f"{job.trainer}: {row['wall_s']} s per team, "
            f"label in/out {row['label_in']}/{row['label_out']}"
        )


def main(argv: list[str] | None = None) -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser, out: str, holdouts: int, seeds: int) -> None:
        p.add_argument("--holdouts", type=int, default=holdouts, help="how many of the 24 holdouts")
        p.add_argument("--seeds", type=int, default=seeds, help="seeds per holdout")
        config.add_flags(p, runner.ExecutorConfig)
        p.add_argument("--out", default=str(OUT / out), help="CSV of teams (resumable)")
        p.add_argument(
            "--variant", default=BEST, choices=sorted(VARIANTS), help="direct-trainer settings"
        )

    v = sub.add_parser("variants", help="compare direct-trainer candidates")
    common(v, "variants.csv", 6, 1)
    v.add_argument("--method", default="proto-bert", choices=METHODS)
    v.add_argument("--variants", default="", help="comma-separated (default: all)")
    v.set_defaults(func=cmd_variants)
    c = sub.add_parser("ablate-c", help="communication dimension c")
    common(c, "ablate-c.csv", 24, 1)
    c.add_argument("--dims", default="2,3,5,8")
    c.set_defaults(func=cmd_ablate_c)
    p = sub.add_parser("ablate-pca", help="language-PCA sentence set")
    common(p, "ablate-pca.csv", 24, 1)
    p.set_defaults(func=cmd_ablate_pca)
    s = sub.add_parser("speed", help="seconds per team, direct vs MADDPG")
    s.set_defaults(func=cmd_speed)
    args = parser.parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
