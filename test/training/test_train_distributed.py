"""MoCo training on 2 real gloo ranks (spawned processes): the same losses and weights as 1 rank on the same
global batch (up to float summation order), equal queues and weights on both ranks, rank 0 alone logs and
saves, and a 2-rank run stopped and resumed from its state equals an uninterrupted one exactly."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
import yaml

from csr_ros.model.checkpoint import load_checkpoint
from csr_ros.training.distributed import Ranks
from csr_ros.training.moco import MocoTrainer, PairBatch, TrainConfig, check_global_batch
from test.training.test_moco import config, toy_sampler

WORLD = 2
STEPS, STOP = 6, 3
HARD = 10  # hard negatives on the first rows of each global batch: all of rank 0's shard, 2 of rank 1's
# Measured (tiny encoder, batch 16, 6 steps): 1 vs 2 ranks differ by <= 3.7e-5 relative in the losses and
# <= 1.4e-5 absolute in the weights (the global batch norm's and the gradient average's sums run in another
# order); the bounds leave about 10x room. Longer runs are not compared: this toy amplifies any float
# difference (a 1e-7 perturbation of one process's own weights moves its losses by ~10 % within 5 steps at
# lr 0.01, ~4e-4 within 7 at lr 3e-4), so a tight bound over many steps would measure the toy's chaos.
RTOL, ATOL = 5e-4, 1e-4


def hard_sampler(rng: np.random.Generator, batch: int) -> PairBatch:
    """toy_sampler with a hard negative (the key image rolled the other way) for the first HARD rows."""
    b = toy_sampler(rng, batch)
    b.negative_images = np.roll(b.query_images[:HARD], -3, axis=2)
    b.negative_boxes_i, b.negative_boxes_j = b.key_boxes_i[:HARD], b.key_boxes_j[:HARD]
    return b


def run_config() -> TrainConfig:
    return config(steps=STEPS, batch_size=16, queue_size=64, warmup_steps=3, checkpoint_every=STOP,
                  log_every=2, in_batch_negatives=True, lr=3e-4)  # fmt: skip


def _result(trainer: MocoTrainer, lines: list[str]) -> dict:
    return {"losses": torch.tensor(trainer.losses, dtype=torch.float64), "queues": trainer.queues.clone(),
            "query": {k: v.detach().clone() for k, v in trainer.query.state_dict().items()},
            "log_lines": torch.tensor(len(lines))}  # fmt: skip


def train_on_rank(
    rank: int,
    init_file: str,
    out_dir: str,
    run_config: Callable[[], TrainConfig],
    sampler: Callable,
    result: Callable[[MocoTrainer, list[str]], dict],
) -> None:
    """On one of WORLD spawned gloo ranks: an uninterrupted run, then one stopped at STOP and resumed from its
    state; `result` of each saved to out_dir/rank<r>.pt."""
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        ranks = Ranks(rank, WORLD, rank, "gloo")
        lines: list[str] = []
        straight = MocoTrainer(run_config(), sampler, log=lines.append, ranks=ranks)
        straight.train()
        out = {"straight": result(straight, lines)}
        state = Path(out_dir) / "state.pt"
        MocoTrainer(run_config(), sampler, log=lines.append, ranks=ranks).train(state, stop_after=STOP)
        resumed = MocoTrainer.resume(state, sampler, log=lines.append, ranks=ranks)
        out["resumed_at"] = torch.tensor(resumed.step)
        resumed.train(state)
        out["resumed"] = result(resumed, lines)
        torch.save(out, f"{out_dir}/rank{rank}.pt")
        dist.barrier()  # neither rank tears gloo down while the other still talks: that aborts the process
    finally:
        dist.destroy_process_group()
    os._exit(0)  # saved: skip the interpreter's teardown, where gloo can abort a rank (see finish_ranks)


def _rank_main(rank: int, init_file: str, out_dir: str) -> None:
    train_on_rank(rank, init_file, out_dir, run_config, hard_sampler, _result)


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    root = tmp_path_factory.mktemp("ranks")
    mp.start_processes(_rank_main, (str(root / "init"), str(root)), nprocs=WORLD, start_method="spawn")
    return [torch.load(root / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]


def test_two_ranks_train_as_one_on_the_same_global_batch(two_ranks: list[dict]) -> None:
    one = MocoTrainer(run_config(), hard_sampler, log=lambda s: None)
    one.train()
    got = two_ranks[0]["straight"]
    assert len(got["losses"]) == STEPS
    expected = torch.tensor(one.losses, dtype=torch.float64)
    torch.testing.assert_close(got["losses"], expected, rtol=RTOL, atol=0)
    for name, value in one.query.state_dict().items():
        torch.testing.assert_close(got["query"][name], value, rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(got["queues"], one.queues, rtol=RTOL, atol=ATOL)


def test_ranks_stay_equal_and_rank_zero_alone_logs(two_ranks: list[dict]) -> None:
    r0, r1 = (r["straight"] for r in two_ranks)
    assert torch.equal(r0["losses"], r1["losses"]) and torch.equal(r0["queues"], r1["queues"])
    assert all(torch.equal(r0["query"][k], r1["query"][k]) for k in r0["query"])
    assert int(two_ranks[0]["resumed"]["log_lines"]) > 0 and int(two_ranks[1]["resumed"]["log_lines"]) == 0


def test_a_resumed_two_rank_run_equals_an_uninterrupted_one(two_ranks: list[dict]) -> None:
    for r in two_ranks:
        assert int(r["resumed_at"]) == STOP
        straight, resumed = r["straight"], r["resumed"]
        assert torch.equal(resumed["losses"], straight["losses"])
        assert torch.equal(resumed["queues"], straight["queues"])
        assert all(torch.equal(resumed["query"][k], v) for k, v in straight["query"].items())


def test_a_global_batch_that_does_not_split_is_refused() -> None:
    check_global_batch(16, Ranks(0, 2))
    with pytest.raises(ValueError, match="does not split over 2 ranks"):
        check_global_batch(18, Ranks(0, 2))
    with pytest.raises(ValueError, match="does not split"):
        MocoTrainer(config(batch_size=6), toy_sampler, log=lambda s: None, ranks=Ranks(1, 2))


REPO = Path(__file__).resolve().parents[2]
TORCHRUN = Path(sys.executable).parent / "torchrun"


def _torchrun(args: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    command = [str(TORCHRUN), "--standalone", "--nproc-per-node", "2", "-m", "csr_ros.training.train_encoder"]
    return subprocess.run([*command, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.skipif(not TORCHRUN.is_file(), reason="torchrun is not installed next to this python")
def test_torchrun_trains_on_two_ranks_and_rank_zero_alone_writes(
    tmp_path: Path, files: tuple[Path, Path]
) -> None:
    cfg = tmp_path / "tiny.yaml"
    options = dict(encoder="tiny", steps=2, batch_size=8, queue_size=32, warmup_steps=1, bf16=False,
                   device="cpu", log_every=1, checkpoint_every=1)  # fmt: skip
    cfg.write_text(yaml.safe_dump(options))
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    args = ["--config", str(cfg), "--data", str(files[0]), "--threads", "1"]
    done = _torchrun([*args, "--out", str(out)], env)
    assert done.returncode == 0, done.stderr[-3000:]
    # One log: rank 1 prints nothing.
    assert done.stdout.count("[train scene] step 2/2") == 1 and done.stdout.count("wrote") == 1
    assert "2 ranks (gloo)" in done.stdout
    state = torch.load(out / "state.pt", weights_only=True)
    assert state["step"] == 2 and len(state["losses"]) == 2
    _, _, extra = load_checkpoint(out / "encoder.pt")
    assert extra["world_size"] == 2 and extra["steps"] == 2
    assert sorted(p.name for p in out.iterdir()) == ["encoder.pt", "state.pt"]  # no stray temp files
    # A global batch that does not split is refused before training.
    cfg.write_text(yaml.safe_dump({**options, "batch_size": 6}))
    bad = _torchrun([*args, "--out", str(tmp_path / "bad")], env)
    assert bad.returncode != 0 and "does not split over 2 ranks" in bad.stderr
