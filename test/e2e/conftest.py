"""What the end-to-end files share: the in-process reference of the shipped episode (the parity criteria),
computed once per test run by whichever xdist worker needs it first; the others read its JSON."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import pytest
import torch
from filelock import FileLock

from csr_ros.bag.reader import read_episode
from csr_ros.model.checkpoint import shipped_checkpoint
from csr_ros.model.inference import FrameEncoder
from csr_ros.model.precision import AUTO
from csr_ros.pipeline import load_colour_weight, load_pipeline_configs, run_episode
from test.ros_helpers import REPO_ROOT

EPISODE = REPO_ROOT / "bags" / "room200000"


def compute_in_process_reference() -> dict[str, Any]:
    """The shipped episode through `pipeline.run_episode` as the nodes run it (gt boxes, one torch thread, the
    encoder node's bf16 default), reduced to what the parity tests compare, as plain JSON values."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the encoder node ran
    try:
        # The node's bf16 default: bf16 where the hardware has it, else fp32 (the same choice here).
        encoder = FrameEncoder(
            shipped_checkpoint("scene"),
            shipped_checkpoint("object"),
            bf16=AUTO,
            colour_weight=load_colour_weight(),
        )
        detection, mapping, change = load_pipeline_configs()
        detection = dataclasses.replace(detection, backend="gt")
        w, u = read_episode(EPISODE / "walkthrough"), read_episode(EPISODE / "unshuffle")
        reference = run_episode(w, u, encoder, detection, mapping, change)
    finally:
        torch.set_num_threads(threads)
    changes = reference.changes
    return {
        "assignments": [
            [a.tolist() for a in p.assignments] for p in (reference.walkthrough, reference.unshuffle)
        ],
        "method": changes.method,
        "matches": [
            [m.walkthrough_node, m.unshuffle_node, bool(m.moved), m.evidence] for m in changes.matches
        ],
        "displacements": [float(m.displacement) for m in changes.matches],
        "scene_similarities": [float(m.scene_similarity) for m in changes.matches],
        "gone": list(changes.gone),
        "appeared": list(changes.appeared),
        "plan_actions": list(reference.plan.actions),
    }


@pytest.fixture(scope="session")
def in_process_reference(tmp_path_factory: pytest.TempPathFactory, testrun_uid: str) -> dict[str, Any]:
    basetemp = tmp_path_factory.getbasetemp()
    # An xdist worker's basetemp is a folder of this run's; the run's own is pytest's rotated one.
    root = basetemp.parent if os.environ.get("PYTEST_XDIST_WORKER") else basetemp
    path = Path(root) / f"in-process-reference-{testrun_uid}.json"
    with FileLock(f"{path}.lock"):
        if not path.is_file():
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(compute_in_process_reference()))
            tmp.replace(path)
        return json.loads(path.read_text())
