"""One picture of a run: for each truly moved object, the walkthrough frame and the unshuffle frame that show
it best, every box labelled with its global node id, flagged-moved nodes in red, the ground-truth moved
object outlined in yellow; a text panel with the summary underneath (draw_summary). On real frames, with no
ground truth: frames of each phase with node ids and the node count over time (draw_real_summary). cv2 only
(no plotting library)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from csr_ros.core.types import Phase
from csr_ros.viz.image_file import write_image

if TYPE_CHECKING:
    from csr_ros.core.change_detection import ChangeReport
    from csr_ros.pipeline import PhaseResult
    from csr_ros.sim.episode import Episode
    from csr_ros.sim.execute import ExecutionResult
    from csr_ros.sim.types import Observation

SCALE = 2
RED, GREEN, YELLOW, WHITE, GREY = (220, 40, 40), (60, 200, 90), (255, 215, 0), (255, 255, 255), (40, 40, 40)


@dataclass(frozen=True)
class FrameView:
    """One frame as the pipeline saw it: RGB, the kept boxes, their instance ids and global node ids."""

    rgb: np.ndarray
    boxes: np.ndarray
    instance_ids: np.ndarray
    node_ids: np.ndarray


def _best_frame(frames: Sequence[FrameView], instance: int) -> int | None:
    best, best_area = None, 0.0
    for k, f in enumerate(frames):
        for box, inst in zip(f.boxes, f.instance_ids, strict=True):
            area = float((box[2] - box[0]) * (box[3] - box[1]))
            if int(inst) == instance and area > best_area:
                best, best_area = k, area
    return best


def _text(
    img: np.ndarray,
    text: str,
    org: tuple[int, int],
    color: tuple[int, int, int],
    scale: float = 0.5,
    outline: bool = True,
) -> None:
    if outline:  # readable on any image; plain text on the solid bands
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def label_boxes(
    rgb: np.ndarray,
    boxes: np.ndarray,
    labels: Sequence[str],
    colors: Sequence[tuple[int, int, int]],
    scale: int,
) -> np.ndarray:
    """The image scaled up by `scale` with each box drawn in its color and labelled."""
    h, w = rgb.shape[:2]
    out = cv2.resize(rgb, (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    for box, label, color in zip(boxes, labels, colors, strict=True):
        x0, y0, x1, y1 = (int(round(float(v) * scale)) for v in box)
        cv2.rectangle(out, (x0, y0), (x1 - 1, y1 - 1), color, 2 if color == RED else 1)
        _text(out, label, (x0 + 3, max(14, y0 + 14)), color)
    return out


def draw_frame(
    view: FrameView | None, flagged: set[int], instance: int, title: str, size: int = 224
) -> np.ndarray:
    """The frame scaled up, boxes labelled with node ids; an empty tile when the object was never seen."""
    if view is None:
        tile = np.full((size * SCALE, size * SCALE, 3), 30, np.uint8)
        _text(tile, "not seen in this phase", (10, size), WHITE, 0.8, outline=False)
    else:
        colors = [RED if int(n) in flagged else GREEN for n in view.node_ids]
        tile = label_boxes(view.rgb, view.boxes, [str(int(n)) for n in view.node_ids], colors, SCALE)
        for box, inst in zip(view.boxes, view.instance_ids, strict=True):
            if int(inst) == instance:
                x0, y0, x1, y1 = (int(round(float(v) * SCALE)) for v in box)
                cv2.rectangle(tile, (x0 - 3, y0 - 3), (x1 + 2, y1 + 2), YELLOW, 2)
    band = np.full((28, tile.shape[1], 3), GREY, np.uint8)
    _text(band, title, (6, 19), WHITE, outline=False)
    return np.vstack([band, tile])


def draw_summary(
    walkthrough: Sequence[FrameView],
    unshuffle: Sequence[FrameView],
    moved_instances: Sequence[int],
    flagged_walkthrough: set[int],
    flagged_unshuffle: set[int],
    found_instances: set[int],
    lines: Sequence[str],
    names: dict[int, str] | None = None,
) -> np.ndarray:
    """The whole picture (RGB uint8): one row per moved object (walkthrough | unshuffle), then the text."""
    names = names or {}
    rows = []
    for inst in moved_instances:
        wk, uk = _best_frame(walkthrough, inst), _best_frame(unshuffle, inst)
        verdict = "FOUND" if inst in found_instances else "MISSED"
        label = f"object {inst} {names.get(inst, '')}".strip()
        left = draw_frame(
            walkthrough[wk] if wk is not None else None, flagged_walkthrough, inst,
            f"walkthrough: {label}" + (f", step {wk}" if wk is not None else ""),
        )  # fmt: skip
        right = draw_frame(
            unshuffle[uk] if uk is not None else None, flagged_unshuffle, inst,
            f"unshuffle: {verdict}" + (f", step {uk}" if uk is not None else ""),
        )  # fmt: skip
        gap = np.full((left.shape[0], 6, 3), 255, np.uint8)
        rows.append(np.hstack([left, gap, right]))
    width = rows[0].shape[1] if rows else 2 * 224 * SCALE + 6
    legend = [
        "red: node flagged as moved, green: other nodes, yellow outline: the truly moved object; "
        "labels are global node ids",
        *lines,
    ]
    panel = np.full((24 * len(legend) + 12, width, 3), GREY, np.uint8)
    for k, line in enumerate(legend):
        _text(panel, line, (8, 22 + 24 * k), WHITE, 0.5, outline=False)
    spacer = [np.full((6, width, 3), 255, np.uint8)]
    parts: list[np.ndarray] = []
    for row in rows:
        parts += [row, *spacer]
    return np.vstack([*parts, panel])


def draw_node_growth(counts: dict[str, Sequence[int]], width: int, height: int = 160) -> np.ndarray:
    """Nodes in each phase's map after every frame, as lines over the frame index (walkthrough green,
    unshuffle yellow): a map that stops growing when the camera revisits goes flat."""
    plot = np.full((height, width, 3), GREY, np.uint8)
    top = max([1, *[max(c) for c in counts.values() if len(c)]])
    longest = max([2, *[len(c) for c in counts.values()]])
    x0, x1, y0, y1 = 50, width - 12, 12, height - 24
    cv2.rectangle(plot, (x0, y0), (x1, y1), (90, 90, 90), 1)
    _text(plot, str(top), (8, y0 + 10), WHITE, 0.45, outline=False)
    _text(plot, "0", (30, y1), WHITE, 0.45, outline=False)
    _text(plot, f"nodes after each frame (frames 0-{longest - 1})", (x0, height - 6), WHITE, 0.45, False)
    for (name, series), color in zip(counts.items(), (GREEN, YELLOW), strict=False):
        if len(series) == 0:
            continue
        xs = x0 + (x1 - x0) * np.arange(len(series)) / (longest - 1)
        ys = y1 - (y1 - y0) * np.asarray(series, np.float64) / top
        points = np.stack([xs, ys], 1).round().astype(np.int32)
        cv2.polylines(plot, [points], False, color, 2, cv2.LINE_AA)
        _text(plot, f"{name} {series[-1]}", (int(points[-1][0]) - 120, int(points[-1][1]) - 6), color, 0.45)
    return plot


def draw_real_summary(
    frames: dict[str, Sequence[FrameView]],
    flagged: dict[str, set[int]],
    counts: dict[str, Sequence[int]],
    lines: Sequence[str],
    per_phase: int = 3,
) -> np.ndarray:
    """A run on real frames (no ground truth): per phase a row of evenly spaced frames, every box labelled
    with its global node id (red: flagged as moved), the node count over time, then the text."""
    rows = []
    for name, views in frames.items():
        if not views:
            continue
        picks = sorted({round(k) for k in np.linspace(0, len(views) - 1, per_phase)})
        tiles = []
        for k in picks:
            view = views[k]
            colors = [RED if int(n) in flagged.get(name, set()) else GREEN for n in view.node_ids]
            tile = label_boxes(view.rgb, view.boxes, [str(int(n)) for n in view.node_ids], colors, 1)
            band = np.full((28, tile.shape[1], 3), GREY, np.uint8)
            _text(band, f"{name}, frame {k}: {len(view.boxes)} boxes", (6, 19), WHITE, outline=False)
            tiles += [np.vstack([band, tile]), np.full((tile.shape[0] + 28, 6, 3), 255, np.uint8)]
        rows.append(np.hstack(tiles[:-1]))
    width = max([640, *[r.shape[1] for r in rows]])
    rows = [np.pad(r, ((0, 6), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    legend = ["labels are global node ids; red: node flagged as moved (nothing moved: a false alarm)", *lines]
    panel = np.full((24 * len(legend) + 12, width, 3), GREY, np.uint8)
    for k, line in enumerate(legend):
        _text(panel, line, (8, 22 + 24 * k), WHITE, 0.5, outline=False)
    return np.vstack([*rows, draw_node_growth(counts, width), panel])


def save_png(path: str, rgb: np.ndarray) -> None:
    write_image(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def rearrangement_figure(
    episode: Episode,
    setting: str,
    observations: dict[Phase, list[Observation]],
    views: dict[Phase, list[FrameView]],
    built: dict[Phase, PhaseResult],
    report: ChangeReport,
    execution: ExecutionResult,
    result: dict[str, Any],
) -> np.ndarray:
    """One episode as a picture (RGB): the top-down room with both trajectories and the executed plan, beside
    the walkthrough and unshuffle frames of every moved object (found or missed); `setting` names the
    evaluation row."""
    from csr_ros.viz.top_down import draw_episode

    w, u = built[Phase.WALKTHROUGH], built[Phase.UNSHUFFLE]
    found = {
        w.node_instance.get(m.walkthrough_node)
        for m in report.moved
        if w.node_instance.get(m.walkthrough_node) == u.node_instance.get(m.unshuffle_node)
    }
    m = result["metrics"]
    lines = [
        f"room {episode.room_seed}, {setting}: {result['changes']['correct']} of "
        f"{len(episode.moved)} moved "
        f"found ({result['changes']['flagged']} flagged); plan executed in {execution.actions} actions",
        f"end: {m['end_misplaced']} of {m['start_misplaced']} misplaced, Success {int(m['success'])}, "
        f"%FixedStrict {100 * m['fixed_strict']:.0f}, %E {100 * m['energy']:.0f}",
    ]
    summary = draw_summary(
        views[Phase.WALKTHROUGH],
        views[Phase.UNSHUFFLE],
        list(episode.moved),
        {x.walkthrough_node for x in report.moved},
        {x.unshuffle_node for x in report.moved},
        found,
        lines,
    )
    top = cv2.cvtColor(
        draw_episode(
            episode,
            [o.pose for o in observations[Phase.WALKTHROUGH]],
            [o.pose for o in observations[Phase.UNSHUFFLE]],
            plan_poses=[observations[Phase.UNSHUFFLE][-1].pose, *execution.poses],
        ),
        cv2.COLOR_BGR2RGB,
    )
    height = max(top.shape[0], summary.shape[0])

    def pad(img: np.ndarray) -> np.ndarray:
        return np.vstack([img, np.full((height - img.shape[0], img.shape[1], 3), 255, np.uint8)])

    return np.hstack([pad(top), np.full((height, 8, 3), 255, np.uint8), pad(summary)])
