"""torch.distributed plumbing: process-group setup under torchrun and a resumable sampler.

``torchrun --nproc_per_node N -m flowdepth.train ...`` sets ``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init_distributed` reads them and
joins the group with NCCL on CUDA or gloo on CPU. Without those variables it returns a
single-process context, so the same trainer code runs either way.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch.utils.data import Dataset, DistributedSampler


@dataclass(frozen=True)
class DistributedContext:
    """Where this process sits: ``rank`` of ``world_size``, its ``device``."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device
    initialized_here: bool = False

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that writes checkpoints, logs and the progress bar."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _pick_device(preference: str, local_rank: int) -> torch.device:
    if preference == "cpu" or (preference == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise RuntimeError("device='cuda' was requested but CUDA is not available")
    index = local_rank % torch.cuda.device_count()
    torch.cuda.set_device(index)
    return torch.device("cuda", index)


def init_distributed(device: str = "auto") -> DistributedContext:
    """Join the torchrun process group (if any) and choose this process's device.

    Args:
        device: ``"auto"``, ``"cpu"`` or ``"cuda"``; under torchrun with CUDA, rank r uses
            GPU ``LOCAL_RANK``.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
    chosen = _pick_device(device, local_rank)
    if world_size <= 1:
        return DistributedContext(0, 1, 0, chosen)
    initialized_here = False
    if not dist.is_initialized():
        backend = "nccl" if chosen.type == "cuda" else "gloo"
        dist.init_process_group(
            backend=backend,
            rank=rank,
            world_size=world_size,
            timeout=datetime.timedelta(minutes=30),
            **({"device_id": chosen} if chosen.type == "cuda" else {}),
        )
        initialized_here = True
    return DistributedContext(rank, world_size, local_rank, chosen, initialized_here)


def shutdown_distributed(context: DistributedContext) -> None:
    """Leave the process group if :func:`init_distributed` created it."""
    if context.initialized_here and dist.is_initialized():
        dist.destroy_process_group()


def any_rank_true(flag: bool, context: DistributedContext) -> bool:
    """True when ``flag`` is true on at least one rank (a collective: every rank must call)."""
    if not context.distributed:
        return flag
    value = torch.tensor([1.0 if flag else 0.0], device=context.device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item() > 0)


def gather_objects(obj: object, context: DistributedContext) -> list[object]:
    """``[obj of rank 0, obj of rank 1, ...]`` on every rank (a collective)."""
    if not context.distributed:
        return [obj]
    gathered: list[object] = [None] * context.world_size
    dist.all_gather_object(gathered, obj)
    return gathered


def broadcast_object(obj: object, context: DistributedContext) -> object:
    """Rank 0's ``obj`` on every rank (a collective)."""
    if not context.distributed:
        return obj
    holder = [obj]
    dist.broadcast_object_list(holder, src=0)
    return holder[0]


def broadcast_buffers(module: torch.nn.Module, context: DistributedContext) -> None:
    """Copy rank 0's buffers (BatchNorm running stats) to every rank (a collective).

    DDP broadcasts buffers at the start of each forward, so after the last step every rank
    holds the statistics of its own last batch; this makes them identical again.
    """
    if not context.distributed:
        return
    for buffer in module.buffers():
        dist.broadcast(buffer, src=0)


def barrier(context: DistributedContext) -> None:
    if context.distributed:
        dist.barrier()


class ResumableSampler(DistributedSampler):
    """:class:`DistributedSampler` that can start part-way through an epoch.

    The order of an epoch is a seeded permutation (``seed + epoch``), split over the ranks
    as in :class:`DistributedSampler`; ``start_index`` skips this rank's first indices, so a
    resumed run sees exactly the samples an uninterrupted one would have seen next. With
    ``num_replicas=1`` it is a plain seeded shuffling sampler.
    """

    def __init__(
        self,
        dataset: Dataset,
        *,
        num_replicas: int,
        rank: int,
        seed: int,
        shuffle: bool = True,
    ) -> None:
        super().__init__(
            dataset,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=True,
        )
        self.start_index = 0

    def set_position(self, epoch: int, start_index: int = 0) -> None:
        """Select the epoch's permutation and skip this rank's first ``start_index`` samples."""
        if not 0 <= start_index <= self.num_samples:
            raise ValueError(f"start_index must be in 0..{self.num_samples}, got {start_index}")
        self.set_epoch(epoch)
        self.start_index = start_index

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        return iter(indices[self.start_index :])

    def __len__(self) -> int:
        return self.num_samples - self.start_index
