"""This process's place in a ``torchrun`` job, and the few collective steps training needs.

``torchrun --nproc_per_node N`` starts N copies of the same command and tells each its rank in
environment variables (RANK, WORLD_SIZE, LOCAL_RANK). ``distributed_job`` joins that job (NCCL
on CUDA, gloo on CPU) or, without those variables, stands for a job of one process, so the
training loop is written once. Every helper here is a no-op in a one-process job.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from vismem.core.errors import VismemError


@dataclass(frozen=True)
class Distributed:
    """This process's place in the job: rank, world size and device (one process: 0 of 1)."""

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")
    initialised: bool = False

    @property
    def master(self) -> bool:
        """Rank 0: the one process that logs and writes files."""
        return self.rank == 0


def setup_distributed(device: str = "auto") -> Distributed:
    """Join the torchrun job if there is one (its RANK/WORLD_SIZE/LOCAL_RANK variables)."""
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if use_cuda and not torch.cuda.is_available():
        raise VismemError("--device cuda: no CUDA device is available")
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return Distributed(device=torch.device("cuda" if use_cuda else "cpu"))
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    where = torch.device("cuda", local_rank) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(where)
    dist.init_process_group(backend="nccl" if use_cuda else "gloo", device_id=where if use_cuda else None)
    return Distributed(dist.get_rank(), local_rank, dist.get_world_size(), where, True)


@contextmanager
def distributed_job(device: str = "auto") -> Iterator[Distributed]:
    """``setup_distributed``, and the process group destroyed again however the body ends."""
    job = setup_distributed(device)
    try:
        yield job
    finally:
        if job.initialised:
            dist.destroy_process_group()


def all_reduce(tensor: torch.Tensor, job: Distributed) -> torch.Tensor:
    """Sum ``tensor`` over all ranks, in place."""
    if job.initialised:
        dist.all_reduce(tensor)
    return tensor


def union(names: set[str], job: Distributed) -> set[str]:
    """The union of every rank's ``names`` (each rank sees the decode failures of its own share)."""
    if not job.initialised:
        return names
    gathered: list[Any] = [None] * job.world_size
    dist.all_gather_object(gathered, sorted(names))
    return {name for part in gathered for name in part}


def broadcast_buffers(model: nn.Module, job: Distributed) -> None:
    """Give every rank rank 0's buffers (batch-norm statistics), so all ranks hold one model."""
    if job.initialised:
        for buffer in model.buffers():
            dist.broadcast(buffer, 0)


def barrier(job: Distributed) -> None:
    """Wait until every rank gets here (e.g. until rank 0 has written the checkpoint)."""
    if job.initialised:
        dist.barrier()


def backend(job: Distributed) -> str | None:
    """The process group's backend ('nccl', 'gloo'), None in a one-process job."""
    return dist.get_backend() if job.initialised else None
