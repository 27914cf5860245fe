"""Ray's overhead per team against local worker processes, on this machine.

Trains the same small zero-shot sweep (cheap MADDPG teams on the committed CIFAR-10
features, every team saved, so its weights travel back to the driver) twice: on 2 local
worker processes, and on a local Ray cluster of 2 CPUs. Prints seconds per team for each
(wall time of the whole sweep, worker start-up and the language model's load included,
divided by its teams), their ratio, and Ray's start-up time separately. Teams are written
to a scratch models directory, never to ``models/``.

    HF_HUB_OFFLINE=1 .venv/bin/python bench/runner_overhead.py [--holdouts 24] [--episodes 1000]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import ray

from agents import registry, runner, sweep


def scratch_models(root: Path) -> Path:
    """A models directory holding only what a sweep reads: the features and the language PCA."""
    source = registry.models_dir()
    for needed in ("features/cifar10", "language/pca"):
        shutil.copytree(source / needed, root / needed)
    return root


def timed_sweep(
    cfg: sweep.SweepConfig, work: Path, models: Path, executor: runner.ExecutorConfig
) -> float:
    """Seconds to run the whole sweep into a fresh CSV."""
    started = time.perf_counter()
    rows = sweep.run(cfg, work / f"{executor.executor}.csv", models, executor=executor)
    assert len(rows) == len(sweep.jobs(cfg))
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--holdouts", type=int, default=24, help="teams: 2 methods x this")
    parser.add_argument("--episodes", type=int, default=1000, help="MADDPG episodes per team")
    parser.add_argument("--trials", type=int, default=100, help="evaluation trials per condition")
    args = parser.parse_args()
    cfg = sweep.SweepConfig(
        holdouts=args.holdouts, seeds=1, episodes=args.episodes, trials=args.trials,
        methods=("proto-bert", "onehot"), save_teams=True,
    )  # fmt: skip
    teams = len(sweep.jobs(cfg))
    with tempfile.TemporaryDirectory(prefix="runner-overhead-") as scratch:
        work = Path(scratch)
        local_s = timed_sweep(
            cfg, work, scratch_models(work / "local"), runner.ExecutorConfig(workers=2)
        )
        started = time.perf_counter()
        ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
        startup_s = time.perf_counter() - started
        try:
            ray_s = timed_sweep(
                cfg, work, scratch_models(work / "ray"), runner.ExecutorConfig(executor="ray")
            )
        finally:
            ray.shutdown()
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    print(f"{teams} teams ({args.episodes} MADDPG episodes, {args.trials} trials), commit {commit}")
    print("| executor | s per team | sweep s |")
    print("|---|---|---|")
    print(f"| local, 2 worker processes | {local_s / teams:.2f} | {local_s:.1f} |")
    print(f"| Ray, local cluster of 2 CPUs | {ray_s / teams:.2f} | {ray_s:.1f} |")
    print(
        f"Ray / local per team: {ray_s / local_s:.2f}; Ray start-up (ray.init): {startup_s:.1f} s"
    )


if __name__ == "__main__":
    main()
