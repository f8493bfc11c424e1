"""`csr_markers_png`: an offline, top-down picture of the map markers (what RViz or Foxglove would show of
/csr/markers, seen from above), for a README and for tests.

Orthographic onto the x-y plane of the room frame (z is up, docs/geometry.md): +x to the right, +y up the
picture, a 1 m grid. Cubes are filled squares and spheres filled discs (drawn lowest top first, so what
stands on a table covers it, as seen from above), LINE_LISTs thin lines under them, ARROWs arrows, text
labels beside their point without covering each other. From saved graphs and a change report (the markers
the map_markers node would publish) or from a recording of /csr/markers (its last state):

    csr_markers_png --graph runs/demo/graphs/room200000.walkthrough.npz \\
        --graph runs/demo/graphs/room200000.unshuffle.npz --changes runs/demo/changes.json --out markers.png
    csr_markers_png --recording runs/rec --out markers.png
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from csr_ros.viz.image_file import write_image
from csr_ros.viz.markers import (
    ARROW,
    CUBE,
    LINE_LIST,
    MAX_COORD_M,
    MOVED_COLOUR,
    PHASE_COLOURS,
    SPHERE,
    TEXT_VIEW_FACING,
    GraphNodes,
    MarkerSpec,
    apply_markers,
    build_markers,
    moves_from_dict,
    spec_from_marker,
)

BACKGROUND = (250, 250, 250)
GRID = (222, 222, 222)
INK = (60, 60, 60)
FONT = cv2.FONT_HERSHEY_SIMPLEX
LEGEND_PX = 34
MARKERS_TOPIC = "/csr/markers"
_FAR_PX = 100_000  # pixel coordinates are clipped to this (OpenCV takes int32; a hostile marker is far)


def bgr(rgba: Sequence[float]) -> tuple[int, int, int]:
    """A marker colour (RGBA 0-1) as the picture's BGR bytes (alpha left out: fill_bgr blends)."""
    r, g, b = (int(round(min(max(float(v), 0.0), 1.0) * 255)) for v in rgba[:3])
    return b, g, r


@dataclass(frozen=True)
class TopDown:
    """The orthographic projection: room x-y (m) in [x0, x1] x [y0, y1] to pixels, margin_px around."""

    x0: float
    y0: float
    x1: float
    y1: float
    px_per_m: float
    margin_px: int = 30

    @property
    def width(self) -> int:
        return int(math.ceil((self.x1 - self.x0) * self.px_per_m)) + 2 * self.margin_px

    @property
    def height(self) -> int:
        return int(math.ceil((self.y1 - self.y0) * self.px_per_m)) + 2 * self.margin_px

    def px(self, x: float, y: float) -> tuple[int, int]:
        """(column, row) of a room point; +y is up the picture."""
        col = self.margin_px + (x - self.x0) * self.px_per_m
        row = self.margin_px + (self.y1 - y) * self.px_per_m
        return int(round(min(max(col, -_FAR_PX), _FAR_PX))), int(round(min(max(row, -_FAR_PX), _FAR_PX)))


def _finite_xy(points: Iterable[Sequence[float]]) -> list[tuple[float, float]]:
    """The x-y of the points that are finite and within MAX_COORD_M (the others are not drawn)."""
    return [
        (float(p[0]), float(p[1])) for p in points if abs(p[0]) <= MAX_COORD_M and abs(p[1]) <= MAX_COORD_M
    ]


def view_of(
    markers: Sequence[MarkerSpec], px_per_m: float = 100.0, pad_m: float = 0.3, max_px: int = 2400
) -> TopDown:
    """A projection that shows every marker (pad_m around them), at most max_px wide or high."""
    points = _finite_xy(
        [m.position for m in markers if m.type in (CUBE, SPHERE, TEXT_VIEW_FACING)]
        + [p for m in markers if m.type in (LINE_LIST, ARROW) for p in m.points]
    )
    if not points:
        points = [(0.0, 0.0), (1.0, 1.0)]
    xs, ys = zip(*points, strict=True)
    x0, x1, y0, y1 = min(xs) - pad_m, max(xs) + pad_m, min(ys) - pad_m, max(ys) + pad_m
    scale = min(px_per_m, max_px / max(x1 - x0, y1 - y0, 1e-6))
    return TopDown(x0, y0, x1, y1, scale)


def render_markers(
    markers: Iterable[MarkerSpec], view: TopDown | None = None, title: str = "", legend: bool = True
) -> np.ndarray:
    """The top-down picture of the markers (ADD ones; apply_markers first for a stream) as BGR uint8."""
    markers = [m for m in markers if m.action == 0]
    view = view or view_of(markers)
    image = np.full((view.height + (LEGEND_PX if legend else 0), view.width, 3), BACKGROUND, np.uint8)
    _grid(image, view)
    lines = image.copy()
    for m in markers:
        if m.type == LINE_LIST:
            pts = _finite_xy(m.points)
            for a, b in zip(pts[0::2], pts[1::2], strict=False):
                cv2.line(lines, view.px(*a), view.px(*b), bgr(m.color), 1, cv2.LINE_AA)
    image[:] = cv2.addWeighted(lines, 0.45, image, 0.55, 0.0)
    shapes = [m for m in markers if m.type in (CUBE, SPHERE) and len(_finite_xy([m.position])) == 1]
    # Lowest top first (as seen from above, what stands on a table covers it); moved objects over the rest.
    for m in sorted(shapes, key=lambda m: (m.color == MOVED_COLOUR, m.position[2] + m.scale[2] / 2)):
        _fill(image, view, m)
    for m in markers:
        pts = _finite_xy(m.points)
        if m.type == ARROW and len(pts) == 2:
            a, b = view.px(*pts[0]), view.px(*pts[1])
            length = max(math.dist(a, b), 1.0)
            tip = min(12.0 / length, 0.5)
            for colour, thickness in ((INK, 4), (bgr(m.color), 2)):  # outlined: visible over a red fill too
                cv2.arrowedLine(image, a, b, colour, thickness, cv2.LINE_AA, tipLength=tip)
    _labels(image, view, [m for m in markers if m.type == TEXT_VIEW_FACING and m.text], shapes)
    if legend:
        _legend(image, view.height, title)
    return image


def fill_bgr(rgba: Sequence[float], under: Sequence[int] = BACKGROUND) -> tuple[int, int, int]:
    """The colour a fill of `rgba` leaves over a pixel of colour `under` (alpha-blended, as viewers do)."""
    alpha = _alpha(rgba)
    return tuple(int(round(alpha * c + (1 - alpha) * u)) for c, u in zip(bgr(rgba), under, strict=True))


def _alpha(rgba: Sequence[float]) -> float:
    a = float(rgba[3]) if len(rgba) > 3 else 1.0
    return min(max(a, 0.0), 1.0) if math.isfinite(a) else 1.0


def _fill(image: np.ndarray, view: TopDown, m: MarkerSpec) -> None:
    """A cube as a square, a sphere as a disc, blended with the marker's alpha, with a dark outline."""
    cx, cy = view.px(m.position[0], m.position[1])
    size = m.scale[0] if math.isfinite(m.scale[0]) and 0 < m.scale[0] < 1e3 else 0.1
    half = max(int(round(size * view.px_per_m / 2)), 2)
    x0, y0 = max(cx - half - 2, 0), max(cy - half - 2, 0)
    x1, y1 = min(cx + half + 3, image.shape[1]), min(cy + half + 3, image.shape[0])
    if x0 >= x1 or y0 >= y1:
        return  # outside the picture
    roi = image[y0:y1, x0:x1]
    layer = roi.copy()
    centre = (cx - x0, cy - y0)
    if m.type == CUBE:
        a, b = (centre[0] - half, centre[1] - half), (centre[0] + half, centre[1] + half)
        cv2.rectangle(layer, a, b, bgr(m.color), -1)
    else:
        cv2.circle(layer, centre, half, bgr(m.color), -1, cv2.LINE_AA)
    alpha = _alpha(m.color)
    cv2.addWeighted(layer, alpha, roi, 1.0 - alpha, 0.0, dst=roi)
    if m.type == CUBE:
        cv2.rectangle(roi, a, b, INK, 1)
    else:
        cv2.circle(roi, centre, half, INK, 1, cv2.LINE_AA)


def _grid(image: np.ndarray, view: TopDown) -> None:
    """Lines every 1 m (every 10^k m when that would be more than 40 lines), labelled in metres."""
    step = 10.0 ** max(math.ceil(math.log10(max(view.x1 - view.x0, view.y1 - view.y0, 1.0) / 40)), 0)
    for k in range(math.ceil(view.x0 / step), math.floor(view.x1 / step) + 1):
        x = k * step
        col = view.px(x, 0)[0]
        cv2.line(image, (col, view.margin_px // 2), (col, view.height - view.margin_px // 2), GRID, 1)
        if col < view.width - 60:  # not under the axis name
            cv2.putText(image, f"{x:g}", (col + 2, view.height - 4), FONT, 0.35, INK, 1, cv2.LINE_AA)
    for k in range(math.ceil(view.y0 / step), math.floor(view.y1 / step) + 1):
        y = k * step
        row = view.px(0, y)[1]
        cv2.line(image, (view.margin_px // 2, row), (view.width - view.margin_px // 2, row), GRID, 1)
        cv2.putText(image, f"{y:g}", (2, row - 2), FONT, 0.35, INK, 1, cv2.LINE_AA)
    cv2.putText(image, "x (m)", (view.width - 48, view.height - 4), FONT, 0.35, INK, 1, cv2.LINE_AA)
    cv2.putText(image, "y (m)", (4, 12), FONT, 0.35, INK, 1, cv2.LINE_AA)


def _labels(image: np.ndarray, view: TopDown, labels: list[MarkerSpec], shapes: list[MarkerSpec]) -> None:
    """Each label beside its point (right-up, left-up, right-down, left-down: the first free place)."""
    placed: list[tuple[int, int, int, int]] = []
    # A label belongs to the shape below it: start beside that shape, not on it.
    sizes = {(s.position[0], s.position[1]): s.scale[0] for s in shapes}
    for m in sorted(labels, key=lambda m: (m.position[1], m.position[0]), reverse=True):
        if len(_finite_xy([m.position])) != 1:
            continue
        (w, h), _ = cv2.getTextSize(m.text, FONT, 0.4, 1)
        cx, cy = view.px(m.position[0], m.position[1])
        size = sizes.get((m.position[0], m.position[1]), 0.1)
        r = int(min(size if math.isfinite(size) else 0.1, 1e3) * view.px_per_m / 2) + 2
        options = [(cx + r, cy - r), (cx - r - w, cy - r), (cx + r, cy + r + h), (cx - r - w, cy + r + h)]
        boxes = [(x, y - h, x + w, y + 2) for x, y in options]
        box = next((b for b in boxes if not any(_overlap(b, p) for p in placed)), boxes[0])
        placed.append(box)
        for colour, thickness in ((BACKGROUND, 3), (bgr(m.color), 1)):  # a halo, then the text
            cv2.putText(image, m.text, (box[0], box[3] - 2), FONT, 0.4, colour, thickness, cv2.LINE_AA)


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _legend(image: np.ndarray, top: int, title: str) -> None:
    y, x = top + 22, 10
    items = [("walkthrough", PHASE_COLOURS[0], CUBE), ("unshuffle", PHASE_COLOURS[1], SPHERE),
             ("moved", MOVED_COLOUR, ARROW)]  # fmt: skip
    for text, colour, kind in items:
        if kind == CUBE:
            cv2.rectangle(image, (x, y - 10), (x + 10, y), bgr(colour), -1)
        elif kind == SPHERE:
            cv2.circle(image, (x + 5, y - 5), 5, bgr(colour), -1, cv2.LINE_AA)
        else:
            cv2.arrowedLine(image, (x, y - 5), (x + 18, y - 5), bgr(colour), 2, cv2.LINE_AA, tipLength=0.4)
        cv2.putText(image, text, (x + 22, y), FONT, 0.42, INK, 1, cv2.LINE_AA)
        x += 34 + cv2.getTextSize(text, FONT, 0.42, 1)[0][0]
    if title:
        cv2.putText(image, title, (x + 10, y), FONT, 0.42, INK, 1, cv2.LINE_AA)


def markers_of_files(graph_paths: Sequence[Path], changes_path: Path | None) -> list[MarkerSpec]:
    """The markers the map_markers node would publish for saved graphs (one per phase; a later file of a
    phase wins) and a change report as JSON (csr_demo's changes.json)."""
    from csr_ros.core.phase_map import load_phase_map

    graphs = {}
    for path in graph_paths:
        phase_map, _ = load_phase_map(path)
        if phase_map.scene_graph is not None:
            graphs[int(phase_map.phase)] = GraphNodes.from_scene_graph(phase_map.scene_graph)
    moves = []
    if changes_path is not None:
        report = json.loads(changes_path.read_text(encoding="utf-8"))
        moves = moves_from_dict(report) if report else []
    return build_markers(graphs, moves).markers


def markers_of_recording(path: Path, topic: str = MARKERS_TOPIC) -> list[MarkerSpec]:
    """What a viewer shows after the recording's last MarkerArray on `topic`."""
    from csr_ros.bag.reader import decode, open_bag

    shown: dict[tuple[str, int], MarkerSpec] = {}
    with open_bag(path) as bag:
        if topic not in bag.topics:
            raise ValueError(f"{path} has no {topic} messages")
        for message in bag.messages([topic]):
            apply_markers(shown, [spec_from_marker(m) for m in decode(message).markers])
    return list(shown.values())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="csr_markers_png", description=__doc__.splitlines()[0])
    parser.add_argument("--graph", type=Path, action="append", default=[], help="saved graph file (repeat)")
    parser.add_argument("--changes", type=Path, help="change report as JSON (csr_demo's changes.json)")
    parser.add_argument("--recording", type=Path, help="a recording with /csr/markers (instead of --graph)")
    parser.add_argument("--topic", default=MARKERS_TOPIC, help="the markers topic of --recording")
    parser.add_argument("--out", type=Path, required=True, help="PNG (or .jpg) to write")
    parser.add_argument("--px-per-m", type=float, default=100.0, help="scale, pixels per metre")
    parser.add_argument("--title", default="", help="caption beside the legend")
    args = parser.parse_args(argv)
    if bool(args.recording) == bool(args.graph):
        parser.error("give --graph (with --changes) or --recording")
    try:
        if args.recording:
            markers = markers_of_recording(args.recording, args.topic)
        else:
            markers = markers_of_files(args.graph, args.changes)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"[csr_markers_png] error: {exc}", file=sys.stderr)
        return 1
    image = render_markers(markers, view_of(markers, args.px_per_m), args.title)
    try:
        write_image(args.out, image)
    except OSError as exc:
        print(f"[csr_markers_png] error: {exc}", file=sys.stderr)
        return 1
    print(f"[csr_markers_png] wrote {args.out} ({image.shape[1]}x{image.shape[0]}, {len(markers)} markers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
