"""The picture of a run on real frames: frames with node ids (flagged ones red), node count over time."""

from __future__ import annotations

import numpy as np

from csr_ros.viz.episode_figure import GREEN, RED, YELLOW, FrameView, draw_node_growth, draw_real_summary


def view(n: int, first_node: int) -> FrameView:
    rgb = np.full((120, 160, 3), 128, np.uint8)
    boxes = np.array([[10 + 40 * i, 20, 40 + 40 * i, 90] for i in range(n)], np.float32).reshape(n, 4)
    return FrameView(rgb, boxes, np.full(n, -1, np.int64), np.arange(first_node, first_node + n))


def has_color(img: np.ndarray, color: tuple[int, int, int]) -> bool:
    return bool(np.all(img == np.array(color, np.uint8), axis=2).any())


def test_the_real_run_picture_marks_flagged_nodes_and_draws_both_growth_curves() -> None:
    frames = {"walkthrough": [view(2, 0), view(3, 0), view(3, 1)], "unshuffle": [view(1, 0), view(2, 5)]}
    picture = draw_real_summary(frames, {"walkthrough": set(), "unshuffle": {6}}, {"walkthrough": [2, 3, 4],
                                "unshuffle": [1, 3]}, ["a line"])  # fmt: skip
    assert picture.dtype == np.uint8 and picture.shape[1] >= 640
    assert picture.shape[0] > 2 * (120 + 28)  # two rows of frames, the plot and the text
    assert has_color(picture, RED)  # unshuffle node 6 is flagged
    only_walkthrough = draw_real_summary({"walkthrough": frames["walkthrough"]}, {}, {"walkthrough": [2]}, [])
    assert not has_color(only_walkthrough, RED)


def test_node_growth_draws_one_curve_per_phase_scaled_to_the_largest() -> None:
    plot = draw_node_growth({"walkthrough": [1, 5, 10], "unshuffle": [2, 2, 2]}, 400)
    assert plot.shape == (160, 400, 3)
    assert has_color(plot, GREEN) and has_color(plot, YELLOW)
    flat = draw_node_growth({"walkthrough": []}, 300)  # nothing merged: an empty plot, no error
    assert not has_color(flat, GREEN)
