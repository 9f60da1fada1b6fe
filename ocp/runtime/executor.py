"""One function over many tasks: in this process, in local worker processes or on a Dask cluster.

What every caller (:mod:`ocp.optimal.bounds`, :mod:`compare.run.suite`) gets from :func:`run_tasks`:

- ``(index, result)`` pairs in completion order, so that the caller stores each result as it comes
  and a stopped run keeps what was finished;
- a task that gave no result through no fault of its own (its worker process died, Dask's
  ``KilledWorker``, no Dask worker for ``worker_timeout`` s) as :class:`Lost`, never as an
  exception that throws the other tasks' results away;
- Ctrl-C (``KeyboardInterrupt``, or :class:`Terminated` for SIGTERM under :func:`sigterm_as_interrupt`)
  stops the workers and propagates. Local workers ignore SIGINT (the parent stops them) and exit
  when the parent dies, even by SIGKILL (:func:`die_with_parent`: ``PR_SET_PDEATHSIG`` on Linux,
  and a watchdog on the parent's pid);
- an unreachable scheduler raises :class:`ExecutorError` naming the address within
  ``connect_timeout`` s.

:func:`interrupt_guard` is for C extensions that swallow Ctrl-C (Ipopt returns
``NonIpopt_Exception_Thrown`` and the solve would pass for a failed one): the interrupt is raised
again after the call.
"""

from __future__ import annotations

import concurrent.futures as cf
import ctypes
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

__all__ = ["CONNECT_TIMEOUT", "WORKER_TIMEOUT", "ExecutorError", "WorkFailed", "Terminated", "Lost",
           "interrupt_guard", "sigterm_as_interrupt", "die_with_parent", "run_tasks"]

#: seconds to reach a Dask scheduler before giving up
CONNECT_TIMEOUT = 5.0
#: seconds a Dask run waits with no worker connected before the rest is reported as not run
WORKER_TIMEOUT = 120.0
#: seconds between checks of a Dask cluster's workers while nothing finishes
_POLL = 1.0
_PR_SET_PDEATHSIG = 1


class ExecutorError(RuntimeError):
    """The workers cannot be reached (e.g. no Dask scheduler at the address)."""


class WorkFailed(RuntimeError):
    """The work failed through no fault of the input (a worker process died): ``afe`` exits 1."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C by :func:`sigterm_as_interrupt` (``afe`` exits 143)."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise Terminated


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """In the block, SIGTERM raises :class:`Terminated` (a ``KeyboardInterrupt``), so that a terminated
    command stops as an interrupted one does, keeping what was finished. Main thread only (elsewhere
    it does nothing)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclass(frozen=True)
class Lost:
    """A task that gave no result, and why (e.g. ``KilledWorker: ...``, ``not run: ...``)."""

    reason: str


@contextmanager
def interrupt_guard() -> Iterator[None]:
    """Raise the interrupt after the block when SIGINT (or SIGTERM under :func:`sigterm_as_interrupt`)
    arrived during it, even if the block swallowed the exception.

    Active in the main thread for the signals whose handler raises (Python's default SIGINT handler,
    :func:`sigterm_as_interrupt`'s); elsewhere, e.g. in a worker that ignores them, it does nothing.
    The handler still raises at once, so a C extension that polls for signals (CasADi's Ipopt) stops
    early.
    """
    raising = (signal.default_int_handler, _raise_terminated)
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    previous = {s: h for s, h in previous.items() if h in raising}
    hit: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        hit.append(signum)
        previous[signum](signum, frame)

    for s in previous:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    if hit:
        previous[hit[0]](hit[0], None)


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def die_with_parent(parent: int) -> None:
    """In a child process: leave Ctrl-C to the parent ``parent`` (which stops its children), and exit when
    the parent dies, however it dies: the kernel's ``PR_SET_PDEATHSIG`` (SIGKILL) on Linux, and a watchdog
    thread on the parent's pid everywhere (it runs whenever the child's Python code gives up the GIL)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:  # the kernel kills this process when the thread that started it ends
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the prctl
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="parent-watchdog").start()


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr)


def run_tasks(fn: Callable[..., Any], tasks: Sequence[tuple], *, workers: int = 1, scheduler: Any = None,
              connect_timeout: float = CONNECT_TIMEOUT, worker_timeout: float = WORKER_TIMEOUT,
              note: Callable[[str], None] = _stderr) -> Iterator[tuple[int, Any]]:
    """``(i, fn(*tasks[i]))`` for every task, in completion order; :class:`Lost` where a task gave none.

    Parameters
    ----------
    fn : a module-level function (it is pickled by name for worker processes and Dask)
    tasks : the argument tuples
    workers : local worker processes (``spawn``); 1 runs the tasks in this process, in order
    scheduler : Dask scheduler address (``"tcp://host:8786"``) or a ``distributed.Client``;
        overrides ``workers``
    connect_timeout : s to reach the scheduler before :class:`ExecutorError`
    worker_timeout : s a Dask run waits while no worker is connected; then every unfinished task
        comes back as ``Lost("not run: ...")``
    note : where progress messages go (stderr; a tqdm bar's ``write``)

    An exception that ``fn`` raises propagates (callers record their own failures). Use the
    generator in a ``with contextlib.closing(...)`` block: closing it stops the workers. A
    ``worker_timeout`` that is not a finite number > 0 raises ValueError before anything runs.
    """
    if not (isinstance(worker_timeout, (int, float)) and math.isfinite(worker_timeout) and worker_timeout > 0):
        raise ValueError(f"worker_timeout = {worker_timeout!r} is invalid: must be a finite number of seconds > 0")
    if not tasks:
        return
    if scheduler is not None:
        yield from _dask(fn, tasks, scheduler, connect_timeout, worker_timeout, note)
    elif workers <= 1:
        for i, args in enumerate(tasks):
            yield i, fn(*args)
    else:
        yield from _processes(fn, tasks, workers)


def _processes(fn: Callable[..., Any], tasks: Sequence[tuple], workers: int) -> Iterator[tuple[int, Any]]:
    # spawn, not fork: a fresh interpreter per worker, safe next to torch, OpenMP and tqdm's threads
    pool = cf.ProcessPoolExecutor(min(workers, len(tasks)), mp_context=multiprocessing.get_context("spawn"),
                                  initializer=die_with_parent, initargs=(os.getpid(),))
    finished = False
    try:
        futures = {pool.submit(fn, *args): i for i, args in enumerate(tasks)}
        for fut in cf.as_completed(futures):
            try:
                result = fut.result()
            except BrokenProcessPool as exc:
                result = Lost(f"a worker process died ({exc})")
            yield futures[fut], result
        finished = True
    finally:
        if finished:
            pool.shutdown(wait=True)
        else:  # interrupted, closed early or failed: the workers stop now, not after their tasks
            processes = list((pool._processes or {}).values())  # no public kill before Python 3.14
            pool.shutdown(wait=False, cancel_futures=True)
            for p in processes:
                p.kill()
            for p in processes:
                p.join(5.0)


def _connect(address: str, timeout: float) -> Any:
    from distributed import Client

    try:
        return Client(address, timeout=timeout)
    except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, ValueError of a malformed address
        raise ExecutorError(f"cannot reach the Dask scheduler at {address} within {timeout:g} s "
                            f"({type(exc).__name__}: {exc})") from None


def _dask(fn: Callable[..., Any], tasks: Sequence[tuple], scheduler: Any, connect_timeout: float,
          worker_timeout: float, note: Callable[[str], None]) -> Iterator[tuple[int, Any]]:
    from distributed import Client, KilledWorker, wait

    own = not isinstance(scheduler, Client)
    client = _connect(scheduler, connect_timeout) if own else scheduler
    address = scheduler if own else client.scheduler.address
    futures = {client.submit(fn, *args, pure=False): i for i, args in enumerate(tasks)}
    pending = set(futures)
    idle_since: float | None = None
    try:
        while pending:
            try:
                done, pending = wait(pending, timeout=_POLL, return_when="FIRST_COMPLETED")
            except TimeoutError:
                done = set()
            for fut in done:
                if fut.status == "error" and isinstance(fut.exception(), KilledWorker):
                    first = str(fut.exception()).split(". ")[0]  # the rest is Dask's general advice
                    yield futures[fut], Lost(f"KilledWorker: the Dask workers running it died ({first})")
                elif fut.status == "cancelled":
                    yield futures[fut], Lost("cancelled by the Dask scheduler")
                else:
                    yield futures[fut], fut.result()
            if done or not pending:
                continue
            if client.nthreads():
                if idle_since is not None:
                    note(f"a Dask worker is back at {address}; {len(pending)} tasks left")
                idle_since = None
                continue
            now = time.monotonic()
            if idle_since is None:
                idle_since = now
                note(f"no Dask worker is connected to {address}; {len(pending)} tasks wait for one, for at "
                     f"most {worker_timeout:g} s")
            elif now - idle_since > worker_timeout:
                note(f"no Dask worker at {address} for {worker_timeout:g} s: {len(pending)} tasks not run")
                lost, pending = pending, set()
                client.cancel(list(lost))
                for fut in lost:
                    yield futures[fut], Lost(f"not run: no Dask worker at {address} for {worker_timeout:g} s")
    finally:
        if pending:
            client.cancel(list(pending))
        if own:
            client.close()
