"""ocp.runtime.executor: interrupts, worker processes that die with their parent, a failing Dask cluster.

The Dask tests start a real scheduler and ``dask worker --nthreads 1 --no-nanny`` processes and kill a
worker by its process id (marked ``dask``).
"""

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from contextlib import closing
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ocp.runtime.executor import ExecutorError, Lost, interrupt_guard, run_tasks
from ocp.optimal.nlp import _Solver

ROOT = Path(__file__).resolve().parent.parent
DASK = Path(sys.executable).with_name("dask")


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _wait_for(cond, timeout: float, step: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


class _Poke(ca.Callback):
    """An Ipopt iteration callback that sends this process SIGINT at the second iteration (Ctrl-C)."""

    def __init__(self, nx: int) -> None:
        ca.Callback.__init__(self)
        self.nx, self.calls = nx, 0
        self.construct("poke", {})

    def get_n_in(self): return ca.nlpsol_n_out()
    def get_n_out(self): return 1
    def get_name_in(self, i): return ca.nlpsol_out(i)
    def get_name_out(self, i): return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        return ca.Sparsity.dense(self.nx) if name in ("x", "lam_x") else ca.Sparsity(0, 0)

    def eval(self, arg):
        self.calls += 1
        if self.calls == 2:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
        return [0]


def test_ctrl_c_in_ipopt_is_an_interrupt_not_a_result():
    # Ipopt catches the KeyboardInterrupt and returns User_Requested_Stop / NonIpopt_Exception_Thrown: the solve
    # would pass for a failed one and be cached (ocp.optimal.bounds) or the MPC would go on
    x = ca.SX.sym("x", 2)
    poke = _Poke(2)
    solver = ca.nlpsol("rosenbrock", "ipopt", {"x": x, "f": (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2},
                       {"iteration_callback": poke, "print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}})
    wrapped = _Solver(solver, np.full(2, -np.inf), np.full(2, np.inf), np.zeros(0), np.zeros(0))
    with pytest.raises(KeyboardInterrupt):
        wrapped.call(np.array([-1.2, 1.0]), np.zeros(0))
    assert poke.calls >= 2
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    sol, stats, _ = wrapped.call(np.array([-1.2, 1.0]), np.zeros(0))  # no pending interrupt: solves
    assert stats["success"]


def test_interrupt_guard_reraises_a_swallowed_interrupt():
    with pytest.raises(KeyboardInterrupt):
        with interrupt_guard():
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(1.0)
            except KeyboardInterrupt:
                pass  # what a C extension does
    with interrupt_guard():
        pass  # nothing arrived: nothing raised


_POOL_SCRIPT = textwrap.dedent("""
    import sys, time
    from contextlib import closing
    from ocp.runtime.executor import run_tasks
    print("started", flush=True)
    try:
        with closing(run_tasks(time.sleep, [(0.0,)] + [(60.0,)] * 3, workers=2)) as results:
            for i, r in results:
                print("done", i, flush=True)
    except KeyboardInterrupt:
        print("interrupted; finished results are kept", flush=True)
        sys.exit(130)
""")


def _start_pool_script() -> tuple[subprocess.Popen, list[int]]:
    proc = subprocess.Popen([sys.executable, "-c", _POOL_SCRIPT], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            start_new_session=True)
    assert proc.stdout.readline().strip() == "started"
    assert proc.stdout.readline().strip() == "done 0"  # the pool is up and a result came back
    assert _wait_for(lambda: len(_children(proc.pid)) >= 2, 30)
    return proc, _children(proc.pid)


def test_ctrl_c_stops_local_workers_and_exits_130():
    proc, workers = _start_pool_script()
    os.killpg(proc.pid, signal.SIGINT)  # what the terminal does: the whole process group
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert "finished results are kept" in out
    assert _wait_for(lambda: not any(_alive(p) for p in workers), 10), [p for p in workers if _alive(p)]


def test_killed_parent_leaves_no_worker_processes():
    proc, workers = _start_pool_script()
    proc.kill()  # SIGKILL: no cleanup code runs in the parent
    proc.wait(10)
    assert _wait_for(lambda: not any(_alive(p) for p in workers), 10), [p for p in workers if _alive(p)]


def test_in_process_results_in_order():
    assert list(run_tasks(divmod, [(7, 2), (9, 4)], workers=1)) == [(0, (3, 1)), (1, (2, 1))]


# ----------------------------------------------------------------------------------------------- Dask
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.dask
def test_unreachable_scheduler_fails_in_seconds_naming_it():
    address = f"tcp://127.0.0.1:{_free_port()}"
    t0 = time.monotonic()
    with pytest.raises(ExecutorError, match=address):
        list(run_tasks(time.sleep, [(0.0,)], scheduler=address, connect_timeout=2.0))
    assert time.monotonic() - t0 < 10


@pytest.fixture
def dask_cluster(tmp_path):
    """A scheduler that gives up on a task at the first worker that dies running it (allowed-failures 0)."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}
    log = open(tmp_path / "dask.log", "w")
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], env=env, stdout=log, stderr=log, cwd=ROOT)]

    def worker() -> subprocess.Popen:
        p = subprocess.Popen([str(DASK), "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard"],
                             stdout=log, stderr=log, cwd=ROOT)
        procs.append(p)
        return p

    try:
        yield address, worker
    finally:
        for p in procs:
            p.kill()
            p.wait(10)
        log.close()


@pytest.mark.dask
def test_killed_dask_worker_keeps_finished_results(dask_cluster):
    from distributed import Client

    address, start_worker = dask_cluster
    worker = start_worker()
    with Client(address, timeout=30) as client:
        client.wait_for_workers(1, timeout=30)
    tasks = [(0.0,)] * 3 + [(60.0,)] * 4
    notes: list[str] = []
    got: dict[int, object] = {}
    t0 = time.monotonic()
    with closing(run_tasks(time.sleep, tasks, scheduler=address, worker_timeout=2.0, note=notes.append)) as results:
        for i, r in results:
            got[i] = r
            if len(got) == 3:
                time.sleep(0.5)  # the worker is in a 60-s task now
                os.kill(worker.pid, signal.SIGKILL)
    assert time.monotonic() - t0 < 30
    assert sorted(got) == list(range(len(tasks)))
    assert all(got[i] is None for i in range(3))  # finished before the kill: kept
    lost = [got[i] for i in range(3, len(tasks))]
    assert all(isinstance(r, Lost) for r in lost)
    assert isinstance(got[3], Lost) and got[3].reason.startswith("KilledWorker")
    assert any(r.reason.startswith("not run") for r in lost)  # queued when the last worker went
    assert any("no Dask worker" in n for n in notes)
