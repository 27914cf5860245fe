"""The communication-space SVG: every label shown once, nothing hidden under the new node."""

from __future__ import annotations

import re

from app.services import plot


def test_plot_has_eight_labels_and_one_unlabelled_node() -> None:
    labelled = {f"class{i}": [float(i), float(i % 3)] for i in range(8)}
    svg = plot.communication_plot(labelled, [3.5, 1.0])
    assert svg.count('class="known"') == 8 and svg.count('class="new"') == 1
    assert re.findall(r'class="label">([^<]+)<', svg) == sorted(labelled)


def test_coincident_nodes_share_one_label() -> None:
    svg = plot.communication_plot({"frog": [0.0, 0.0], "plane": [0.0, 0.0], "cat": [1, 1]}, [1, 0])
    assert "frog / plane" in svg and svg.count('class="known"') == 2


def test_labels_avoid_the_unlabelled_node() -> None:
    # The new node sits right of "horse": its label moves to the other side.
    svg = plot.communication_plot({"horse": [0.0, 0.5], "ship": [1.0, 1.0]}, [0.05, 0.5])
    horse = re.search(r'<text x="([\d.]+)" y="[\d.]+" text-anchor="(\w+)" class="label">horse', svg)
    assert horse and horse.group(2) != "start"


def test_no_token_values_in_the_svg() -> None:
    svg = plot.communication_plot({"cat": [0.123456, 0.654321], "dog": [0.9, 0.1]}, [0.5, 0.5])
    assert "0.123456" not in svg and "0.654321" not in svg


def test_labels_do_not_overlap_each_other() -> None:
    svg = plot.communication_plot(
        {"automobile": [0.40, 0.10], "horse": [0.45, 0.09], "airplane": [0.0, 0.0], "frog": [1, 1]},
        [0.1, 0.9],
    )
    boxes = []
    for x, y, anchor, text in re.findall(
        r'<text x="([\d.]+)" y="([\d.]+)" text-anchor="(\w+)" class="label">([^<]+)<', svg
    ):
        width = 7.0 * len(text)
        left = {"start": float(x), "end": float(x) - width, "middle": float(x) - width / 2}[anchor]
        boxes.append((left, float(y) - 14, left + width, float(y)))
    for i, a in enumerate(boxes):
        for b in boxes[i + 1 :]:
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]), (a, b)
