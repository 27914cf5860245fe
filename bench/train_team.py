"""Wall time of one reference-game team at the paper's settings, per method.

Prints seconds per team (train and evaluation separately) beside the paper's 90 s per team
on an RTX 2080 desktop, and the 480-team main table extrapolated to 2 workers. Uses the
committed features when they exist, else class-clustered synthetic ones (said so).

    .venv/bin/python bench/train_team.py [--methods proto-bert,onehot] [--episodes 20000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from agents import evaluation, methods, registry
from agents import team as teams

PAPER_S = 90.0
ZERO_SHOT = ",".join(name for name, m in methods.METHODS.items() if m.grounds_listener)
"""The zero-shot table's methods: those grounded on fixed class messages."""


def features() -> tuple[str, tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    try:
        from agents.features import load_features

        f = load_features()
        return "committed CIFAR-10 features", (f.train, f.train_labels), (f.test, f.test_labels)
    except registry.ArtifactError:
        rng = np.random.default_rng(0)
        centroids = rng.normal(size=(10, 10)) * 6
        labels = np.arange(12000) % 10
        x = (centroids[labels] + rng.normal(size=(12000, 10)) * 3).astype(np.float32)
        return "synthetic features", (x[:10000], labels[:10000]), (x[10000:], labels[10000:])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--methods", default=ZERO_SHOT, help="comma-separated (default: %(default)s)"
    )
    parser.add_argument("--episodes", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    source, train, test = features()
    from agents import language

    chosen = [methods.method(name) for name in args.methods.split(",")]
    needed = {m.embedder for m in chosen if m.embedder is not None}
    embedders = {name: language.load_embedder(name) for name in sorted(needed)}
    print(f"{source}; {args.episodes} episodes per team; {args.threads} torch thread(s)")
    print(f"{'method':12s} {'train s':>8s} {'eval s':>7s} {'self in':>8s} {'paper s':>8s}")
    walls = []
    for method in chosen:
        embedder = method.embedder
        labels = language.label_tokens(embedders[embedder]) if embedder else None
        cfg = teams.TeamConfig(method=method.name, holdout=("cat", "truck"), episodes=args.episodes)
        trained = teams.train_team(cfg, *train, labels)
        started = time.perf_counter()
        embed = embedders[embedder].embed if embedder else None
        results = evaluation.evaluate(trained.team, *test, None, embed)
        eval_s = time.perf_counter() - started
        walls.append(trained.wall_s + eval_s)
        print(
            f"{method.name:12s} {trained.wall_s:8.1f} {eval_s:7.1f} {results['self_in']:8.3f} "
            f"{PAPER_S:8.0f}"
        )
    per_team = float(np.mean(walls))
    print(
        f"main table (480 teams) at 2 workers: about {480 * per_team / 2 / 3600:.2f} h "
        f"(target <= 2 h; paper: 480 x 90 s = {480 * PAPER_S / 3600:.0f} h serial)"
    )


if __name__ == "__main__":
    main()
