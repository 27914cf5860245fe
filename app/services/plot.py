"""Server-drawn SVG: the communication-space map, the analysis bar chart and learning curves.

The map holds only what the participant should see: labeled nodes and one unlabelled
node, the "?" marker. Coordinates are refitted to the drawing, so raw token values (which
could identify a team) are not in the page either. Every condition's map is drawn by the
same procedure: ``fit_to_drawing`` spreads the points, ``place_labels`` labels them so that
no label touches another label, a point, a leader line or the marker, and
``map_legibility`` measures a drawn map (the tests and ``bench/map_legibility.py`` use it).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from html import escape

WIDTH = HEIGHT = 360
PAD = 32.0
"""Distance from the frame to the outermost points; labels at the edges go inwards."""
FONT_SIZE = 13.0
"""The labels' font size in drawing units (``static/style.css``: ``.space .label``)."""
ASCENT, DESCENT = 0.95, 0.28
"""A label's extent above and below its baseline, in em (DejaVu Sans: 0.93 and 0.24)."""
LINE = 1.2
"""Line spacing of a label that is wrapped onto several lines, in em."""
POINT_R = 6.0
MARKER_R = 10.0
"""The "?" circle: radius 9 plus the outer half of its 2-unit stroke."""
GAP = 3.0
"""Clearance between a label and anything else in the drawing."""
MAX_LINE = 150.0
"""A merged label ("cat / dog / ...") wraps onto a new line beyond this width."""
MAX_NAME = 200.0
"""A longer name (no class name is) is cut with an ellipsis, so that it fits somewhere."""
FRAME = 2.0
"""Labels stay this far inside the drawing's edge."""

# Advance widths (em) of the printable ASCII characters " " to "~" in DejaVu Sans, which is
# what Chromium renders the page's system-ui font with on Debian, and which is among the
# widest common sans fonts; measured with getBBox (tests/browser/test_map_layout.py checks).
_ASCII_EM = (
    0.318, 0.401, 0.46, 0.838, 0.637, 0.951, 0.78, 0.276, 0.391, 0.391, 0.504, 0.838, 0.318,
    0.364, 0.318, 0.342, 0.637, 0.637, 0.637, 0.637, 0.637, 0.637, 0.637, 0.637, 0.637, 0.637,
    0.338, 0.338, 0.838, 0.838, 0.838, 0.531, 1.0, 0.71, 0.687, 0.699, 0.771, 0.632, 0.576,
    0.775, 0.753, 0.295, 0.303, 0.66, 0.563, 0.863, 0.749, 0.788, 0.605, 0.788, 0.695, 0.635,
    0.604, 0.732, 0.685, 0.99, 0.686, 0.619, 0.686, 0.391, 0.342, 0.391, 0.838, 0.512, 0.5,
    0.613, 0.635, 0.55, 0.635, 0.616, 0.353, 0.635, 0.634, 0.278, 0.286, 0.583, 0.278, 0.975,
    0.634, 0.613, 0.635, 0.635, 0.401, 0.523, 0.393, 0.634, 0.595, 0.821, 0.595, 0.595, 0.527,
    0.637, 0.338, 0.637, 0.838,
)  # fmt: skip
_OTHER_EM = 1.25
"""Any other character: wider than a CJK ideograph (1 em)."""
_WIDTH_SAFETY = 1.08
"""Room for fonts a little wider than DejaVu Sans (Verdana) and for rounding."""

Point = tuple[float, float]
Box = tuple[float, float, float, float]  # left, top, right, bottom
Circle = tuple[float, float, float]  # x, y, radius
Segment = tuple[Point, Point]


def label_width(text: str) -> float:
    """A safe upper bound of the width of one line of label text, in drawing units."""
    em = sum(_ASCII_EM[ord(c) - 32] if " " <= c <= "~" else _OTHER_EM for c in text)
    return em * FONT_SIZE * _WIDTH_SAFETY + 1.0


def line_box(x: float, baseline: float, text: str) -> Box:
    """The box one line of label text covers, from its left end and baseline."""
    return (x, baseline - ASCENT * FONT_SIZE, x + label_width(text), baseline + DESCENT * FONT_SIZE)


# --- spreading the points ----------------------------------------------------------------


def fit_to_drawing(labeled: Sequence[Sequence[float]], token: Sequence[float]) -> list[Point]:
    """Drawing coordinates of the labeled tokens and, last, the unlabelled one.

    One similarity transform for all points, so distances in the picture are distances
    in the space: rotate by the angle that fits the labeled points into the smallest
    square (so a diagonal cloud uses the diagonal, and every map of one participant, whose
    labeled points are the same, keeps its orientation), scale uniformly so all points
    fill the square inside ``PAD``, and center them. The y axis points up.
    """
    points = [(float(p[0]), float(p[1])) for p in [*labeled, token]]
    angle = _square_rotation(points[:-1] or points)
    cos, sin = math.cos(angle), math.sin(angle)
    turned = [(cos * x - sin * y, sin * x + cos * y) for x, y in points]
    xs, ys = [p[0] for p in turned], [p[1] for p in turned]
    span = max(max(xs) - min(xs), max(ys) - min(ys))
    scale = (WIDTH - 2 * PAD) / span if span > 1e-12 else 0.0
    mid_x, mid_y = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    return [
        (round(WIDTH / 2 + (x - mid_x) * scale, 1), round(HEIGHT / 2 - (y - mid_y) * scale, 1))
        for x, y in turned
    ]


def _square_rotation(points: list[Point]) -> float:
    """The rotation (radians, a whole degree in [0, 90)) giving the smallest bounding square;
    the smallest such angle, so points already fitting best stay as they are."""
    best, best_side = 0.0, math.inf
    for degrees in range(90):
        angle = math.radians(degrees)
        cos, sin = math.cos(angle), math.sin(angle)
        xs = [cos * x - sin * y for x, y in points]
        ys = [sin * x + cos * y for x, y in points]
        side = max(max(xs) - min(xs), max(ys) - min(ys))
        if side < best_side * (1 - 1e-9):
            best, best_side = angle, side
    return best


def _merge_close(points: dict[str, Point], within: float = 5.0) -> list[tuple[Point, list[str]]]:
    """Nodes that would overlap in the drawing become one node with all their names."""
    merged: list[tuple[Point, list[str]]] = []
    for name, (x, y) in sorted(points.items()):
        for (mx, my), names in merged:
            if abs(mx - x) <= within and abs(my - y) <= within:
                names.append(name)
                break
        else:
            merged.append(((x, y), [name]))
    return merged


# --- placing the labels ------------------------------------------------------------------


@dataclass(frozen=True)
class Label:
    """A placed label: its lines of text from ``x`` and ``baseline``, and its leader line."""

    lines: tuple[str, ...]
    x: float
    baseline: float
    box: Box
    leader: Segment | None


def label_lines(names: Sequence[str]) -> tuple[str, ...]:
    """The text of a node's label: its names joined by " / ", wrapped beyond ``MAX_LINE``;
    a single name wider than ``MAX_NAME`` is cut with an ellipsis."""
    names = [_cut(name, MAX_NAME) for name in names]
    lines = [names[0]]
    for name in names[1:]:
        joined = f"{lines[-1]} / {name}"
        if label_width(joined) <= MAX_LINE:
            lines[-1] = joined
        else:
            lines[-1] += " /"
            lines.append(name)
    return tuple(lines)


def _cut(text: str, widest: float) -> str:
    if label_width(text) <= widest:
        return text
    while text and label_width(text + "…") > widest:
        text = text[:-1]
    return text + "…"


def _size(lines: tuple[str, ...]) -> tuple[float, float]:
    width = max(label_width(line) for line in lines)
    return width, (ASCENT + DESCENT + LINE * (len(lines) - 1)) * FONT_SIZE


def place_labels(nodes: Sequence[tuple[Point, tuple[str, ...]]], marker: Point) -> list[Label]:
    """Labels for ``nodes`` (position, lines of text), in the same order.

    A label never comes within ``GAP`` of another label, any node, the marker or a leader
    line, nor leaves the drawing. It takes the first free spot of: beside its node (right,
    left, above, below, the diagonals), then ever farther out, with a leader line, on rings
    8 units apart. Crowded nodes choose first; if one finds no spot it goes first in a new
    round. Only when no order works may leader lines pass over other points (never over
    the marker). A node under the marker (an attention check) is labeled beside the marker.
    """
    circles = [(x, y, POINT_R) for (x, y), _ in nodes] + [(*marker, MARKER_R)]
    for over_points in (False, True):
        order = sorted(range(len(nodes)), key=lambda i: (-_crowding(i, nodes), i))
        for _ in range(len(nodes) + 1):
            placed = _greedy(order, nodes, marker, circles, over_points)
            stuck = [i for i in order if i not in placed]
            if not stuck:
                return [placed[i] for i in range(len(nodes))]
            order = [stuck[0], *(i for i in order if i != stuck[0])]
    raise RuntimeError(f"no legible layout for {len(nodes)} labels")  # pragma: no cover


def _crowding(i: int, nodes: Sequence[tuple[Point, tuple[str, ...]]]) -> int:
    (x, y), _ = nodes[i]
    return sum(1 for (ox, oy), _ in nodes if math.hypot(ox - x, oy - y) < 60)


def _greedy(
    order: list[int],
    nodes: Sequence[tuple[Point, tuple[str, ...]]],
    marker: Point,
    circles: list[Circle],
    over_points: bool,
) -> dict[int, Label]:
    placed: dict[int, Label] = {}
    for i in order:
        (x, y), lines = nodes[i]
        own = circles[i]
        under_marker = math.hypot(x - marker[0], y - marker[1]) < MARKER_R
        body = circles[-1] if under_marker else own
        width, height = _size(lines)
        for box in _spots(body, width, height):
            far = _box_circle_distance(box, body) > body[2] + 8  # not right beside it
            leader = _leader(body, box) if far else None
            avoid = circles[-1:] if over_points else circles
            if _free(box, leader, {own, body}, circles, avoid, list(placed.values())):
                baseline = box[1] + ASCENT * FONT_SIZE
                placed[i] = Label(lines, box[0], round(baseline, 1), box, leader)
                break
        else:
            return placed
    return placed


def _spots(body: Circle, width: float, height: float) -> Iterator[Box]:
    """Candidate label boxes around a node, nearest first, each moved inside the frame."""
    x, y, r = body
    seen = set()
    near = r + GAP
    beside = (0, 180, 270, 90, 315, 225, 45, 135)  # right, left, above, below, diagonals
    around = sorted(range(0, 360, 15), key=lambda d: (abs(math.sin(math.radians(d))), d))
    for ring in range(64):
        distance = near + 8 * ring
        for degrees in beside if ring == 0 else around:
            cos, sin = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
            cx, cy = x + cos * (distance + width / 2), y + sin * (distance + height / 2)
            left = min(max(cx - width / 2, FRAME), WIDTH - FRAME - width)
            top = min(max(cy - height / 2, FRAME), HEIGHT - FRAME - height)
            box = (round(left, 1), round(top, 1), round(left + width, 1), round(top + height, 1))
            if box not in seen:
                seen.add(box)
                yield box


def _leader(body: Circle, box: Box) -> Segment:
    """From the edge of the node (or the marker over it) towards the label's nearest point,
    aimed at the middle of its letters and stopping 2 units short (so it never reads as an
    underscore)."""
    x, y, r = body
    middle = (box[1] + 0.35 * FONT_SIZE, box[3] - 0.45 * FONT_SIZE)  # around the x-height
    nx, ny = min(max(x, box[0]), box[2]), min(max(y, middle[0]), middle[1])
    length = math.hypot(nx - x, ny - y)
    ux, uy = (nx - x) / length, (ny - y) / length
    start, end = (x + ux * r, y + uy * r), (nx - ux * 2, ny - uy * 2)
    return (round(start[0], 1), round(start[1], 1)), (round(end[0], 1), round(end[1], 1))


def _free(
    box: Box,
    leader: Segment | None,
    own: set[Circle],
    circles: list[Circle],
    leader_avoids: list[Circle],
    placed: list[Label],
) -> bool:
    left, top, right, bottom = box
    if left < FRAME or top < FRAME or right > WIDTH - FRAME or bottom > HEIGHT - FRAME:
        return False
    # 0.1 below GAP: boxes are rounded to 0.1, and a spot beside a node is exactly GAP away
    if any(_box_circle_distance(box, c) < c[2] + GAP - 0.1 for c in circles):
        return False
    for other in placed:
        if _boxes_distance(box, other.box) < GAP - 0.1:
            return False
        if other.leader and _segment_hits_box(other.leader, _grow(box, GAP / 2)):
            return False
        if leader and _segment_hits_box(leader, _grow(other.box, GAP / 2)):
            return False
        if leader and other.leader and _segments_cross(leader, other.leader):
            return False
    if leader:
        for c in leader_avoids:
            if c not in own and _segment_circle_distance(leader, c) < c[2] + 1:
                return False
    return True


# --- geometry ----------------------------------------------------------------------------


def _grow(box: Box, by: float) -> Box:
    return box[0] - by, box[1] - by, box[2] + by, box[3] + by


def _boxes_distance(a: Box, b: Box) -> float:
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dy = max(a[1] - b[3], b[1] - a[3], 0.0)
    return (
        math.hypot(dx, dy) if dx or dy else -min(a[2] - b[0], b[2] - a[0], a[3] - b[1], b[3] - a[1])
    )


def _box_circle_distance(box: Box, circle: Circle) -> float:
    """Distance from the circle's center to the box (0 inside it)."""
    x, y, _ = circle
    dx = max(box[0] - x, 0.0, x - box[2])
    dy = max(box[1] - y, 0.0, y - box[3])
    return math.hypot(dx, dy)


def _segment_circle_distance(segment: Segment, circle: Circle) -> float:
    (ax, ay), (bx, by) = segment
    x, y, _ = circle
    length2 = (bx - ax) ** 2 + (by - ay) ** 2
    t = (
        0.0
        if length2 == 0
        else max(0.0, min(1.0, ((x - ax) * (bx - ax) + (y - ay) * (by - ay)) / length2))
    )
    return math.hypot(ax + t * (bx - ax) - x, ay + t * (by - ay) - y)


def _segment_hits_box(segment: Segment, box: Box) -> bool:
    """Whether the segment passes through the box's interior (Liang-Barsky clipping)."""
    (ax, ay), (bx, by) = segment
    dx, dy = bx - ax, by - ay
    low, high = 0.0, 1.0
    for p, q in ((-dx, ax - box[0]), (dx, box[2] - ax), (-dy, ay - box[1]), (dy, box[3] - ay)):
        if p == 0:
            if q <= 0:
                return False
            continue
        t = q / p
        if p < 0:
            low = max(low, t)
        else:
            high = min(high, t)
        if low >= high:
            return False
    return True


def _segments_cross(a: Segment, b: Segment) -> bool:
    def side(p: Point, q: Point, r: Point) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    d1, d2 = side(b[0], b[1], a[0]), side(b[0], b[1], a[1])
    d3, d4 = side(a[0], a[1], b[0]), side(a[0], a[1], b[1])
    return d1 * d2 < 0 and d3 * d4 < 0


# --- drawing -----------------------------------------------------------------------------


def communication_plot(labeled: dict[str, list[float]], token: list[float]) -> str:
    """An SVG of labeled tokens (name -> [x, y]) and one unlabelled token [x, y].

    Points closer than 5 units in the drawing share one node and one label ("cat / dog");
    a labeled point under the "?" keeps its label beside the "?", which is drawn on top.

    Example:
        >>> svg = communication_plot({"cat": [0.1, 0.2], "truck": [0.9, 0.4]}, [0.5, 0.5])
        >>> svg.count('class="label"')
        2
    """
    names = list(labeled)
    drawn = fit_to_drawing([labeled[name] for name in names], token)
    marker = drawn[-1]
    nodes = _merge_close(dict(zip(names, drawn[:-1], strict=True)))
    labels = place_labels([(p, label_lines(group)) for p, group in nodes], marker)
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {HEIGHT}" '
        f'class="space" role="img" aria-label="{escape(map_description(nodes, marker))}">',
        f'<rect x="1" y="1" width="{WIDTH - 2}" height="{HEIGHT - 2}" class="frame"/>',
    ]
    for label in labels:
        if label.leader:
            (x1, y1), (x2, y2) = label.leader
            parts.append(f'<line x1="{x1}" y1="{y1}" x2="{x2}" y2="{y2}" class="leader"/>')
    parts += [f'<circle cx="{x}" cy="{y}" r="{POINT_R:g}" class="known"/>' for (x, y), _ in nodes]
    parts += [_label_svg(label) for label in labels]
    x, y = marker
    parts.append(f'<circle cx="{x}" cy="{y}" r="{MARKER_R - 1:g}" class="new"/>')
    parts.append(
        f'<text x="{x}" y="{round(y + 5, 1)}" class="new-mark" text-anchor="middle">?</text>'
    )
    parts.append("</svg>")
    return "".join(parts)


NEAREST_DESCRIBED = 3
"""How many labelled points a map's text alternative names, nearest the "?" first."""


def map_description(nodes: Sequence[tuple[Point, Sequence[str]]], marker: Point) -> str:
    """A map's text alternative: what a sighted person reads off it, the labelled points
    nearest the "?" in order of distance in the drawing (no distances, nothing more).

    Example:
        >>> text = map_description([((0, 0), ["cat"]), ((10, 0), ["dog", "horse"])], (9, 0))
        >>> text.split("Nearest the ?: ")[1]
        'dog and horse (one point), then cat.'
    """
    near = sorted(nodes, key=lambda node: math.dist(node[0], marker))[:NEAREST_DESCRIBED]
    names = [" and ".join(group) + (" (one point)" if len(group) > 1 else "") for _, group in near]
    return (
        f"A map of messages: {len(nodes)} labelled points and a new one, marked ?. "
        f"Nearest the ?: {', then '.join(names)}."
    )


def _label_svg(label: Label) -> str:
    x, y = label.x, label.baseline
    if len(label.lines) == 1:
        content = escape(label.lines[0])
    else:
        content = "".join(
            f'<tspan x="{x}" y="{round(y + i * LINE * FONT_SIZE, 1)}">{escape(line)}</tspan>'
            for i, line in enumerate(label.lines)
        )
    return f'<text x="{x}" y="{y}" text-anchor="start" class="label">{content}</text>'


# --- measuring a drawn map ---------------------------------------------------------------


@dataclass(frozen=True)
class Legibility:
    """What can go wrong in a drawn map, counted; ``overlaps`` is 0 for a legible one."""

    label_label: int
    """Pairs of label lines of different labels that overlap."""
    label_point: int
    """(label line, point) pairs that overlap; a label's own point counts."""
    label_marker: int
    """Label lines that overlap the "?" marker."""
    leader_crossings: int
    """Leader lines that cross a label line or another leader line."""
    outside: int
    """Label lines not wholly inside the drawing."""
    marker_gap: float
    """The smallest distance from the marker's edge to a label line (inf without labels)."""
    spread: float
    """The area of the points' bounding box as a fraction of the drawing's area."""
    hull: float
    """The area of the points' convex hull as a fraction of the drawing's area."""
    points_under_marker: int = 0
    """Labeled points whose center the marker covers (by design in an attention check)."""

    @property
    def overlaps(self) -> int:
        return (
            self.label_label
            + self.label_point
            + self.label_marker
            + self.leader_crossings
            + self.outside
        )


@dataclass(frozen=True)
class DrawnMap:
    """What a drawn map shows, read back from its SVG."""

    points: list[Circle]
    """The labeled nodes."""
    marker: Circle
    """The "?" node, its stroke included."""
    lines: list[tuple[int, str, Box]]
    """Every line of label text: (which label, text, the box it covers)."""
    leaders: list[Segment]


def read_map(svg: str) -> DrawnMap:
    """Read a map drawn by ``communication_plot`` (or any SVG with its classes) back.

    Label lines are taken as boxes of ``label_width`` (a safe bound of the rendered width)
    by ``ASCENT`` + ``DESCENT``; ``text-anchor`` is honored, so maps drawn by other
    placements are read the same way.
    """
    ns = "{http://www.w3.org/2000/svg}"
    root = ET.fromstring(svg)
    points, marker = [], None
    for circle in root.iter(f"{ns}circle"):
        x, y, r = (float(circle.get(k, 0)) for k in ("cx", "cy", "r"))
        if circle.get("class") == "new":
            marker = (x, y, r + 1.0)  # the stroke's outer half
        else:
            points.append((x, y, r))
    if marker is None:
        raise ValueError("the map has no unlabelled node (circle class 'new')")
    lines: list[tuple[int, str, Box]] = []
    for index, text in enumerate(t for t in root.iter(f"{ns}text") if t.get("class") == "label"):
        for span in list(text.iter(f"{ns}tspan")) or [text]:
            content = "".join(span.itertext())
            x = float(span.get("x", text.get("x", 0)))
            baseline = float(span.get("y", text.get("y", 0)))
            width = label_width(content)
            shift = {"middle": width / 2, "end": width}.get(text.get("text-anchor", "start"), 0.0)
            lines.append((index, content, line_box(x - shift, baseline, content)))
    leaders = [
        (
            (float(line.get("x1", 0)), float(line.get("y1", 0))),
            (float(line.get("x2", 0)), float(line.get("y2", 0))),
        )
        for line in root.iter(f"{ns}line")
        if line.get("class") == "leader"
    ]
    return DrawnMap(points, marker, lines, leaders)


def map_legibility(svg: str) -> Legibility:
    """Measure a map drawn by ``communication_plot`` from its SVG text alone."""
    return legibility(read_map(svg))


def legibility(drawn: DrawnMap) -> Legibility:
    """Count what makes a drawn map hard to read (touching is not overlapping)."""
    points, marker, leaders = drawn.points, drawn.marker, drawn.leaders
    lines = [(index, box) for index, _, box in drawn.lines]
    label_label = sum(
        1
        for a, (i, box) in enumerate(lines)
        for j, other in lines[a + 1 :]
        if i != j and _boxes_distance(box, other) < 0
    )
    label_point = sum(1 for _, box in lines for p in points if _box_circle_distance(box, p) < p[2])
    label_marker = sum(1 for _, box in lines if _box_circle_distance(box, marker) < marker[2])
    crossings = sum(  # a leader ends on its own label's edge: that one is not crossed
        1
        for seg in leaders
        for _, box in lines
        if _segment_hits_box(seg, box) and _box_circle_distance(box, (*seg[1], 0.0)) > 1.0
    )
    crossings += sum(
        1
        for a, seg in enumerate(leaders)
        for other in leaders[a + 1 :]
        if _segments_cross(seg, other)
    )
    outside = sum(1 for _, b in lines if b[0] < 0 or b[1] < 0 or b[2] > WIDTH or b[3] > HEIGHT)
    gap = min((_box_circle_distance(box, marker) - marker[2] for _, box in lines), default=math.inf)
    centers = [(x, y) for x, y, _ in [*points, marker]]
    xs, ys = [p[0] for p in centers], [p[1] for p in centers]
    area = WIDTH * HEIGHT
    spread = (max(xs) - min(xs)) * (max(ys) - min(ys)) / area
    return Legibility(
        label_label,
        label_point,
        label_marker,
        crossings,
        outside,
        gap,
        spread,
        _hull_area(centers) / area,
        sum(1 for p in points if math.dist(p[:2], marker[:2]) < marker[2]),
    )


def _hull_area(points: list[Point]) -> float:
    """Area of the convex hull (Andrew's monotone chain, then the shoelace formula)."""
    unique = sorted(set(points))
    if len(unique) < 3:
        return 0.0

    def cross(o: Point, a: Point, b: Point) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(seq: list[Point]) -> list[Point]:
        chain: list[Point] = []
        for p in seq:
            while len(chain) >= 2 and cross(chain[-2], chain[-1], p) <= 0:
                chain.pop()
            chain.append(p)
        return chain

    hull = half(unique)[:-1] + half(unique[::-1])[:-1]
    return abs(sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(hull, hull[1:] + hull[:1]))) / 2


def accuracy_chart(groups: dict[str, tuple[float, float, float]], chance: float = 0.5) -> str:
    """A bar chart of accuracy per group with 95% intervals: name -> (acc, low, high).

    Each value is written above its interval's top, so no interval line crosses it, on a
    white halo that keeps it legible over the grid and the chance line; the chance line
    is labeled in the right margin.
    """
    width, height, left, right, top_margin, bottom = 560, 270, 48, 92, 26, 40
    inner_h = height - bottom - top_margin
    plot_right = width - right
    bar_w = (plot_right - left) / max(len(groups), 1)
    halo = 'stroke="#fff" stroke-width="3" paint-order="stroke"'

    def y_of(value: float) -> float:
        return top_margin + (1 - value) * inner_h

    summary = "; ".join(f"{name} {acc:.1%}" for name, (acc, _, _) in groups.items())
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" class="chart" '
        f'role="img" aria-label="accuracy per group with 95% intervals: {escape(summary)}">'
    ]
    for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = round(y_of(tick), 1)
        parts.append(f'<line x1="{left}" x2="{plot_right}" y1="{y}" y2="{y}" class="grid"/>')
        parts.append(f'<text x="{left - 6}" y="{y + 4}" text-anchor="end">{tick:.0%}</text>')
    chance_y = round(y_of(chance), 1)
    parts.append(
        f'<line x1="{left}" x2="{plot_right}" y1="{chance_y}" y2="{chance_y}" class="chance"/>'
    )
    parts.append(
        f'<text x="{plot_right + 6}" y="{chance_y + 4}" class="chance-label" fill="#c0392b">'
        f"chance ({chance:.0%})</text>"
    )
    for i, (name, (acc, low, high)) in enumerate(groups.items()):
        x = left + i * bar_w + bar_w * 0.15
        w = bar_w * 0.7
        cx = x + w / 2
        base = y_of(0.0)
        top = y_of(acc)
        parts.append(
            f'<rect x="{x:.1f}" y="{top:.1f}" width="{w:.1f}" height="{base - top:.1f}" '
            'class="bar"/>'
        )
        y_low, y_high = y_of(low), y_of(high)
        cap = min(8.0, w / 4)
        parts.append(
            f'<path d="M{cx:.1f} {y_low:.1f}V{y_high:.1f}M{cx - cap:.1f} {y_high:.1f}'
            f'h{2 * cap:.1f}M{cx - cap:.1f} {y_low:.1f}h{2 * cap:.1f}" class="ci" fill="none"/>'
        )
        parts.append(
            f'<text x="{cx:.1f}" y="{height - bottom + 16}" text-anchor="middle">'
            f"{escape(name)}</text>"
        )
        label_y = min(top, y_high) - 6  # above the bar and the interval's upper cap
        parts.append(
            f'<text x="{cx:.1f}" y="{label_y:.1f}" text-anchor="middle" class="value" {halo}>'
            f"{acc:.1%}</text>"
        )
    parts.append("</svg>")
    return "".join(parts)


SERIES_COLORS = ("#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#000000")
"""Okabe and Ito's palette, told apart with color blindness; each series also has its own
marker shape, so the chart reads in grayscale too."""
_MARKERS = (
    "M{x} {y}m-4 0a4 4 0 1 0 8 0a4 4 0 1 0-8 0z",  # circle
    "M{x} {y}m-3.6-3.6h7.2v7.2h-7.2z",  # square
    "M{x} {y}m0-5l5 5-5 5-5-5z",  # diamond
    "M{x} {y}m0-5l4.6 8h-9.2z",  # triangle
)


def learning_curve(
    blocks: Sequence[str],
    series: dict[str, dict[int, tuple[float, float, float, int]]],
    chance: float,
    title: str,
) -> str:
    """A line chart of accuracy per block of rounds with 95% intervals, one line per series.

    ``blocks``: the x axis's labels (e.g. "1-5", "6-10"); ``series``: name -> block index
    -> (accuracy, low, high, rounds). A block a series has no rounds in breaks its line.
    Series are shifted a little sideways so that their intervals do not hide each other;
    each point's tooltip (``<title>``) gives its numbers; the legend is under the x axis,
    the chance line's label in the right margin.
    """
    width, left, right, top, inner_h = 560, 48, 84, 34, 200
    plot_right, bottom_y = width - right, top + inner_h
    slot = (plot_right - left) / max(len(blocks), 1)
    dodge = min(6.0, slot * 0.5 / max(len(series), 1))

    def y_of(value: float) -> float:
        return round(top + (1 - value) * inner_h, 1)

    def x_of(block: int, index: int) -> float:
        return round(left + (block + 0.5) * slot + (index - (len(series) - 1) / 2) * dodge, 1)

    legend, legend_h = _legend(list(series), left, width - 16, bottom_y + 46)
    height = bottom_y + 46 + legend_h
    summary = "; ".join(
        f"{name}: " + ", ".join(f"{blocks[b]} {acc:.0%}" for b, (acc, *_) in sorted(pts.items()))
        for name, pts in series.items()
    )
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" '
        f'class="chart learning" role="img" aria-label="{escape(title)}, accuracy per block '
        f'of rounds with 95% intervals: {escape(summary)}">',
        f'<text x="{left}" y="18" class="title" font-weight="bold">{escape(title)}</text>',
    ]
    parts += _y_axis(left, plot_right, y_of)
    parts += _x_axis(blocks, left, slot, bottom_y)
    chance_y = y_of(chance)
    parts.append(
        f'<line x1="{left}" x2="{plot_right}" y1="{chance_y}" y2="{chance_y}" class="chance"/>'
    )
    for index, (name, points) in enumerate(series.items()):
        parts += _series_svg(name, index, points, blocks, x_of, y_of)
    parts.append(
        f'<text x="{plot_right + 6}" y="{chance_y + 4}" class="chance-label" fill="#c0392b">'
        f"chance ({chance:.0%})</text>"
    )
    parts += legend
    parts.append("</svg>")
    return "".join(parts)


def _y_axis(left: float, right: float, y_of: Callable[[float], float]) -> list[str]:
    parts = []
    for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = y_of(tick)
        parts.append(f'<line x1="{left}" x2="{right}" y1="{y}" y2="{y}" class="grid"/>')
        parts.append(f'<text x="{left - 6}" y="{y + 4}" text-anchor="end">{tick:.0%}</text>')
    return parts


def _x_axis(blocks: Sequence[str], left: float, slot: float, bottom_y: float) -> list[str]:
    """Block labels under the axis; every n-th only where they would not fit side by side."""
    widest = max((label_width(b) for b in blocks), default=0.0)
    every = max(1, math.ceil(widest / slot))
    parts = [
        f'<text x="{round(left + (i + 0.5) * slot, 1)}" y="{bottom_y + 16}" '
        f'text-anchor="middle">{escape(label)}</text>'
        for i, label in enumerate(blocks)
        if i % every == 0
    ]
    middle = round(left + len(blocks) * slot / 2, 1)
    parts.append(f'<text x="{middle}" y="{bottom_y + 32}" text-anchor="middle">rounds</text>')
    return parts


def _series_svg(
    name: str,
    index: int,
    points: dict[int, tuple[float, float, float, int]],
    blocks: Sequence[str],
    x_of: Callable[[int, int], float],
    y_of: Callable[[float], float],
) -> list[str]:
    """One series: its line (broken where a block is missing), intervals and markers."""
    color = SERIES_COLORS[index % len(SERIES_COLORS)]
    marker = _MARKERS[index % len(_MARKERS)]
    parts = []
    run: list[str] = []
    for block in range(len(blocks) + 1):
        if block in points:
            run.append(f"{x_of(block, index)},{y_of(points[block][0])}")
            continue
        if len(run) > 1:
            parts.append(
                f'<polyline points="{" ".join(run)}" fill="none" stroke="{color}" '
                'stroke-width="2" class="series-line"/>'
            )
        run = []
    for block, (acc, low, high, n) in sorted(points.items()):
        x, y = x_of(block, index), y_of(acc)
        tip = f"{name}, rounds {blocks[block]}: {acc:.1%} [{low:.3f}, {high:.3f}], {n} rounds"
        parts.append(
            f'<path d="M{x} {y_of(low)}V{y_of(high)}M{x - 3} {y_of(high)}h6M{x - 3} '
            f'{y_of(low)}h6" stroke="{color}" stroke-width="1.5" fill="none" class="interval"/>'
        )
        parts.append(
            f'<path d="{marker.format(x=x, y=y)}" fill="{color}" class="point">'
            f"<title>{escape(tip)}</title></path>"
        )
    return parts


def _legend(names: list[str], left: float, right: float, top: float) -> tuple[list[str], float]:
    """Legend entries (line and marker, then the name) left to right, wrapping onto rows;
    returns the SVG parts and the height they take."""
    parts, x, row = [], left, 0
    for index, name in enumerate(names):
        shown = _cut(name, right - left - 44)  # only a name wider than a row is cut
        entry = 30 + label_width(shown) + 14
        if x > left and x + entry > right:
            x, row = left, row + 1
        y = top + row * 20
        color = SERIES_COLORS[index % len(SERIES_COLORS)]
        marker = _MARKERS[index % len(_MARKERS)].format(x=round(x + 12, 1), y=y)
        parts.append(
            f'<line x1="{x}" x2="{round(x + 24, 1)}" y1="{y}" y2="{y}" stroke="{color}" '
            f'stroke-width="2"/><path d="{marker}" fill="{color}"/>'
            f'<text x="{round(x + 30, 1)}" y="{y + 4}" class="legend">{escape(shown)}</text>'
        )
        x += entry
    return parts, (row + 1) * 20 if names else 0.0
