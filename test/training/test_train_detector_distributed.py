"""train_detector on 2 gloo ranks (`torchrun --nproc-per-node 2` in a subprocess): the same per-step losses
and weights as 1 process on the same global batch (up to float summation order), rank 0 alone logs and
writes, and a 2-rank run stopped and resumed from its state.pt equals an uninterrupted 2-rank run exactly."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from csr_ros.datasets.training_set import TrainingSet, build_training_set
from csr_ros.model.detect import load_detector
from csr_ros.model.detector import DetectorConfig
from csr_ros.training.distributed import Ranks
from csr_ros.training.train_detector import DetectorTrainer, main

REPO = Path(__file__).resolve().parents[2]
TORCHRUN = Path(sys.executable).parent / "torchrun"
MODULE = "csr_ros.training.train_detector"
STEPS, STOP = 6, 3
# A tiny detector (64 px, width 8) on a global batch of 4 frames: 2 per rank.
TINY = ["--steps", str(STEPS), "--batch-size", "4", "--lr", "3e-3", "--image-size", "64", "--width", "8",
        "--head-channels", "8", "--device", "cpu", "--threads", "1"]  # fmt: skip
# Measured (float32, 6 steps): 1 vs 2 ranks differ by <= 4.5e-7 relative in the losses and <= 9.1e-6 absolute
# in the final weights and batch-norm statistics (the global batch norm's and the gradient sum's additions
# run in another order); the bounds leave about 10x room.
RTOL, ATOL = 5e-6, 1e-4
# bf16 autocast (the default): the first step's losses differ by 1.3e-4 relative (1.2e-3 when the global
# batch norm took its statistics in bf16); later steps drift apart by up to 1.6 % over 6 steps as bf16
# roundings flip and AdamW's first steps (about lr x the gradient's sign) amplify tiny gradient differences,
# so only the first step is held tight.
BF16_FIRST_RTOL, BF16_RTOL = 5e-4, 5e-2

pytestmark = pytest.mark.skipif(not TORCHRUN.is_file(), reason="torchrun is not installed next to python")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("det") / "train.npz"
    build_training_set([0], path, configurations=1, poses=6, progress=lambda s: None)
    return path


Run = subprocess.CompletedProcess[str]


def _args(data: Path, out: Path, *more: str) -> list[str]:
    return ["--data", str(data), "--out", str(out), *TINY, *more]


def _torchrun(args: list[str]) -> Run:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    command = [str(TORCHRUN), "--standalone", "--nproc-per-node", "2", "-m", MODULE]
    done = subprocess.run([*command, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _state(out: Path) -> dict:
    return torch.load(out / "state.pt", weights_only=True)


def _one_process(data: Path, out: Path, *more: str) -> dict:
    assert main(_args(data, out, *more)) == 0
    return _state(out)


@pytest.fixture(scope="module")
def two_ranks(data: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Run]:
    out = tmp_path_factory.mktemp("two") / "run"
    return out, _torchrun(_args(data, out, "--no-bf16"))


def test_two_ranks_train_as_one_process_on_the_same_global_batch(
    data: Path, two_ranks: tuple[Path, Run], tmp_path: Path
) -> None:
    one = _one_process(data, tmp_path / "one", "--no-bf16")
    two = _state(two_ranks[0])
    assert len(two["losses"]) == STEPS and two["step"] == STEPS
    torch.testing.assert_close(two["losses"], one["losses"], rtol=RTOL, atol=0)
    assert two["model"].keys() == one["model"].keys()
    for name, value in one["model"].items():
        torch.testing.assert_close(two["model"][name], value, rtol=RTOL, atol=ATOL)


def test_rank_zero_alone_logs_and_writes(two_ranks: tuple[Path, Run]) -> None:
    out, done = two_ranks
    assert done.stdout.count("[train detector] step 6/6") == 1 and done.stdout.count("wrote") == 1
    assert "2 ranks (gloo)" in done.stdout
    assert sorted(p.name for p in out.iterdir()) == ["detector.pt", "state.pt"]  # no stray temp files
    model, extra = load_detector(out / "detector.pt")
    assert extra["world_size"] == 2 and extra["steps"] == STEPS and extra["batch_size"] == 4
    assert model.config == DetectorConfig(64, 8, 8)
    # The exported weights are state.pt's (GlobalBatchNorm's state dict is BatchNorm's).
    state = _state(out)["model"]
    assert all(torch.equal(v, state[k]) for k, v in model.state_dict().items())


def test_a_resumed_two_rank_run_equals_an_uninterrupted_one(
    data: Path, two_ranks: tuple[Path, Run], tmp_path: Path
) -> None:
    out = tmp_path / "resumed"
    stopped = _torchrun(_args(data, out, "--no-bf16", "--stop-after", str(STOP)))
    assert f"stopped at step {STOP}/{STEPS}" in stopped.stdout and "wrote" not in stopped.stdout
    assert _state(out)["step"] == STOP and not (out / "detector.pt").exists()
    resumed = _torchrun(_args(data, out, "--no-bf16"))
    assert resumed.stdout.count(f"resuming {out / 'state.pt'} at step {STOP}/{STEPS}") == 1
    a, b = _state(two_ranks[0]), _state(out)
    assert a["step"] == b["step"] == STEPS and torch.equal(a["losses"], b["losses"])
    assert all(torch.equal(v, b["model"][k]) for k, v in a["model"].items())
    for i, moments in a["optimizer"]["state"].items():
        assert all(torch.equal(v, b["optimizer"]["state"][i][k]) for k, v in moments.items())
    assert a["numpy_rng"] == b["numpy_rng"] and torch.equal(a["torch_rng"], b["torch_rng"])


def test_two_bf16_ranks_agree_with_one_process(data: Path, tmp_path: Path) -> None:
    """The default bf16 autocast: the global batch norm takes its statistics in float32 as BatchNorm does."""
    two = _torchrun(_args(data, tmp_path / "two"))
    assert "bf16 True" in two.stdout
    one, got = _one_process(data, tmp_path / "one"), _state(tmp_path / "two")
    torch.testing.assert_close(got["losses"][0], one["losses"][0], rtol=BF16_FIRST_RTOL, atol=0)
    torch.testing.assert_close(got["losses"], one["losses"], rtol=BF16_RTOL, atol=0)


def test_a_global_batch_that_does_not_split_is_refused(data: Path) -> None:
    with pytest.raises(ValueError, match="does not split into 2 equal shards"):
        DetectorTrainer(TrainingSet.load(data), 2, 5, 1e-3, 0, "cpu", DetectorConfig(64, 8, 8), Ranks(1, 2))
