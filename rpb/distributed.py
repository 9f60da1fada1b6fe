"""Data-parallel training: a process group of N processes, each with a slice of every mini-batch.

Each process holds the whole model and the same optimizer state, draws the
same shuffled order (same seeded generator) and simulates its slice of each
mini-batch (:meth:`Group.shard`); the gradients of the slices, each already
divided by the mini-batch's size, are summed over the processes
(:meth:`Group.all_sum`, one ``all_reduce`` of one flat buffer per Adam step),
so every process takes the same Adam step as one process would on the whole
mini-batch, to float32 rounding (the sum over samples is split in two).

Two ways to start one, both with the gloo backend (CPU):

- ``afe train --nproc N``: :func:`spawn` starts N processes on this machine;
- ``torchrun --nnodes M --nproc-per-node K ... -m afe.cli train ...`` on
  every machine: :func:`from_env` joins the group torchrun describes in the
  environment (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``).
"""

from __future__ import annotations

import importlib
import os
import socket
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import Tensor

__all__ = ["Group", "SINGLE", "from_env", "spawn"]


@dataclass(frozen=True)
class Group:
    """This process's place in the training group (rank 0 of 1: no group at all)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """The process that writes checkpoints and shows progress."""
        return self.rank == 0

    def shard(self, idx: Tensor) -> Tensor:
        """This process's contiguous slice of the sample indices ``idx`` (sizes differ by at most 1)."""
        return idx if self.world == 1 else torch.tensor_split(idx, self.world)[self.rank]

    def all_sum(self, tensors: Iterable[Tensor]) -> None:
        """Sum ``tensors`` over the processes, in place (one ``all_reduce`` of one flat buffer)."""
        if self.world == 1:
            return
        tensors = list(tensors)
        flat = torch.cat([t.reshape(-1) for t in tensors])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        k = 0
        for t in tensors:
            t.copy_(flat[k:k + t.numel()].view_as(t))
            k += t.numel()

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()


SINGLE = Group()


def from_env() -> Group:
    """The group described by torchrun's environment (``WORLD_SIZE`` > 1), joined; else :data:`SINGLE`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return SINGLE
    if not dist.is_initialized():
        dist.init_process_group("gloo", init_method="env://")
    return Group(dist.get_rank(), dist.get_world_size())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _child(rank: int, world: int, port: int, errors: Any, fn: Callable[..., Any], args: tuple,
           kwargs: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    dist.init_process_group("gloo", init_method="env://", rank=rank, world_size=world)
    try:
        fn(Group(rank, world), *args, **kwargs)
    except ValueError as exc:  # ConfigError, DivergedError: the parent raises it again with its message
        errors.put((rank, type(exc).__module__, type(exc).__name__, str(exc)))
        raise
    finally:
        dist.destroy_process_group()


def spawn(fn: Callable[..., Any], nproc: int, *args: Any, **kwargs: Any) -> None:
    """Run ``fn(group, *args, **kwargs)`` in ``nproc`` new processes on this machine (spawned, gloo).

    A ValueError raised in a process (a diverged loss, a config that does not match) is raised here
    again, the same type with the same message; anything else as the ``ProcessRaisedException`` of
    :func:`torch.multiprocessing.spawn`.
    """
    ctx = mp.get_context("spawn")
    errors = ctx.SimpleQueue()
    try:
        mp.spawn(_child, args=(nproc, _free_port(), errors, fn, args, kwargs), nprocs=nproc, join=True)
    except mp.ProcessRaisedException:
        if errors.empty():
            raise
        _, module, name, msg = errors.get()
        cls = getattr(importlib.import_module(module), name, ValueError)
        raise cls(msg) from None
