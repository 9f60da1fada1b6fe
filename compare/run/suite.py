"""Running controllers x scenarios: in parallel, resumable, one result file per run.

A run folder ``<out>/runs/<key>/`` holds one JSON per (controller, scenario)
(and an ``.npz`` trajectory for the scenarios the figures need), written
atomically as each run completes; the JSON is the completion marker. The key
hashes the configuration and the code the results depend on (``ocp/``,
``rpb/`` with its checkpoints, the controller registry and the suite
itself), so a stopped suite resumes where it stopped and a changed model
never reuses stale results. Nothing valid in a run folder is ever overwritten;
every file is stored with its checksum (:mod:`ocp.runtime.stored`), and a damaged one (torn, edited by
hand, planted without its checksum) is named in a warning and recomputed.

The controllers come from the registry (:mod:`compare.run.controllers`). The
offline OCP bound (the registry's ``bound`` role) is not a closed loop: its
optimal offset ``u``, replayed on the exact closed loop, comes from the cache
of :mod:`ocp.optimal.bounds` (computed there when missing, with the same workers or
scheduler).
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
import time
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
from tqdm import tqdm

from ocp.runtime.executor import WORKER_TIMEOUT, Lost, run_tasks
from ocp.model.params import Config, config_hash
from ocp.model.steady_state import initial_state
from ocp.runtime.stored import CHECKSUM, code_digest, damaged, npz_problem, read_record, save_npz, write_record

from . import controllers as registry
from .controllers import realtime_nmpc
from .scenarios import REALTIME_SCENARIO
from .metrics import scenario_metrics
from .scenarios import Scenario

__all__ = ["TRAJ_SCENARIOS", "CORE_FILES", "Task", "run_key", "RunFolder", "run_task", "run_suite"]

#: scenarios whose trajectories are kept for the figures
TRAJ_SCENARIOS = ("test", "test_first")


@dataclass(frozen=True)
class Task:
    """One controller on one scenario."""

    controller: str
    scenario: Scenario

    @property
    def stem(self) -> str:
        return f"{self.controller}__{self.scenario.name}"


#: the suite's own package, part of every run key (the controllers' code comes from their ``depends``; the report
#: package, which only reads stored records, is not in it)
CORE_FILES = ("compare/run",)


def run_key(cfg: Config, options: dict[str, dict[str, Any]] | None = None) -> str:
    """Hash (16 hex digits) of the configuration, the code the results depend on and the runners' options.

    The code is the suite's :data:`CORE_FILES` and the ``depends`` of every registered controller
    (:func:`ocp.runtime.stored.code_digest`); an option whose value is a file enters with its contents, any
    other with its value.
    """
    h = hashlib.sha256(config_hash(cfg, tuple(cfg.to_dict())).encode())
    h.update(code_digest([*CORE_FILES, *(d for c in registry.REGISTRY.values() for d in c.depends)],
                         registry.ROOT).encode())
    for name, opts in sorted((options or {}).items()):
        for k, v in sorted(opts.items()):
            h.update(f"{name}.{k}={v}".encode())
            if isinstance(v, (str, Path)) and Path(v).is_file():
                h.update(Path(v).read_bytes())
    return h.hexdigest()[:16]


class RunFolder:
    """The per-run result files of one suite key under ``<out>/runs/<key>/``."""

    def __init__(self, out: Path, key: str) -> None:
        self.path = Path(out) / "runs" / key
        self.key = key
        self._done: dict[str, bool] = {}  # checked once per task: one warning for a damaged file

    def json_path(self, task: Task) -> Path:
        return self.path / f"{task.stem}.json"

    def traj_path(self, task: Task) -> Path:
        return self.path / f"{task.stem}.npz"

    def done(self, task: Task) -> bool:
        """Whether a whole result of ``task`` is stored. A damaged one (torn or edited JSON, one without
        its checksum, another task's record, an unreadable, edited or missing trajectory) is named in a
        warning and is not done, so that it is recomputed (and replaced)."""
        if task.stem not in self._done:
            self._done[task.stem] = self._check(task)
        return self._done[task.stem]

    def _check(self, task: Task) -> bool:
        path = self.json_path(task)
        rec = read_record(path, ("controller", "scenario", "metrics"))
        if rec is None:
            return False
        metrics = rec["metrics"]
        why = None
        if (rec["controller"], rec["scenario"]) != (task.controller, task.scenario.name):
            why = f"it holds {rec['controller']} on {rec['scenario']}"
        elif not isinstance(metrics, dict) or not all(v is None or isinstance(v, (int, float))
                                                      for v in metrics.values()):
            why = "its metrics are not numbers"
        elif "trajectory_sha256" in rec:
            problem = npz_problem(self.traj_path(task), ("eta", "u", "d", "signals"), rec["trajectory_sha256"])
            why = f"trajectory {self.traj_path(task)}: {problem}" if problem else None
        elif self.traj_path(task).exists():
            why = f"trajectory {self.traj_path(task)}: not written with this record (no checksum of it in the record)"
        elif metrics and task.scenario.name in TRAJ_SCENARIOS:
            why = f"trajectory {self.traj_path(task)}: missing"
        if why:
            damaged(path, why)
            return False
        return True

    def write(self, task: Task, record: dict[str, Any], traj: dict[str, np.ndarray] | None) -> None:
        """Store a finished run: the trajectory first, then the JSON (with the trajectory's checksum and its
        own) that marks it complete."""
        if traj is not None:
            record = {**record, "trajectory_sha256": save_npz(self.traj_path(task), traj)}
        write_record(self.json_path(task), record)
        self._done[task.stem] = True

    def read(self, task: Task) -> dict[str, Any]:
        """The record of a task that is :meth:`done` (metrics ``None`` read back as NaN)."""
        rec = json.loads(self.json_path(task).read_text())
        rec.pop(CHECKSUM, None)
        rec["metrics"] = {k: math.nan if v is None else v for k, v in rec["metrics"].items()}
        return rec

    def trajectory(self, task: Task) -> dict[str, np.ndarray] | None:
        p = self.traj_path(task)
        if not p.exists():
            return None
        with np.load(p) as z:
            return {k: z[k] for k in z.files}


def _record(task: Task, metrics: dict[str, float], wall_s: float, **extra: Any) -> dict[str, Any]:
    sc = task.scenario
    return {"controller": task.controller, "scenario": sc.name, "family": sc.family,
            "description": sc.describe(), "wall_s": wall_s, "metrics": metrics, **extra}


def _base_trajectory(cfg: Config, sc: Scenario) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    plant = sc.plant_cfg(cfg) or cfg
    eta0 = initial_state(plant, sc.profile)
    return eta0, registry.run_base(cfg, sc.profile, eta0, plant_cfg=plant)


def run_task(cfg: Config, task: Task, options: dict[str, Any] | None = None, runner: str | None = None
             ) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """Simulate one closed-loop controller on one scenario; ``(record, trajectory)``.

    ``options`` go to the controller's runner (e.g. ``checkpoint`` for rPB); ``runner`` is its
    ``"module:function"`` (default: the registry's), so that worker processes need no registry entry
    made at run time.
    The trajectory comes back only for the scenarios of :data:`TRAJ_SCENARIOS`.
    The controller knows ``cfg``; the plant is the scenario's (model mismatch).
    The initial state is the plant's own operating point at the profile's load. Metrics use the
    plant's drive parameters and the base controller's run for the residual.
    """
    sc = task.scenario
    plant = sc.plant_cfg(cfg)
    t0 = time.perf_counter()
    eta0, base = _base_trajectory(cfg, sc)
    t0 = time.perf_counter()
    run = registry.runner(runner or task.controller)
    traj = run(cfg, sc.profile, eta0, plant_cfg=plant, **(options or {}))
    wall = time.perf_counter() - t0
    metrics = scenario_metrics(traj, plant or cfg, sc.fault, base, sc.settled_after)
    return _record(task, metrics, wall), traj if sc.name in TRAJ_SCENARIOS else None


def _guarded_task(cfg: Config, task: Task, options: dict[str, Any] | None, runner: str | None
                  ) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """:func:`run_task`, with an error turned into a record (``error``: the message) instead of stopping the suite."""
    try:
        return run_task(cfg, task, options, runner)
    except Exception as exc:  # noqa: BLE001 - one broken run must not lose the others
        return _record(task, {}, math.nan, error=f"{type(exc).__name__}: {exc}"), None


def _bound_tasks(cfg: Config, tasks: list[Task], workers: int, scheduler: str | None, progress: bool,
                 worker_timeout: float, peers: Callable[[Task], dict[str, tuple[float, Callable[[], Any]]]]
                 ) -> Iterator[tuple[Task, dict[str, Any], dict[str, np.ndarray] | None]]:
    """The OCP bound of each scenario from :func:`ocp.optimal.bounds.bound_profiles`, checked against the controllers.

    The bound is solved on the scenario's plant (for model mismatch: the mismatched one, i.e. the
    best any controller could do knowing the true plant), cached by :mod:`ocp.optimal.bounds`. Its metrics
    are those of the optimal ``u`` replayed on the exact closed loop (its cost is the bound). Each
    bound is then checked against ``peers(task)`` (``{controller: (cost, trajectory loader)}`` of the
    closed-loop runs on the same scenario, :func:`ocp.optimal.bounds.check_bound`): where a controller's cost
    is below it, it is re-solved warm-started from that controller's run and the lower of the two is
    kept, with both statuses in ``bound``. A failed solve is flagged in ``bound.success``; one without
    a trajectory has no metrics.
    """
    if not tasks:
        return
    bounds = importlib.import_module(registry.bound().make)
    plants = [t.scenario.plant_cfg(cfg) or cfg for t in tasks]
    # one batch over every plant: a bound per task in parallel, whatever its plant
    sols = bounds.bound_profiles(cfg, [t.scenario.profile for t in tasks], workers=workers, scheduler=scheduler,
                                 progress=progress, worker_timeout=worker_timeout, configs=plants)
    for task, plant, sol in zip(tasks, plants, sols):
        if sol.get("lost"):  # its worker was lost: a failed run, retried next time
            yield task, _record(task, {}, math.nan, error=sol["status"]), None
            continue
        sol, arrays = bounds.check_bound(plant, task.scenario.profile, sol, peers(task))
        full = arrays if arrays is not None else (bounds.load_trajectory(sol) if sol.get("trajectory") else None)
        yield (task, *_bound_record(cfg, task, sol, full))


def _bound_record(cfg: Config, task: Task, sol: dict[str, Any], full: dict[str, np.ndarray] | None
                  ) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """The suite's record of a bound: the replay's metrics and the solver's figures under ``bound``
    (``on_plant``: solved on the scenario's mismatched plant)."""
    # the solver's own figures (status, NLP cost, smoothing gap, ...) next to the replay's metrics
    extra = {k: v for k, v in sol.items() if isinstance(v, (bool, int, float, str)) and k != "trajectory"}
    check = sol.get("check", {})
    extra.update(beaten_by=",".join(check.get("beaten_by", [])), resolved=check.get("kept") is not None,
                 retried=bool(sol.get("retries")), on_plant=bool(task.scenario.plant))
    if check.get("kept") is not None:
        extra.update(resolved_from=check["resolved_from"], kept=check["kept"],
                     first_status=check["first"]["status"], first_cost=check["first"]["replay_cost"],
                     resolved_status=check["resolved"]["status"], resolved_cost=check["resolved"]["replay_cost"])
    traj, metrics = None, {}
    if full is not None:
        sc = task.scenario
        traj = {k: full[k] for k in ("eta", "u", "d", "signals")}
        _, base = _base_trajectory(cfg, sc)
        metrics = scenario_metrics(traj, sc.plant_cfg(cfg) or cfg, sc.fault, base, sc.settled_after)
    record = _record(task, metrics, float(sol.get("solve_time", math.nan)), bound=extra)
    return record, traj if task.scenario.name in TRAJ_SCENARIOS else None


def _trajectory_loader(cfg: Config, task: Task, options: dict[str, Any] | None) -> Callable[[], dict[str, np.ndarray]]:
    """A function that runs ``task``'s controller again and returns its whole trajectory (re-solving a bound)."""
    def load() -> dict[str, np.ndarray]:
        sc = task.scenario
        eta0, base = _base_trajectory(cfg, sc)
        if task.controller == registry.reference().name:
            return base
        return registry.runner(task.controller)(cfg, sc.profile, eta0, plant_cfg=sc.plant_cfg(cfg), **(options or {}))

    return load


def _runner_path(task: Task) -> str | None:
    """The registered runner of a task's controller; None for an unknown one (its run then fails by name)."""
    c = registry.REGISTRY.get(task.controller)
    return c.make if c is not None else None


def _task_options(task: Task, options: dict[str, Any] | None) -> dict[str, Any] | None:
    """The runner keywords of ``task``: the run's ``options`` of its controller and, for the real-time NMPC
    (:func:`compare.run.controllers.realtime_nmpc`) on the scenario whose timing the claims judge, ``time_program``:
    its whole step timed once more in a C program without Python, away from the other worker's noise."""
    if task.controller == realtime_nmpc() and task.scenario.name == REALTIME_SCENARIO:
        return {**(options or {}), "time_program": True}
    return options


def _executor_results(cfg: Config, tasks: list[Task], workers: int, scheduler: str | None,
                      options: dict[str, dict[str, Any]], note: Callable[[str], None], worker_timeout: float
                      ) -> Iterator[tuple[dict[str, Any], dict[str, np.ndarray] | None]]:
    """Results of :func:`_guarded_task` in completion order (:func:`ocp.runtime.executor.run_tasks`); a task whose
    worker was lost gives a record with ``error``."""
    args = [(cfg, t, _task_options(t, options.get(t.controller)), _runner_path(t)) for t in tasks]
    with closing(run_tasks(_guarded_task, args, workers=workers, scheduler=scheduler, note=note,
                           worker_timeout=worker_timeout)) as results:
        for i, result in results:
            yield (_record(tasks[i], {}, math.nan, error=result.reason), None) if isinstance(result, Lost) else result


def run_suite(cfg: Config, tasks: Iterable[Task], folder: RunFolder, *, workers: int = 1,
              scheduler: str | None = None, progress: bool = True,
              options: dict[str, dict[str, Any]] | None = None,
              worker_timeout: float = WORKER_TIMEOUT) -> list[dict[str, Any]]:
    """Run every task not already in ``folder`` and return the records of all, in task order.

    Each result is written as it completes, so a stopped suite keeps its
    finished runs and the next call resumes. ``workers`` processes (1: in this
    process) or the Dask scheduler at ``scheduler`` run the closed-loop
    controllers; the OCP bounds use the same through :mod:`ocp.optimal.bounds`.
    ``options[controller]`` are keyword arguments of that controller's runner;
    they must be part of the folder's key (see :func:`run_key`). A run that
    raises, or whose worker was lost (a dead worker process, Dask's
    ``KilledWorker``, no Dask worker for ``worker_timeout`` s), gives a record
    with ``error`` and no metrics; it is not stored, so the next call retries it.
    """
    tasks = list(tasks)
    todo = [t for t in tasks if not folder.done(t)]
    # the costly runs first, so that the cheap ones fill the workers while they finish; then one run of each
    # other controller, so that each compiles its C in one worker while the other runs (a worker compiles
    # what is not yet in the cache: two starting on the same controller would both compile it)
    ocp = registry.bound().name
    costly = {c.name for c in registry.REGISTRY.values() if c.costly}
    closed = [t for t in todo if t.controller != ocp]
    first = {t.controller: t for t in reversed(closed)}  # each controller's first task
    closed.sort(key=lambda t: (t.controller not in costly, first[t.controller] is not t))
    by_stem = {t.stem: t for t in todo}
    failed: dict[str, dict[str, Any]] = {}
    with tqdm(total=len(todo), desc="afe compare", unit="run", disable=not progress) as bar:
        def keep(task: Task, record: dict[str, Any], traj: dict[str, np.ndarray] | None) -> None:
            if "error" in record:
                failed[task.stem] = record
                bar.write(f"{task.stem}: {record['error']}")
            else:
                folder.write(task, record, traj)
            bar.update()

        for record, traj in _executor_results(cfg, closed, workers, scheduler, options or {}, bar.write,
                                              worker_timeout):
            keep(by_stem[f"{record['controller']}__{record['scenario']}"], record, traj)
        on_scenario: dict[str, list[Task]] = {}
        for t in tasks:
            if t.controller != ocp:
                on_scenario.setdefault(t.scenario.name, []).append(t)

        def peers(bound_task: Task) -> dict[str, tuple[float, Callable[[], Any]]]:
            return {t.controller: (folder.read(t)["metrics"].get("cost", math.nan),
                                   _trajectory_loader(cfg, t, (options or {}).get(t.controller)))
                    for t in on_scenario.get(bound_task.scenario.name, []) if folder.done(t)}

        for task, record, traj in _bound_tasks(cfg, [t for t in todo if t.controller == ocp], workers,
                                               scheduler, progress, worker_timeout, peers):
            keep(task, record, traj)
    return [failed[t.stem] if t.stem in failed else folder.read(t) for t in tasks]
