"""Wall time of one self-play team per particle world, beside the paper's per-team times.

The paper reports about 5 minutes per team for triangle and 9-points and 10 minutes for
uniform, on a desktop with an RTX-2080 and 16 i9 CPUs. This prints, per world, the
median training wall time of the teams recorded in a sweep CSV (``protocomm sweep
selfplay`` writes it), or, without ``--csv``, trains one prototype team per world at the
paper's episode count (times ``--episode-scale``) in this process with one thread.

    .venv/bin/python bench/selfplay.py --csv runs/selfplay.csv
    .venv/bin/python bench/selfplay.py --episode-scale 0.1
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch

from agents.selfplay.rows import ROWS_BY_KEY
from agents.selfplay.sweep import read_scores
from agents.selfplay.training import TrainingConfig, train_team

PAPER_MINUTES = {"triangle": 5.0, "nine-points": 5.0, "uniform": 10.0}
WORLD_ROWS = {"triangle": "tri-unif", "nine-points": "9p-c9", "uniform": "uniform"}


def from_csv(path: Path) -> dict[str, list[float]]:
    """World -> training wall times (s) of the paper-length teams in a sweep CSV."""
    times: dict[str, list[float]] = {}
    for score in read_scores(path):
        row = ROWS_BY_KEY[score.row]
        if score.episodes == row.episodes:
            times.setdefault(row.world.world, []).append(score.wall_s)
    return times


def measure(episode_scale: float) -> dict[str, list[float]]:
    """World -> [wall time (s)] of one freshly trained prototype team, scaled to full length."""
    torch.set_num_threads(1)
    times = {}
    for world, key in WORLD_ROWS.items():
        row = ROWS_BY_KEY[key]
        training = TrainingConfig(episode_scale=episode_scale)
        _, score = train_team(row, "proto", 0, training)
        times[world] = [score.wall_s * row.episodes / score.episodes]
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", type=Path, help="a sweep CSV to read instead of training")
    parser.add_argument("--episode-scale", type=float, default=1.0)
    args = parser.parse_args()
    times = from_csv(args.csv) if args.csv else measure(args.episode_scale)
    source = f"median over teams in {args.csv}" if args.csv else "one team, one thread"
    print(f"training wall time per team ({source}); paper: RTX-2080 desktop")
    print(f"{'world':12s} {'teams':>5s} {'minutes':>8s} {'paper':>6s} {'ratio':>6s}")
    for world, paper in PAPER_MINUTES.items():
        if world not in times:
            print(f"{world:12s} {0:5d} {'-':>8s} {paper:6.1f}")
            continue
        minutes = statistics.median(times[world]) / 60
        print(
            f"{world:12s} {len(times[world]):5d} {minutes:8.2f} {paper:6.1f} {minutes / paper:6.2f}"
        )


if __name__ == "__main__":
    main()
