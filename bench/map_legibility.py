"""Legibility of token-study maps: every map a design can draw, per 2-D team and the baseline.

For every registered team with a 2-D channel (``models/teams``, as the service loads them)
and the Sentence-BERT-PCA baseline, this draws each map a token study can show, with the
service's own ``design.token_source`` and ``plot.communication_plot``:

- every held-out (animal, vehicle) pair (all 24, or a team's own holdout) with either class
  as the target: the 8 other classes labeled, the "?" at the target's token; a team
  without class tokens says one token per test image of the target class instead
  (``--images`` per class, the first of the test split);
- every attention check: the same 8 labeled classes, the "?" exactly on each of them.

It prints, per condition, the number of maps, the % with any overlap (label on label,
label on a point, label on the "?" marker, a leader line through a label, a label outside
the drawing: ``plot.map_legibility``), the % with a label touching the "?" marker, the %
with labels overlapping each other, the smallest gap between a label and the marker over
all maps, the % of target maps whose "?" covers a labeled point's center (the team's
token for the target class is at or next to a labeled class's), and the fraction of the
drawing the points span (bounding box and convex hull; mean and smallest). Label widths
are the safe bound of ``plot.label_width``.

    .venv/bin/python bench/map_legibility.py                      # models/, the data dir
    PROTOCOMM_MODELS_DIR=... .venv/bin/python bench/map_legibility.py --images 50
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents import data  # noqa: E402
from app.config import Settings  # noqa: E402
from app.models import Condition, Study  # noqa: E402
from app.services import design, plot  # noqa: E402
from app.services.assets.resources import Resources  # noqa: E402

ALL_PAIRS = [
    (a, v)
    for a, v in itertools.product(data.CLASSES, data.CLASSES)
    if a in data.ANIMALS and v in data.VEHICLES
]


def study_for_every_pair() -> Study:
    """A token study (not stored) that holds out every (animal, vehicle) pair."""
    return Study(config={"pairs": ALL_PAIRS, "split": "test", "seed": 0})


def conditions(res: Resources) -> Iterator[Condition]:
    """The baseline, then every loaded team whose channel is 2-D, by id."""
    yield Condition(name="baseline", source="baseline")
    for team_id, team in sorted(res.teams.items()):
        if team.comm_dim == 2:
            yield Condition(name=team_id, source="team", team_id=team_id, team_sha256=team.sha256)


def maps(source: design.TokenSource, res: Resources, images: int) -> Iterator[tuple[bool, str]]:
    """(attention check?, SVG) for every map a study of this condition can draw."""
    for hidden in source.pairs:
        labeled = source.labeled(hidden)
        for target in hidden:
            for image_id in _target_images(source, res, target, images):
                token = source.target_token(res, target, image_id)
                yield (
                    False,
                    plot.communication_plot(labeled, [round(float(v), 6) for v in token[:2]]),
                )
        for on in labeled.values():
            yield True, plot.communication_plot(labeled, on)


def _target_images(source: design.TokenSource, res: Resources, cls: str, images: int) -> list[str]:
    """Images whose token is the "?": any one when the class has its own token."""
    if not source.speak_target and cls in source.class_tokens:
        return ["test-00000"]  # not read: the class's token is used
    labels = res.split("test").labels
    indices = [i for i, label in enumerate(labels) if label == data.CLASSES.index(cls)]
    return [f"test-{i:05d}" for i in indices[:images]]


def summary(name: str, measured: list[tuple[bool, plot.Legibility]]) -> str:
    """One Markdown row: the figures of every map of one condition."""
    every = [m for _, m in measured]
    targets = [m for attention, m in measured if not attention]
    checks = [m for attention, m in measured if attention]

    def percent(maps: list[plot.Legibility], bad: Callable[[plot.Legibility], bool]) -> str:
        return f"{100 * sum(map(bad, maps)) / len(maps):.1f}" if maps else "-"

    def mean_min(values: list[float]) -> str:
        return f"{statistics.mean(values):.2f} ({min(values):.2f})"

    return (
        f"| {name} | {len(targets)} + {len(checks)} "
        f"| {percent(targets, lambda m: m.overlaps > 0)} "
        f"| {percent(checks, lambda m: m.overlaps > 0)} "
        f"| {percent(every, lambda m: m.label_marker > 0)} "
        f"| {percent(every, lambda m: m.label_label > 0)} "
        f"| {min(m.marker_gap for m in every):.1f} "
        f"| {percent(targets, lambda m: m.points_under_marker > 0)} "
        f"| {mean_min([m.spread for m in every])} | {mean_min([m.hull for m in every])} |"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--images",
        type=int,
        default=20,
        help="test images per class for teams without class tokens",
    )
    args = parser.parse_args(argv)
    settings = Settings(preload_embedder=False)
    res = Resources.load(settings)
    study = study_for_every_pair()
    print(f"models: {settings.models_dir}")
    print(
        "| condition | maps: target + attention | any overlap %: target maps | attention maps "
        '| label on "?" % | label on label % | smallest label-"?" gap '
        '| target maps with the "?" over a point % | spread, mean (min) | hull, mean (min) |'
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for cond in conditions(res):
        source = design.token_source(study, cond, res)
        measured = [
            (attention, plot.map_legibility(svg))
            for attention, svg in maps(source, res, args.images)
        ]
        print(summary(cond.name, measured), flush=True)


if __name__ == "__main__":
    main()
