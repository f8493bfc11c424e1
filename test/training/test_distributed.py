"""csr_ros.training.distributed on 2 real gloo ranks (processes): the global batch norm is BatchNorm on the
concatenated batch (outputs, gradients, running statistics), rows gather in rank order, shards are even."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from csr_ros.training.distributed import GlobalBatchNorm, Ranks, gather_rows, globalise_batch_norm, shard

WORLD = 2


def _rank_main(rank: int, init_file: str, out_dir: str, shape: tuple[int, ...]) -> None:
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD)
    try:
        ranks = Ranks(rank, WORLD)
        torch.manual_seed(0)
        x = torch.randn(*shape) * 3 + 1  # the whole batch, drawn alike on every rank
        w = torch.randn(*shape)
        part = x[shard(shape[0], ranks)].clone().requires_grad_(True)
        model = globalise_batch_norm(nn.Sequential(nn.BatchNorm1d(shape[1]) if len(shape) == 2
                                                   else nn.BatchNorm2d(shape[1])), ranks)  # fmt: skip
        assert isinstance(model[0], GlobalBatchNorm)
        with torch.no_grad():
            model[0].weight.uniform_(0.5, 1.5)  # the same on both ranks: the seed is shared
            model[0].bias.uniform_(-0.5, 0.5)
        y = model(part)
        (y * w[shard(shape[0], ranks)]).sum().backward()
        torch.save(
            {"y": gather_rows(y, ranks), "grad_x": gather_rows(part.grad, ranks),
             "grad_weight": model[0].weight.grad, "grad_bias": model[0].bias.grad,
             "running_mean": model[0].running_mean, "running_var": model[0].running_var,
             "ranks": gather_rows(torch.full((2, 1), float(rank)), ranks)},
            f"{out_dir}/rank{rank}.pt",
        )  # fmt: skip
        dist.barrier()  # neither rank tears gloo down while the other still talks: that aborts the process
    finally:
        dist.destroy_process_group()
    # The results are saved: leave without the interpreter's teardown, where a gloo or autograd thread still
    # joinable at exit aborted a rank once (SIGABRT, "terminate called without an active exception") after
    # both had passed the barrier. An error above still propagates, and spawn reports it.
    os._exit(0)


@pytest.mark.parametrize("shape", [(8, 3), (6, 4, 5, 5)])
def test_global_batch_norm_on_two_ranks_is_batch_norm_on_the_whole_batch(
    tmp_path: Path, shape: tuple[int, ...]
) -> None:
    mp.start_processes(_rank_main, (str(tmp_path / "init"), str(tmp_path), shape), nprocs=WORLD,
                       start_method="spawn")  # fmt: skip
    got = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(WORLD)]

    torch.manual_seed(0)
    x = (torch.randn(*shape) * 3 + 1).requires_grad_(True)
    w = torch.randn(*shape)
    bn = nn.BatchNorm1d(shape[1]) if len(shape) == 2 else nn.BatchNorm2d(shape[1])
    with torch.no_grad():
        bn.weight.uniform_(0.5, 1.5)
        bn.bias.uniform_(-0.5, 0.5)
    y = bn(x)
    (y * w).sum().backward()
    for g in got:
        torch.testing.assert_close(g["y"], y.detach(), atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(g["grad_x"], x.grad, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(g["running_mean"], bn.running_mean, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(g["running_var"], bn.running_var, atol=1e-6, rtol=1e-5)
        assert g["ranks"].flatten().tolist() == [0.0, 0.0, 1.0, 1.0]
    # Each rank holds its shard's share of the parameter gradients; DDP sums (and averages) them.
    torch.testing.assert_close(sum(g["grad_weight"] for g in got), bn.weight.grad, atol=1e-4, rtol=1e-5)
    torch.testing.assert_close(sum(g["grad_bias"] for g in got), bn.bias.grad, atol=1e-4, rtol=1e-5)


def test_one_process_changes_nothing() -> None:
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))
    assert globalise_batch_norm(model, Ranks()) is model and type(model[1]) is nn.BatchNorm2d
    x = torch.randn(3, 2)
    assert gather_rows(x, Ranks()).equal(x)
    assert shard(6, Ranks()) == slice(0, 6)


def test_shards_are_equal_and_contiguous() -> None:
    assert [shard(6, Ranks(r, 3)) for r in range(3)] == [slice(0, 2), slice(2, 4), slice(4, 6)]
    with pytest.raises(ValueError, match="equal shards"):
        shard(7, Ranks(0, 2))


def test_the_swapped_norm_keeps_the_checkpoint_keys_and_values() -> None:
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4), nn.Sequential(nn.BatchNorm1d(5)))
    model[1].running_mean.fill_(0.3)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    globalise_batch_norm(model, Ranks(0, 2))
    assert isinstance(model[1], GlobalBatchNorm) and isinstance(model[2][0], GlobalBatchNorm)
    after = model.state_dict()
    assert after.keys() == before.keys() and all(after[k].equal(v) for k, v in before.items())
