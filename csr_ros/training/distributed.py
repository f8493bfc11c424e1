"""Training on several processes with torch.distributed: what a run needs to know about its ranks, and the
collectives that keep a MoCo step the same as one process's on the same global batch.

Started with `torchrun --nproc-per-node N ...`, a process reads its rank from the environment torchrun sets
(RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR, MASTER_PORT); without it the run is one process and every helper
here is the identity. The backend is gloo on CPU and nccl on CUDA.

- `gather_rows`: every rank's rows, in rank order, on every rank (MoCo's keys before they are enqueued, and
  the in-batch negatives), without gradient.
- `GlobalBatchNorm`: batch normalisation over the global batch. torch's SyncBatchNorm runs on GPUs only, and
  per-rank statistics would make N ranks train another model than one process on the same batch; this one
  all-reduces the sums (differentiably), so its output, gradients and running statistics are those of
  BatchNorm on the concatenated batch. `globalise_batch_norm` swaps it into a model when world_size > 1.
- `shard`: this rank's part of a global batch (contiguous, equal sizes).
- `split_rows` and `gather_varying_rows`: the same for parts whose sizes differ (frame-grouped batches: a
  rank's frames carry a varying number of pairs).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

__all__ = [
    "GlobalBatchNorm",
    "Ranks",
    "gather_rows",
    "gather_varying_rows",
    "globalise_batch_norm",
    "init_ranks",
    "shard",
    "split_rows",
]


@dataclass(frozen=True)
class Ranks:
    """Where this process stands: rank r of world_size (1: not distributed)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str = ""

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that logs, saves and exports."""
        return self.rank == 0


def init_ranks(device: torch.device) -> Ranks:
    """Join the process group torchrun describes in the environment (gloo on CPU, nccl on CUDA); one
    process (Ranks()) when there is none. ValueError for an inconsistent environment."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Ranks()
    rank, local = int(os.environ.get("RANK", "-1")), int(os.environ.get("LOCAL_RANK", "0"))
    if not 0 <= rank < world:
        raise ValueError(f"RANK {rank} is not in [0, WORLD_SIZE {world}): start the run with torchrun")
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend)
    return Ranks(rank, world, local, backend)


def shard(global_batch: int, ranks: Ranks) -> slice:
    """This rank's rows of a global batch: contiguous, in rank order, all of one size."""
    if global_batch % ranks.world_size:
        raise ValueError(
            f"the global batch {global_batch} does not split into {ranks.world_size} equal shards"
        )
    size = global_batch // ranks.world_size
    return slice(ranks.rank * size, (ranks.rank + 1) * size)


@torch.no_grad()
def gather_rows(x: torch.Tensor, ranks: Ranks) -> torch.Tensor:
    """Every rank's `x` (equal shapes) concatenated along dim 0 in rank order, on every rank; no gradient."""
    if not ranks.distributed:
        return x.detach()
    parts = [torch.empty_like(x) for _ in range(ranks.world_size)]
    dist.all_gather(parts, x.detach().contiguous())
    return torch.cat(parts, dim=0)


def split_rows(n: int, ranks: Ranks) -> slice:
    """This rank's rows of `n`: contiguous, in rank order, sizes differing by at most one (the first n % world
    ranks hold one more); a rank may get none when n < world_size."""
    base, extra = divmod(n, ranks.world_size)
    start = ranks.rank * base + min(ranks.rank, extra)
    return slice(start, start + base + (ranks.rank < extra))


@torch.no_grad()
def gather_varying_rows(x: torch.Tensor, ranks: Ranks) -> torch.Tensor:
    """Every rank's `x` (the same shape but for dim 0, which may differ, 0 included) concatenated along dim 0
    in rank order, on every rank; no gradient."""
    if not ranks.distributed:
        return x.detach()
    sizes = gather_rows(torch.tensor([x.shape[0]], device=x.device), ranks).tolist()
    longest = max(sizes)
    if longest == 0:
        return x.detach()
    padded = x.detach().new_zeros((longest, *x.shape[1:]))
    padded[: x.shape[0]] = x.detach()
    parts = gather_rows(padded, ranks)
    return torch.cat([parts[r * longest : r * longest + size] for r, size in enumerate(sizes)])


def _all_reduce_sum(x: torch.Tensor) -> torch.Tensor:
    from torch.distributed.nn.functional import all_reduce  # differentiable: the backward all-reduces too

    return all_reduce(x, op=dist.ReduceOp.SUM)


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm over the batch of every rank (module docstring); in eval mode, or alone, plain BatchNorm.
    Inputs (N, C), (N, C, L) or (N, C, H, W); its state dict (and so a checkpoint) is a BatchNorm's."""

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() not in (2, 3, 4):
            raise ValueError(f"expected a 2-D, 3-D or 4-D input, got {x.dim()}-D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (
            self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1
        ):
            return super().forward(x)
        dims = [0, *range(2, x.dim())]
        # Statistics in float32 for a bf16/fp16 input (autocast), as BatchNorm accumulates: sums of squares
        # and the count in bf16 would be off by percents.
        xf = x.float() if x.dtype in (torch.bfloat16, torch.float16) else x
        count = torch.tensor([x.numel() / x.shape[1]], dtype=xf.dtype, device=x.device)  # nccl: on the GPU
        stats = _all_reduce_sum(torch.cat([xf.sum(dims), (xf * xf).sum(dims), count]))
        c = x.shape[1]
        n = stats[2 * c]
        mean = stats[:c] / n
        var = stats[c : 2 * c] / n - mean * mean  # biased, as BatchNorm normalises
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked += 1
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(var.detach() * (n / (n - 1)), alpha=m)
        shape = [1, c] + [1] * (x.dim() - 2)
        y = (xf - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(x.dtype)  # BatchNorm's output dtype: its input's


def globalise_batch_norm(model: nn.Module, ranks: Ranks) -> nn.Module:
    """`model` with every BatchNorm1d/2d replaced by a GlobalBatchNorm with its parameters and statistics
    (in place; nothing changes for one process)."""
    if not ranks.distributed:
        return model
    for name, child in list(model.named_children()):
        if isinstance(child, nn.BatchNorm1d | nn.BatchNorm2d) and not isinstance(child, GlobalBatchNorm):
            bn = GlobalBatchNorm(child.num_features, child.eps, child.momentum, child.affine,
                                 child.track_running_stats)  # fmt: skip
            bn.load_state_dict(child.state_dict())
            setattr(model, name, bn)
        else:
            globalise_batch_norm(child, ranks)
    return model


def finish_ranks(ranks: Ranks, run: Callable[[], int]) -> int:
    """run()'s exit code; then, distributed, a barrier and the process group destroyed (also when run raises).
    No rank may tear its connections down while another still uses them: gloo aborts the process then.

    A distributed rank whose run returned leaves right there with os._exit(code), its output flushed: gloo's
    worker threads can still abort the interpreter's own teardown (SIGABRT, 'terminate called without an
    active exception', seen in CI after a run had saved everything), which torchrun reports as a failed run.
    Everything a run writes is closed by then; a run that raises still propagates its exception."""
    try:
        code = run()
        if ranks.distributed:
            dist.barrier()
    finally:
        if ranks.distributed and dist.is_initialized():
            dist.destroy_process_group()
    if ranks.distributed:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
