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
import multiprocessing.connection
import os
import signal
import socket
import sys
import threading
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import Tensor
from tqdm import tqdm

from ocp.runtime.executor import WorkFailed, die_with_parent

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


def _stop(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


#: seconds a training process has to stop on SIGTERM before it is killed
_STOP_GRACE = 5.0


def _child(rank: int, world: int, port: int, parent: int, errors: Any, fn: Callable[..., Any], args: tuple,
           kwargs: dict) -> None:
    die_with_parent(parent)  # Ctrl-C is the parent's; no child outlives it, whatever signal ends it
    signal.signal(signal.SIGTERM, _stop)  # the parent stops it: exit cleanly (its semaphores released)
    # tqdm's default lock is a multiprocessing semaphore, which a killed process would leave to the resource
    # tracker's warnings; one process's bar needs a thread lock only
    tqdm.set_lock(threading.RLock())
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    try:
        dist.init_process_group("gloo", init_method="env://", rank=rank, world_size=world)
        try:
            fn(Group(rank, world), *args, **kwargs)
        finally:
            dist.destroy_process_group()
    except Exception as exc:  # noqa: BLE001 - reported by the parent in one line, not as a traceback here
        errors.send((rank, type(exc).__module__, type(exc).__name__, str(exc)))
        sys.exit(1)


def spawn(fn: Callable[..., Any], nproc: int, *args: Any, **kwargs: Any) -> None:
    """Run ``fn(group, *args, **kwargs)`` in ``nproc`` new processes on this machine (spawned, gloo).

    The processes die with this one, whatever ends it (:func:`ocp.runtime.executor.die_with_parent`); when
    this one is interrupted (Ctrl-C, SIGTERM) or one of them ends without finishing, the others are
    killed. A ValueError raised in a process (a diverged loss, a config that does not match) is raised
    here again, the same type with the same message; any other failure (a process killed by a signal,
    another exception) as :class:`ocp.runtime.executor.WorkFailed` in one line naming the process.
    """
    ctx = mp.get_context("spawn")
    # one pipe per process for its error (a pipe, unlike a queue, holds no semaphore that a killed process
    # could leave behind)
    pipes = [ctx.Pipe(duplex=False) for _ in range(nproc)]
    port = _free_port()
    procs = [ctx.Process(target=_child, args=(rank, nproc, port, os.getpid(), pipes[rank][1], fn, args, kwargs),
                         name=f"afe-train-{rank}") for rank in range(nproc)]
    ours: set[int] = set()  # the ranks this process killed (not the cause of a failure)
    # the ranks that ended, by their sentinels: a process's exit status can be gone (reaped elsewhere) while
    # its sentinel still says it ended, and waiting on the status alone would then never end
    ended: set[int] = set()
    try:
        for p in procs:
            p.start()
        while len(ended) < nproc and all(p.exitcode in (None, 0) for p in procs):
            live = {p.sentinel: rank for rank, p in enumerate(procs) if rank not in ended}
            ended.update(live[s] for s in multiprocessing.connection.wait(list(live)))
            for p in procs:
                p.join(0)
    finally:
        for rank, p in enumerate(procs):
            if p.pid is not None and p.exitcode is None and rank not in ended:
                ours.add(rank)
                p.terminate()
        for rank in ours:
            procs[rank].join(_STOP_GRACE)
            if procs[rank].exitcode is None:
                procs[rank].kill()
        for p in procs:
            if p.pid is not None:
                p.join()
    reported = [recv.recv() for recv, _ in pipes if recv.poll()]
    for recv, send in pipes:
        recv.close()
        send.close()
    _raise_failure(procs, ours, reported)


def _raise_failure(procs: list[Any], ours: set[int], reported: list[tuple[int, str, str, str]]) -> None:
    """Raise what ended the group early, if anything: a process killed by a signal (not by us), else a
    ValueError of a process (``reported``: rank, module, class, message), else another exception or exit
    code (:class:`WorkFailed`)."""
    n = len(procs)
    for rank, p in enumerate(procs):
        if rank not in ours and p.exitcode is not None and p.exitcode < 0:
            try:
                name = signal.Signals(-p.exitcode).name
            except ValueError:
                name = f"signal {-p.exitcode}"
            raise WorkFailed(f"training process {rank} of {n} was killed ({name}); the others were stopped; the "
                             "last checkpoint (last.safetensors) is kept: afe train --resume continues from it")
    for rank, module, name, msg in sorted(reported, key=lambda r: r[0]):
        cls = getattr(importlib.import_module(module), name, None)
        if isinstance(cls, type) and issubclass(cls, ValueError):
            raise cls(msg)
    if reported:
        rank, _, name, msg = reported[0]
        first = msg.splitlines()[0] if msg else ""
        raise WorkFailed(f"training process {rank} of {n} failed: {name}: {first}")
    failed = [(rank, p.exitcode) for rank, p in enumerate(procs) if rank not in ours and p.exitcode]
    if failed:
        raise WorkFailed(f"training process {failed[0][0]} of {n} exited with code {failed[0][1]}")
