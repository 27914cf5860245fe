"""The communication-space map: every label once, legible (nothing overlaps), points spread.

Legibility is measured from the SVG alone (``plot.map_legibility``), over random point sets,
coincident points, a "?" on a labeled point, hostile label text, and every map a token
study can draw for the committed 2-D teams and the baseline (the benchmark's maps).
"""

from __future__ import annotations

import math
import random
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from registered_maps import bench, registered_maps

from agents import data
from app.services import plot


def label_texts(svg: str) -> list[str]:
    return [text for _, text, _ in plot.read_map(svg).lines]


def names_in(svg: str) -> list[str]:
    """Every name the labels show (a wrapped label's lines end in " /")."""
    labels: dict[int, list[str]] = {}
    for index, text, _ in plot.read_map(svg).lines:
        labels.setdefault(index, []).append(text)
    return sorted(name for lines in labels.values() for name in " ".join(lines).split(" / "))


def assert_legible(svg: str) -> plot.Legibility:
    measured = plot.map_legibility(svg)
    assert measured.overlaps == 0, (measured, svg)
    assert measured.marker_gap >= plot.GAP - 0.2, (measured, svg)
    return measured


def test_plot_has_eight_labels_and_one_unlabelled_node() -> None:
    labeled = {f"class{i}": [float(i), float(i % 3)] for i in range(8)}
    svg = plot.communication_plot(labeled, [3.5, 1.0])
    assert svg.count('class="known"') == 8 and svg.count('class="new"') == 1
    assert label_texts(svg) == sorted(labeled)
    assert_legible(svg)


def test_coincident_nodes_share_one_label() -> None:
    svg = plot.communication_plot({"frog": [0.0, 0.0], "plane": [0.0, 0.0], "cat": [1, 1]}, [1, 0])
    assert label_texts(svg) == ["cat", "frog / plane"] and svg.count('class="known"') == 2
    assert_legible(svg)


def test_many_coincident_names_wrap_onto_lines() -> None:
    names = ["airplane", "automobile", "bird", "deer", "horse", "truck"]
    svg = plot.communication_plot({name: [0.5, 0.5] for name in names} | {"cat": [0, 0]}, [1, 1])
    lines = label_texts(svg)
    assert len(lines) > 2 and names_in(svg) == sorted([*names, "cat"])
    assert all(plot.label_width(line) <= plot.MAX_LINE for line in lines)
    assert_legible(svg)


def test_the_question_mark_on_a_labelled_point_keeps_that_label_beside_it() -> None:
    # An attention check: the "?" sits exactly on "horse".
    labeled = {"horse": [0.0, 0.5], "ship": [1.0, 1.0], "cat": [0.5, 0.0]}
    svg = plot.communication_plot(labeled, [0.0, 0.5])
    drawn = plot.read_map(svg)
    horse = next(box for _, text, box in drawn.lines if text == "horse")
    gap = plot._box_circle_distance(horse, drawn.marker) - drawn.marker[2]
    assert plot.GAP - 0.2 <= gap < 12, "the label sits right beside the marker"
    assert svg.index('class="new"') > svg.rindex('class="known"'), "the ? is drawn on top"
    assert_legible(svg)


def test_labels_avoid_the_unlabelled_node_just_beside_them() -> None:
    svg = plot.communication_plot({"horse": [0.0, 0.5], "ship": [1.0, 1.0]}, [0.05, 0.5])
    assert_legible(svg)


def test_hostile_label_text_is_escaped_and_measured() -> None:
    hostile = ["<script>alert(1)</script>", "a \"b\" & 'c'", "WWWWWWWWWWWWWW", "猫", "x" * 90]
    svg = plot.communication_plot({h: [i, i % 2] for i, h in enumerate(hostile)}, [2.5, 0.2])
    assert "<script>" not in svg and "&lt;script&gt;" in svg
    ET.fromstring(svg)  # still well-formed XML
    texts = label_texts(svg)
    assert set(hostile[:4]) <= set(texts)
    assert any(text.endswith("…") and len(text) < 90 for text in texts), "the long name is cut"
    assert_legible(svg)


def test_no_token_values_in_the_svg() -> None:
    svg = plot.communication_plot({"cat": [0.123456, 0.654321], "dog": [0.9, 0.1]}, [0.5, 0.5])
    assert "0.123456" not in svg and "0.654321" not in svg


@pytest.mark.parametrize("seed", range(6))
def test_random_point_sets_never_overlap(seed: int) -> None:
    rng = random.Random(seed)
    for number in range(60):
        n = rng.randint(1, 10)
        spread = rng.choice([1.0, 0.02])  # spread out, or one tight cluster
        labeled: dict[str, list[float]] = {}
        for i, name in enumerate(rng.sample(sorted(CLASS_NAMES), n)):
            same = labeled and rng.random() < 0.25  # some points coincide
            point = list(labeled[next(iter(labeled))]) if same else None
            labeled[name] = point or [rng.gauss(0, spread), rng.gauss(0, spread) * 0.2 * (i % 3)]
        on_point = number % 4 == 0
        token = list(rng.choice(list(labeled.values()))) if on_point else [rng.gauss(0, spread)] * 2
        svg = plot.communication_plot(labeled, token)
        assert names_in(svg) == sorted(labeled)
        assert_legible(svg)


CLASS_NAMES = set(data.CLASSES)


def test_the_fit_keeps_distances_and_fills_the_square() -> None:
    labeled = [[0.0, 0.0], [1.0, 0.1], [0.3, 0.05], [0.7, 0.02]]
    token = [0.5, 0.08]
    drawn = plot.fit_to_drawing(labeled, token)
    tokens = [*labeled, token]
    ratios = [
        math.dist(drawn[i], drawn[j]) / math.dist(tokens[i], tokens[j])
        for i in range(len(tokens))
        for j in range(i)
    ]
    assert max(ratios) - min(ratios) < 0.02 * min(ratios), "one uniform scale"
    xs, ys = [p[0] for p in drawn], [p[1] for p in drawn]
    side = max(max(xs) - min(xs), max(ys) - min(ys))
    assert side == pytest.approx(plot.WIDTH - 2 * plot.PAD, abs=0.2)
    assert (max(xs) + min(xs)) / 2 == pytest.approx(plot.WIDTH / 2, abs=0.1)
    assert (max(ys) + min(ys)) / 2 == pytest.approx(plot.HEIGHT / 2, abs=0.1)


def test_a_near_collinear_cloud_is_laid_along_the_diagonal() -> None:
    # Before, such a strip of tokens filled the width and a tenth of the height.
    labeled = [[x / 10, (x % 2) * 0.02] for x in range(9)]
    drawn = plot.fit_to_drawing(labeled, [0.45, 0.01])
    xs, ys = [p[0] for p in drawn], [p[1] for p in drawn]
    assert min(max(xs) - min(xs), max(ys) - min(ys)) > 0.6 * (plot.WIDTH - 2 * plot.PAD)


def test_labelled_points_keep_their_orientation_whatever_the_question_mark() -> None:
    labeled = [[0.0, 0.0], [1.0, 0.3], [0.2, 0.9], [0.6, 0.5]]
    one = plot.fit_to_drawing(labeled, [0.1, 0.1])
    other = plot.fit_to_drawing(labeled, [0.9, 0.9])

    def angle(points: list[tuple[float, float]]) -> float:
        return math.atan2(points[1][1] - points[0][1], points[1][0] - points[0][0])

    assert angle(one[:-1]) == pytest.approx(angle(other[:-1]), abs=0.01)


def test_all_points_at_one_place_are_drawn_in_the_middle() -> None:
    svg = plot.communication_plot({"cat": [0.3, 0.3], "dog": [0.3, 0.3]}, [0.3, 0.3])
    drawn = plot.read_map(svg)
    assert drawn.marker[:2] == (plot.WIDTH / 2, plot.HEIGHT / 2)
    assert_legible(svg)


def test_the_measure_sees_overlaps() -> None:
    """The measure is not blind: labels over the marker, a label, a point or the edge, and a
    leader line through labels, all count."""
    svg = (
        '<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 360 360">'
        '<circle cx="100" cy="100" r="6" class="known"/>'
        '<circle cx="110" cy="100" r="9" class="new"/>'
        '<text x="104" y="104" text-anchor="start" class="label">automobile</text>'
        '<text x="115" y="108" text-anchor="start" class="label">truck</text>'
        '<line x1="60" y1="100" x2="250" y2="100" class="leader"/>'
        '<text x="350" y="300" text-anchor="start" class="label">ship</text>'
        "</svg>"
    )
    measured = plot.map_legibility(svg)
    assert measured.label_marker == 2 and measured.label_label == 1
    assert measured.label_point == 1 and measured.outside == 1 and measured.marker_gap < 0
    assert measured.leader_crossings == 2


def test_every_map_of_the_registered_teams_and_the_baseline_is_legible(
    embedder: object, installed: tuple[Path, Path]
) -> None:
    maps = registered_maps(embedder, installed[0])
    teams = [name for name in maps if name != "baseline"]
    assert "baseline" in maps and len(teams) >= 10, "every committed 2-D team"
    for name, drawn in maps.items():
        assert len(drawn) == 24 * (2 + 8), name  # 24 pairs x (2 targets + 8 attention checks)
        for attention, svg in drawn:
            measured = assert_legible(svg)
            assert measured.spread > 0.3, (name, attention, measured)
            labels = re.findall(r'class="label"', svg)
            assert len(labels) >= 1


def test_the_benchmark_row_reports_the_measures(
    embedder: object, installed: tuple[Path, Path]
) -> None:
    maps = registered_maps(embedder, installed[0])
    measured = [(attention, plot.map_legibility(svg)) for attention, svg in maps["baseline"]]
    row = bench().summary("baseline", measured).strip("| ").split(" | ")
    assert row[:6] == ["baseline", "48 + 192", "0.0", "0.0", "0.0", "0.0"]
    assert float(row[6]) >= plot.GAP - 0.2


def test_maps_of_a_team_without_class_tokens_are_legible(
    embedder: object, installed: tuple[Path, Path], teams: dict[str, str]
) -> None:
    """Its speaker says the "?" for each test image (the service's path for such teams)."""
    maps = registered_maps(embedder, installed[0], installed[1])
    spoken = maps[teams["human-spoken"]]
    assert len(spoken) == 24 * (2 * 3 + 8)  # 3 images per target class
    for _, svg in spoken:
        assert_legible(svg)


def test_the_map_text_names_the_labelled_points_nearest_the_question_mark_in_order() -> None:
    labeled = {"cat": [0.0, 0.0], "dog": [0.85, 0.8], "horse": [0.45, 0.5], "truck": [0.3, 0.3]}
    svg = plot.communication_plot(labeled, [0.5, 0.5])
    said = ET.fromstring(svg).get("aria-label") or ""
    # What a sighted person sees: four labelled points, horse nearest, then truck, then dog
    # (cat, the farthest, is left out); no distances, no more.
    assert said == (
        "A map of messages: 4 labelled points and a new one, marked ?. "
        "Nearest the ?: horse, then truck, then dog."
    )
