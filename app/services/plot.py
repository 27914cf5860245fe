"""Server-drawn SVG: the communication-space plot and the analysis bar chart.

The plot holds only what the participant should see: eight labelled nodes and one
unlabelled node. Coordinates are rescaled to the drawing, so raw token values (which
could identify a team) are not in the page either.
"""

from __future__ import annotations

from html import escape

WIDTH = HEIGHT = 360
MARGIN = 44


def _scale(points: list[list[float]]) -> tuple[float, float, float]:
    xs = [p[0] for p in points]
    ys = [p[1] for p in points]
    span = max(max(xs) - min(xs), max(ys) - min(ys), 1e-9)
    return min(xs), min(ys), span


def communication_plot(labelled: dict[str, list[float]], token: list[float]) -> str:
    """An SVG of labelled tokens (name -> [x, y]) and one unlabelled token [x, y].

    Both axes share one scale so distances in the picture are distances in the space.
    """
    points = [*labelled.values(), token]
    x0, y0, span = _scale(points)
    inner = WIDTH - 2 * MARGIN

    def at(p: list[float]) -> tuple[float, float]:
        x = MARGIN + (p[0] - x0) / span * inner
        y = HEIGHT - MARGIN - (p[1] - y0) / span * inner
        return round(x, 1), round(y, 1)

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {HEIGHT}" '
        'class="space" role="img" aria-label="communication space with labelled points '
        'and one new point marked with a question mark">',
        f'<rect x="1" y="1" width="{WIDTH - 2}" height="{HEIGHT - 2}" class="frame"/>',
    ]
    qx, qy = at(token)
    nodes = _merge_close({name: at(p) for name, p in labelled.items()})
    obstacles = [(qx, qy, 9.0)] + [(x, y, 6.0) for (x, y), _ in nodes]
    taken: list[Box] = []
    for (x, y), names in nodes:
        label = " / ".join(names)
        tx, ty, anchor, box = _label_place(x, y, 7.0 * len(label), obstacles, taken)
        taken.append(box)
        parts.append(f'<circle cx="{x}" cy="{y}" r="6" class="known"/>')
        parts.append(
            f'<text x="{tx}" y="{ty}" text-anchor="{anchor}" class="label">{escape(label)}</text>'
        )
    x, y = qx, qy
    parts.append(f'<circle cx="{x}" cy="{y}" r="9" class="new"/>')
    parts.append(f'<text x="{x}" y="{y + 5}" class="new-mark" text-anchor="middle">?</text>')
    parts.append("</svg>")
    return "".join(parts)


Box = tuple[float, float, float, float]  # left, top, right, bottom


def _label_place(
    x: float,
    y: float,
    width: float,
    obstacles: list[tuple[float, float, float]],
    taken: list[Box],
) -> tuple[float, float, str, Box]:
    """Where a node's label goes: right of it, else left, above or below; the first spot
    inside the drawing that covers no node (the unlabelled one above all) and no label."""

    def clear(box: Box) -> bool:
        left, top, right, bottom = box
        if left < 2 or top < 2 or right > WIDTH - 2 or bottom > HEIGHT - 2:
            return False
        for ox, oy, r in obstacles:
            if (ox, oy) != (x, y) and left - r < ox < right + r and top - r < oy < bottom + r:
                return False
        return not any(left < b[2] and b[0] < right and top < b[3] and b[1] < bottom for b in taken)

    spots = [
        (x + 9, y + 4, "start", (x + 9, y - 10, x + 9 + width, y + 4)),
        (x - 9, y + 4, "end", (x - 9 - width, y - 10, x - 9, y + 4)),
        (x, y - 10, "middle", (x - width / 2, y - 24, x + width / 2, y - 10)),
        (x, y + 18, "middle", (x - width / 2, y + 4, x + width / 2, y + 18)),
    ]
    for tx, ty, anchor, box in spots:
        if clear(box):
            return round(tx, 1), round(ty, 1), anchor, box
    tx, ty, anchor, box = spots[0] if x < WIDTH / 2 else spots[1]
    return round(tx, 1), round(ty, 1), anchor, box


def _merge_close(
    points: dict[str, tuple[float, float]], within: float = 5.0
) -> list[tuple[tuple[float, float], list[str]]]:
    """Nodes that would overlap in the drawing become one node with all their names."""
    merged: list[tuple[tuple[float, float], list[str]]] = []
    for name, (x, y) in sorted(points.items()):
        for (mx, my), names in merged:
            if abs(mx - x) <= within and abs(my - y) <= within:
                names.append(name)
                break
        else:
            merged.append(((x, y), [name]))
    return merged


def accuracy_chart(groups: dict[str, tuple[float, float, float]]) -> str:
    """A bar chart of accuracy per group with 95% intervals: name -> (acc, low, high)."""
    width, height, left, bottom = 520, 260, 48, 40
    inner_h = height - bottom - 16
    bar_w = (width - left - 16) / max(len(groups), 1)
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" class="chart" '
        'role="img" aria-label="accuracy per group">'
    ]
    for tick in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = round(16 + (1 - tick) * inner_h, 1)
        parts.append(f'<line x1="{left}" x2="{width - 8}" y1="{y}" y2="{y}" class="grid"/>')
        parts.append(f'<text x="{left - 6}" y="{y + 4}" text-anchor="end">{tick:.0%}</text>')
    for i, (name, (acc, low, high)) in enumerate(groups.items()):
        x = left + i * bar_w + bar_w * 0.15
        w = bar_w * 0.7
        top = 16 + (1 - acc) * inner_h
        parts.append(
            f'<rect x="{x:.1f}" y="{top:.1f}" width="{w:.1f}" height="{16 + inner_h - top:.1f}" '
            'class="bar"/>'
        )
        cx = x + w / 2
        y_low, y_high = 16 + (1 - low) * inner_h, 16 + (1 - high) * inner_h
        parts.append(
            f'<line x1="{cx:.1f}" x2="{cx:.1f}" y1="{y_low:.1f}" y2="{y_high:.1f}" class="ci"/>'
        )
        parts.append(
            f'<text x="{cx:.1f}" y="{height - bottom + 16}" text-anchor="middle">'
            f"{escape(name)}</text>"
        )
        parts.append(f'<text x="{cx:.1f}" y="{top - 4:.1f}" text-anchor="middle">{acc:.1%}</text>')
    half = round(16 + 0.5 * inner_h, 1)
    parts.append(f'<line x1="{left}" x2="{width - 8}" y1="{half}" y2="{half}" class="chance"/>')
    parts.append("</svg>")
    return "".join(parts)
