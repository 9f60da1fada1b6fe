"""OCP bounds of sets of faults: parallel solves, on-disk cache, resume, failures recorded.

Each fault (a :class:`~ocp.model.scenarios.Profile`) is solved by :mod:`ocp.optimal.nlp` from
the full-load operating point, and the optimal ``u`` is replayed on the exact
model. Work is spread over local worker processes or a Dask cluster through the
same ``concurrent.futures`` interface. Results are written by the calling
process (workers need no shared file system), one JSON record and one ``.npz``
trajectory per fault, atomically and with their checksums (:mod:`ocp.runtime.stored`), under a
key that hashes the model, the loss, the solver settings, the fault and the content of the
code that computes the bound (:data:`SOURCES`): a killed run resumes where it stopped,
nothing is reused after a parameter or code change, and an edited entry is recomputed.

Dask workers should run one thread each (``dask worker --nthreads 1``): a
worker process builds each NLP once and solves one fault at a time.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import traceback
from contextlib import closing
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ocp.model.closed_loop import K_M, simulate
from ocp.runtime.executor import WORKER_TIMEOUT, Lost, run_tasks
from ocp.model.metrics import trajectory_metrics
from .nlp import ClosedLoopNlp, OcpSolution, PlantNlp, build_nlp, exact_cost
from ocp.model.params import Config
from ocp.model.scenarios import Profile, disturbance
from ocp.model.steady_state import initial_state
from ocp.runtime.stored import cache_dir
from ocp.runtime.stored import (damaged, module_digest, npz_problem, private_folder, read_record, save_npz,
                     write_record)

__all__ = ["SOURCES", "BOUND_MARGIN", "bound_key", "fault_windows", "solve_bound", "check_bound", "bound_profiles", "load_trajectory", "default_cache",
           "timing_summary"]

#: the code a bound depends on (:func:`ocp.runtime.stored.module_sources`: this module and what it imports,
#: :mod:`ocp.optimal.nlp` and the model among them): part of the cache key
SOURCES = "ocp.optimal.bounds"
#: configuration sections a bound depends on
SECTIONS = ("drive", "controller", "loss", "ocp")
#: a controller is below the bound when its cost is lower than the bound's by more than this (rounding)
BOUND_MARGIN = 1e-12


def default_cache() -> Path:
    """``cache_dir()/bounds``."""
    return cache_dir() / "bounds"


def _profile_dict(profile: Profile) -> dict[str, Any]:
    out = {"name": profile.name, "steps": profile.steps, "faults": [asdict(f) for f in profile.faults],
           "loads": [asdict(ld) for ld in profile.loads]}
    if profile.load is not None:  # only then, so that the keys of nominal-load profiles stay what they were
        out["load"] = profile.load
    return out


def bound_key(cfg: Config, profile: Profile) -> str:
    """Cache key (16 hex digits) of the bound of ``profile`` under ``cfg`` and the code of :data:`SOURCES`."""
    data = {"code": module_digest(SOURCES), "config": {k: v for k, v in cfg.to_dict().items() if k in SECTIONS},
            "profile": {k: v for k, v in _profile_dict(profile).items() if k != "name"}}
    return hashlib.sha256(json.dumps(data, sort_keys=True, allow_nan=False).encode()).hexdigest()[:16]


def fault_windows(cfg: Config, profile: Profile) -> list[tuple[int, int]]:
    """Step ranges ``[lo, hi)`` whose ``u`` is solved by one NLP each (``plant`` formulation).

    ``u = 0`` (the operating point) up to ``ocp.lead`` steps before the first fault; from there to
    the horizon the steps are cut into near-equal windows of at most ``ocp.window`` steps, each
    solved from the exact replay's state at its start (:func:`_solve_windows`). There is no
    hand-back to the base controller: after a deep fault the plant-only optimum leaves the cascade's
    integrators wound up, so that ``u = 0`` from there diverges (v_dc below 0 V within 5000 steps
    on the test profile), and ``u`` (unrestricted: the OCP is over every ``u``) stays nonzero to the
    horizon. Short windows keep the replay on the NLP's trajectory: along a wound-up cascade the
    open-loop replay of a plant-only ``u`` leaves it exponentially (one e-fold per 110 steps after
    the test profile's first fault: 7 V 760 steps after it, 36 kV after 1760; per 60 steps during a
    two-phase fault of depth 0.9, which left the physical envelope in one 2000-step window). The
    ``closed_loop`` formulation, and a profile without faults, solve the whole horizon as one window.
    """
    o, steps = cfg.ocp, profile.steps
    if o.formulation != "plant" or not profile.faults:
        return [(0, steps)]
    lo = max(min(f.start for f in profile.faults) - o.lead, 0)
    n = -(-(steps - lo) // o.window)  # ceil: windows of at most ocp.window steps
    edges = [lo + round(i * (steps - lo) / n) for i in range(n + 1)]
    return list(zip(edges[:-1], edges[1:]))


#: a failed window is solved again with this many times ``ocp.max_iter`` iterations
RETRY_ITER_FACTOR = 4


def _guess(nlp: PlantNlp | ClosedLoopNlp, traj: dict[str, np.ndarray], lo: int, end: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """Initial point of an NLP over steps ``[lo, end)`` from a trajectory (``eta``, ``u``, ``signals``)."""
    if isinstance(nlp, PlantNlp):
        return traj["signals"][lo:end, K_M:K_M + 2], traj["eta"][lo + 1:end + 1]
    return traj["u"][lo:end], traj["eta"][lo + 1:end + 1]


def _iterate(nlp: PlantNlp | ClosedLoopNlp, sol: OcpSolution) -> tuple[np.ndarray, np.ndarray]:
    """Initial point from the last iterate of a (failed) solve."""
    if isinstance(nlp, PlantNlp):
        return nlp.unpack(sol.x)[0], sol.eta[1:]
    return sol.u, sol.eta[1:]


def _solve_window(cfg: Config, start: np.ndarray, d: np.ndarray, guess: tuple[np.ndarray, np.ndarray],
                  fallback: tuple[np.ndarray, np.ndarray], base: dict[str, np.ndarray] | None
                  ) -> tuple[OcpSolution, float, list[dict[str, Any]]]:
    """One window's NLP from ``guess``, retried when Ipopt fails; ``(solution, build time, retries)``.

    The retries, in order until one succeeds: from the failed solve's last iterate with
    :data:`RETRY_ITER_FACTOR` times the iterations, then from ``fallback`` (the base rollout's
    slice) with as many. The successful retry is kept, else the attempt of lowest NLP cost. Each
    retry is listed with its initial point, iterations and status. ``base`` (``plant``): the shaft
    trajectory of these steps (:meth:`~ocp.optimal.nlp.PlantNlp.solve`).
    """
    steps = d.shape[0]
    kw = {"base": base} if cfg.ocp.formulation == "plant" else {}
    nlp = build_nlp(cfg, steps, cascade=False)
    build_time = nlp.build_time
    sol = nlp.solve(start, d, guess=guess, **kw)
    retries: list[dict[str, Any]] = []
    if sol.success:
        return sol, build_time, retries
    more = build_nlp(cfg, steps, cascade=False, max_iter=RETRY_ITER_FACTOR * cfg.ocp.max_iter)
    build_time += more.build_time
    best = sol
    for origin, point in (("the last iterate", _iterate(nlp, sol)), ("the base rollout", fallback)):
        attempt = more.solve(start, d, guess=point, **kw)
        retries.append({"from": origin, "max_iter": RETRY_ITER_FACTOR * cfg.ocp.max_iter, "status": attempt.status,
                        "iterations": attempt.iterations, "solve_time": attempt.solve_time,
                        "previous_status": sol.status})
        if attempt.success or attempt.cost < best.cost:
            best = attempt
        if attempt.success:
            break
    return best, build_time, retries


def _solve_windows(cfg: Config, eta0: np.ndarray, d: np.ndarray, windows: list[tuple[int, int]],
                   guess: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Solve each window from the exact replay's state at its start; ``u = 0`` before the first.

    Each ``plant`` NLP runs ``ocp.lead`` steps past its window (clipped to the horizon), so that the
    state it hands to the next window is not shaped by the end of its horizon; only the window's
    own steps of ``u`` are kept. Initial point of each NLP: ``guess`` (a trajectory dict ``eta``
    (T+1, 10), ``u`` (T, 2), ``signals`` (T, n), e.g. a controller's run), sliced; by default the
    previous window's solution where it reaches (its look-ahead), the base rollout from ``eta0``
    beyond. A failed window is retried (:func:`_solve_window`).

    Returns the stitched ``u`` (T, 2), ``eta_nlp`` (T+1, 10: the NLP trajectories inside the
    windows, the exact ``u = 0`` simulation before the first), the first unsuccessful Ipopt status
    (else the last), summed iterations and times, and per window its range, status, iterations and
    retries.
    """
    steps = d.shape[0]
    base = simulate(cfg, eta0, d)  # u-independent shaft states; initial points
    u, eta_nlp = np.zeros((steps, 2)), base["eta"].copy()
    status, success, iterations, solve_time, build_time, objective = "", True, 0, 0.0, 0.0, 0.0
    per_window = []
    prev: tuple[int, np.ndarray, np.ndarray] | None = None  # (first step, m, eta) of the last solution
    for lo, hi in windows:
        end = min(hi + cfg.ocp.lead, steps) if cfg.ocp.formulation == "plant" else hi
        start = simulate(cfg, eta0, d[:lo], u[:lo], with_signals=False)["eta"][-1] if lo else eta0
        nlp = build_nlp(cfg, end - lo, cascade=False)
        fallback = _guess(nlp, base, lo, end)
        point = _guess(nlp, guess, lo, end) if guess is not None else fallback
        if guess is None and prev is not None and isinstance(nlp, PlantNlp):
            k0, m_prev, e_prev = prev
            n = min(len(m_prev) - (lo - k0), end - lo)  # steps of [lo, end) the previous solution covers
            point = (np.vstack([m_prev[lo - k0:lo - k0 + n], fallback[0][n:]]),
                     np.vstack([e_prev[lo - k0:lo - k0 + n], fallback[1][n:]]))
        sl = {"eta": base["eta"][lo:end + 1], "signals": base["signals"][lo:end]}
        sol, built, retries = _solve_window(cfg, start, d[lo:end], point, fallback, sl)
        if isinstance(nlp, PlantNlp):
            prev = (lo, nlp.unpack(sol.x)[0], sol.eta[1:])
        u[lo:hi] = sol.u[:hi - lo]
        eta_nlp[lo:hi + 1] = sol.eta[:hi - lo + 1]
        if success:
            status, success = sol.status, sol.success
        per_window.append({"lo": lo, "hi": hi, "status": sol.status, "iterations": sol.iterations,
                           "retries": retries})
        iterations += sol.iterations + sum(r["iterations"] for r in retries)
        solve_time += sol.solve_time + sum(r["solve_time"] for r in retries)
        build_time += built
        objective += sol.objective
    return {"u": u, "eta_nlp": eta_nlp, "status": status, "success": success, "iterations": iterations,
            "solve_time": solve_time, "build_time": build_time, "objective": objective, "windows": per_window}


def solve_bound(cfg: Config, profile: Profile, guess: dict[str, np.ndarray] | None = None,
                start: str = "base rollout") -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Solve and replay the bound of one fault (what a worker runs).

    The NLP is solved on the windows of :func:`fault_windows` (``u = 0`` before the first) and the
    stitched ``u`` is replayed on the exact model over the whole horizon: ``replay_cost`` is the
    honest cost of that ``u``, whatever the NLP's own trajectory. ``guess``: a trajectory (``eta``,
    ``u``, ``signals`` of :func:`~ocp.model.closed_loop.simulate`, e.g. a controller's run on this profile)
    to start every window's NLP from, named ``start`` in the record; default the base rollout.

    Returns
    -------
    record : JSON-able figures (see :func:`bound_profiles`, without ``trajectory``)
    arrays : ``eta`` (T+1, 10), ``u`` (T, 2), ``d`` (T, 3), ``signals`` (T, n) of the exact
        replay, and ``eta_nlp`` (T+1, 10) of the NLP

    An Ipopt failure is returned in ``record['status']`` (``success`` False) with
    the replay of its last iterate; a Python error gives ``status = 'error: ...'``
    and no arrays.
    """
    record: dict[str, Any] = {"name": profile.name, "key": bound_key(cfg, profile), "fault": _profile_dict(profile),
                              "start": start}
    try:
        eta0 = initial_state(cfg, profile)
        d = disturbance(profile, cfg.drive)
        windows = fault_windows(cfg, profile)
        sol = _solve_windows(cfg, eta0, d, windows, guess)
        replay = simulate(cfg, eta0, d, sol["u"])
        base = simulate(cfg, eta0, d, with_signals=False)
    except Exception as exc:  # recorded, so that one bad fault does not stop a set
        record.update(status=f"error: {type(exc).__name__}: {exc}", success=False,
                      traceback=traceback.format_exc())
        return record, {}
    metrics = trajectory_metrics(replay, cfg)
    base_metrics = trajectory_metrics(base, cfg)
    nlp_cost = exact_cost(sol["eta_nlp"], cfg)
    record.update(
        status=sol["status"], success=sol["success"], iterations=sol["iterations"], solve_time=sol["solve_time"],
        build_time=sol["build_time"], formulation=cfg.ocp.formulation, windows=sol["windows"],
        retries=[{"window": [w["lo"], w["hi"]], **r} for w in sol["windows"] for r in w["retries"]],
        nlp_objective=sol["objective"], nlp_cost=nlp_cost, replay_cost=metrics["cost"],
        smoothing_gap=metrics["cost"] - nlp_cost, u_max_abs=float(np.abs(sol["u"]).max()),
        replay_max_dv_dc=float(np.abs(replay["eta"][:, 1] - sol["eta_nlp"][:, 1]).max()),
        base_cost=base_metrics["cost"], metrics=metrics, base_metrics=base_metrics)
    return record, {**replay, "eta_nlp": sol["eta_nlp"]}


def check_bound(cfg: Config, profile: Profile, record: dict[str, Any], runs: dict[str, tuple[float, Any]],
                margin: float = BOUND_MARGIN) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """The bound of ``profile`` against the controllers' replayed costs; re-solved where one beats it.

    Parameters
    ----------
    record : the bound's record (:func:`solve_bound`)
    runs : ``{controller: (cost, trajectory)}``, the cost of each controller's run on ``profile``
        (same configuration) and a callable returning its trajectory (``eta``, ``u``, ``signals``),
        called only for the controller the bound is re-solved from
    margin : a controller beats the bound when its cost is below ``replay_cost - margin``

    Returns
    -------
    ``(record, arrays)``: the lower of the bound and its re-solve warm-started from the cheapest
    controller that beats it (:func:`solve_bound` with ``guess``), with ``check``:
    ``beaten_by`` (controllers below the bound), and where it was re-solved ``resolved_from``,
    ``first`` and ``resolved`` (``status``, ``replay_cost`` of each) and ``kept``
    (``"first"`` or ``"resolved"``); ``arrays`` is the re-solve's trajectory when it is kept, else None.
    """
    bound = record.get("replay_cost", math.inf)
    beaten = sorted((c, n) for n, (c, _) in runs.items() if math.isfinite(c) and c < bound - margin)
    check: dict[str, Any] = {"beaten_by": [n for _, n in beaten]}
    if not beaten:
        return {**record, "check": check}, None
    name = beaten[0][1]
    new, arrays = solve_bound(cfg, profile, guess=runs[name][1](), start=name)
    again = new.get("replay_cost", math.inf)
    check.update(resolved_from=name, first={"status": record.get("status"), "replay_cost": bound},
                 resolved={"status": new["status"], "replay_cost": again},
                 kept="resolved" if again < bound else "first")
    if again < bound:
        return {**new, "check": check}, arrays
    return {**record, "check": check}, None


def _paths(cache: Path, name: str, key: str) -> tuple[Path, Path]:
    stem = f"{name}-{key}"
    return cache / f"{stem}.json", cache / f"{stem}.npz"


def _store(cache: Path, record: dict[str, Any], arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Write the trajectory, then the record with its checksum (its presence marks the entry complete)."""
    json_path, npz_path = _paths(cache, record["name"], record["key"])
    if arrays:
        record = {**record, "trajectory": str(npz_path.resolve()), "trajectory_sha256": save_npz(npz_path, arrays)}
    else:
        record = {**record, "trajectory": None}
    write_record(json_path, record)
    return record


def _lost_record(cfg: Config, profile: Profile, lost: Lost) -> dict[str, Any]:
    """The record of a fault that was not solved (not cached)."""
    return {"name": profile.name, "key": bound_key(cfg, profile), "fault": _profile_dict(profile),
            "status": lost.reason, "success": False, "lost": True, "trajectory": None}


#: keys of every cached record, and of one with a trajectory
_KEYS = ("name", "key", "fault", "status", "success", "trajectory")
_SOLVED_KEYS = ("iterations", "solve_time", "replay_cost", "base_cost", "metrics", "base_metrics")


def _cached(cache: Path, cfg: Config, profile: Profile) -> dict[str, Any] | None:
    """The cached record of ``profile``; None when absent or damaged (named in a warning: torn or edited
    JSON, keys missing, another key, an unreadable or edited trajectory), so that it is recomputed."""
    key = bound_key(cfg, profile)
    json_path, _ = _paths(cache, profile.name, key)
    record = read_record(json_path, _KEYS)
    if record is None:
        return None
    why = None
    if record["key"] != key:
        why = f"its key is {record['key']!r}, not {key!r}"
    elif record["trajectory"]:
        missing = [k for k in (*_SOLVED_KEYS, "trajectory_sha256") if k not in record]
        problem = npz_problem(record["trajectory"], ("eta", "u", "d", "signals"), record.get("trajectory_sha256"))
        if missing:
            why = f"no {', '.join(missing)}"
        elif problem:
            why = f"trajectory {record['trajectory']}: {problem}"
    if why:
        damaged(json_path, why)
        return None
    return record


def _completed(cfgs: list[Config], profiles: list[Profile], todo: list[int], workers: int, scheduler: Any,
               note: Callable[[str], None], worker_timeout: float
               ) -> Iterator[tuple[int, tuple[dict[str, Any], dict[str, np.ndarray]] | Lost]]:
    """``(index, solve_bound(...))`` as each fault finishes (:func:`ocp.runtime.executor.run_tasks`), or
    ``(index, Lost)`` for a fault whose worker was lost."""
    with closing(run_tasks(solve_bound, [(cfgs[i], profiles[i]) for i in todo], workers=workers,
                           scheduler=scheduler, note=note, worker_timeout=worker_timeout)) as results:
        for j, result in results:
            yield todo[j], result


def bound_profiles(cfg: Config, profiles: list[Profile], *, workers: int | None = None, scheduler: Any = None,
                   cache: str | Path | None = None, progress: bool = True, force: bool = False,
                   retry_failed: bool = False, worker_timeout: float = WORKER_TIMEOUT,
                   configs: list[Config] | None = None) -> list[dict]:
    """OCP bounds of a list of faults, in parallel, cached.

    Parameters
    ----------
    cfg : configuration (model, loss, ``cfg.ocp`` solver settings); faults start from
        :func:`~ocp.model.steady_state.operating_point`
    profiles : faults to bound (e.g. :func:`~ocp.model.scenarios.fault_set`); names need not be unique
    workers : local worker processes (default: ``os.cpu_count()``); 1 solves in this process
    scheduler : Dask scheduler address (``"tcp://host:8786"``) or a ``distributed.Client``;
        overrides ``workers``
    cache : folder of the results (default :func:`default_cache`, made private to the user); entries
        are keyed by :func:`bound_key`, so one folder serves any number of configurations
    progress : show a tqdm progress bar (stderr)
    force : recompute entries already in the cache
    retry_failed : recompute the cached entries of failed solves only, reuse the successes
        (``afe bounds --resume``)
    worker_timeout : s a Dask run waits with no worker connected before the rest is not run
    configs : one configuration per profile instead of ``cfg`` for all (faults on several plants, e.g. model
        mismatch, solved in one batch: each worker builds an NLP once per configuration and horizon)

    Returns
    -------
    One record per profile, in the order given, each a dict with

    - ``name``, ``key``, ``fault`` (``steps``, ``faults``, ``loads`` of the profile)
    - ``status`` (Ipopt ``return_status``, or ``"error: ..."``), ``success`` (bool),
      ``iterations``, ``solve_time`` (s, the Ipopt call), ``build_time`` (s, NLP construction,
      paid once per worker and horizon)
    - ``nlp_objective`` (Ipopt's objective, slacks included), ``nlp_cost`` (the loss of
      ``docs/model.md`` of the NLP state trajectory), ``replay_cost`` (that loss of the optimal ``u`` on the exact model:
      *the bound*), ``smoothing_gap = replay_cost - nlp_cost``, ``replay_max_dv_dc`` (V, largest
      difference of the two ``v_dc`` trajectories), ``base_cost``
    - ``metrics`` and ``base_metrics``: :func:`~ocp.model.metrics.trajectory_metrics` of the replay and
      of the base controller (``u = 0``)
    - ``trajectory``: path of an ``.npz`` with the replay (``eta``, ``u``, ``d``, ``signals``, as
      :func:`~ocp.model.closed_loop.simulate`) and ``eta_nlp``; read it with :func:`load_trajectory`.
      None for an ``error`` record.

    - ``windows``: per NLP window its steps ``lo``, ``hi``, ``status``, ``iterations`` and
      ``retries``; ``retries`` (also flattened with their ``window``): each re-solve of a failed
      window, its initial point (``from``), ``max_iter``, ``status`` and the status it followed
    - ``start``: the initial point of the NLPs (``"base rollout"``, or a controller's run)

    A window whose NLP fails is retried in the same run (:func:`_solve_window`); a fault that
    still fails is a record with ``success`` False, never an exception; it is cached like the
    others (``retry_failed=True`` retries the failures only, ``force=True`` everything). A fault whose worker was lost (a dead
    worker process, Dask's ``KilledWorker``, no Dask worker for ``worker_timeout`` s) gets a record
    with ``status`` ``"not run: ..."`` or ``"KilledWorker: ..."``, ``success`` False, ``lost`` True,
    no trajectory, and is not cached: the next call computes it. Ctrl-C stops the workers; what finished is cached.
    """
    cache = Path(cache) if cache is not None else private_folder(default_cache())
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers = {workers} is invalid: must be >= 1")
    cfgs = [cfg] * len(profiles) if configs is None else list(configs)
    if len(cfgs) != len(profiles):
        raise ValueError(f"configs has {len(cfgs)} entries for {len(profiles)} profiles")
    results: list[dict | None] = [None if force else _cached(cache, c, p) for c, p in zip(cfgs, profiles)]
    if retry_failed:
        results = [r if r is not None and r["success"] else None for r in results]
    todo = [i for i, r in enumerate(results) if r is None]
    from tqdm import tqdm

    with tqdm(total=len(profiles), initial=len(profiles) - len(todo), desc="bounds", unit="fault",
              disable=not progress) as bar:
        for i, result in _completed(cfgs, profiles, todo, workers, scheduler, bar.write, worker_timeout):
            if isinstance(result, Lost):
                record = results[i] = _lost_record(cfgs[i], profiles[i], result)
            else:  # stored as each finishes: a killed run keeps what is done
                record = results[i] = _store(cache, *result)
            bar.update(1)
            if not record["success"]:
                bar.write(f"{record['name']}: {record['status']}")
    return results  # type: ignore[return-value]


def load_trajectory(record: dict[str, Any]) -> dict[str, np.ndarray]:
    """The replayed trajectory of a record (``eta``, ``u``, ``d``, ``signals``, ``eta_nlp``).

    Raises ValueError naming the file when it is not the one recorded (``trajectory_sha256``).
    """
    if not record.get("trajectory"):
        raise ValueError(f"bound {record.get('name')!r} has no trajectory (status {record.get('status')!r})")
    problem = npz_problem(record["trajectory"], sha256=record.get("trajectory_sha256"))
    if problem:
        raise ValueError(f"bound {record.get('name')!r}: trajectory {record['trajectory']}: {problem}")
    with np.load(record["trajectory"]) as data:
        return {k: data[k] for k in data.files}


def timing_summary(records: list[dict[str, Any]]) -> dict[str, float]:
    """Median, p95 and max of ``solve_time`` over records that have one, s."""
    t = np.array([r["solve_time"] for r in records if "solve_time" in r])
    if t.size == 0:
        return {}
    return {"solve_time_median": float(np.median(t)), "solve_time_p95": float(np.percentile(t, 95)),
            "solve_time_max": float(t.max()), "n": int(t.size)}
