"""The annotator in the real node graph, paced: labelled images come out, one per merged frame, scaled up."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from csr_ros.bag.reader import decode, decode_image, open_bag
from test.ros_helpers import REPO_ROOT

BAG = REPO_ROOT / "bags" / "room200000" / "walkthrough"


def test_annotator_publishes_labelled_frames(ros_env: dict[str, str], tmp_path: Path) -> None:
    rec = tmp_path / "rec"
    echo = f"{sys.executable} -m csr_ros.tools.echo"
    recorder = f"{echo} /csr/annotated_image --record {rec} --count 10 --quiet"
    # Paced: the bag_player waits for each frame's graph update (at most 2 out), so however loaded the
    # machine, the encoder drops no frame and every frame reaches the annotator with its node ids.
    command = [
        sys.executable, "-m", "csr_ros.tools.launch", "--bags", str(BAG), "--rate", "3", "--pace", "2",
        "--nodes", "detector", "encoder", "graph_builder", "annotator", "--set", "encoder.threads=1",
        "--until", "rec", "--extra", f"rec={recorder}", "--drain-timeout", "30",
    ]  # fmt: skip
    result = subprocess.run(command, env=ros_env, capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert result.returncode == 0, result.stdout[-4000:]
    with open_bag(rec) as bag:
        images = [decode(m) for m in bag.messages()]
    assert len(images) >= 10
    first = decode_image(images[0])
    assert first.shape == (448, 448, 3)
    # Boxes are drawn in pure green (or red): such pixels do not occur in the rendered rooms' raw frames.
    drawn = [np.any(np.all(decode_image(m) == (60, 200, 90), axis=2)) for m in images]
    assert any(drawn)
