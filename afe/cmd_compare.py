"""``afe compare``: every controller on the same scenarios; writes the report (``reports/``)."""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from afe.common import add_common, config_from, print_json
from compare.report import REPORT_FILES, jsonable, write_report
from compare.scenarios import FAMILIES, family, select
from compare.suite import COSTLY, OCP, TRAJ_SCENARIOS, RunFolder, Task, available_controllers, run_key, run_suite
from ocp.params import Config
from ocp.scenarios import test_profile

#: the costly controllers' scenarios on the shipped defaults, chosen to fit the 10-minute budget
DEFAULT_COSTLY = "test_first,heldout:0-2"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="every controller on the same faults; writes the report",
                       description="Run controllers x scenarios, resumably, and write report.md, metrics.csv, "
                                   "metrics.json and figures. Finished runs are kept under OUT/runs/KEY/ and "
                                   "reused; an existing report is replaced only with --force (otherwise the "
                                   "new one goes into the run folder).")
    p.add_argument("--controllers", help="comma-separated, from base, rpb, mpc, mpc-oracle, ocp "
                                         "(default: every one that is available)")
    p.add_argument("--scenarios", default=",".join(FAMILIES),
                   help="scenarios of the cheap controllers: FAMILY or FAMILY:I-J, comma-separated; families: "
                        f"{', '.join(FAMILIES)} (default: all)")
    p.add_argument("--costly-scenarios", default=DEFAULT_COSTLY,
                   help=f"scenarios of {', '.join(COSTLY)} (default: {DEFAULT_COSTLY})")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="worker processes, 1 runs in this process (default: the number of CPUs)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask scheduler at ADDRESS instead")
    p.add_argument("--checkpoint", metavar="FILE", type=Path, help="rPB checkpoint (default: the shipped one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common(p, out_default="reports")
    p.set_defaults(func=run)


def _controllers(spec: str | None, checkpoint: Path | None) -> tuple[list[str], list[str]]:
    """Chosen controllers and notes on those left out."""
    status = available_controllers(checkpoint)
    if spec is None:
        return [c for c, s in status.items() if s == "ok"], \
            [f"`{c}` is not in this run: {s}" for c, s in status.items() if s != "ok"]
    chosen = [c.strip() for c in spec.split(",") if c.strip()]
    for c in chosen:
        if c not in status:
            raise ValueError(f"unknown controller {c!r}; valid: {', '.join(status)}")
        if status[c] != "ok":
            raise ValueError(f"controller {c!r} is {status[c]}")
    return chosen, []


def _tasks(cfg: Config, controllers: list[str], specs: str, costly: str) -> list[Task]:
    cheap_sc = select(cfg, specs.split(","))
    costly_sc = select(cfg, costly.split(","))
    tasks = []
    for c in controllers:
        for sc in costly_sc if c in COSTLY else cheap_sc:
            if c == OCP and sc.plant:
                continue  # the bound is computed on the model, mismatch has no bound
            tasks.append(Task(c, sc))
    return tasks


def _scenario_rows(cfg: Config, tasks: list[Task]) -> list[list[Any]]:
    rows = []
    for fam in FAMILIES:
        names = list(dict.fromkeys(t.scenario.name for t in tasks if t.scenario.family == fam))
        if names:
            rows.append([fam, f"{len(names)} of {len(family(cfg, fam))}",
                         next(t.scenario for t in tasks if t.scenario.name == names[0]).describe()])
    return rows


def _notes(controllers: list[str], args: argparse.Namespace) -> list[str]:
    """What a reader needs to know about this run's choices."""
    costly = [c for c in controllers if c in COSTLY]
    return [f"Controllers: {', '.join(controllers)}. "
            f"{', '.join(costly) if costly else 'The costly controllers (' + ', '.join(COSTLY) + ')'} run on "
            f"`{args.costly_scenarios}` only: a run of theirs costs minutes, and this default keeps the whole "
            f"suite within 10 minutes on 2 cores. The others run on `{args.scenarios}`.",
            "Mismatch scenarios: the plant's C or L is off by the factor shown; every controller keeps the "
            "nominal model; the initial state is the mismatched plant's own operating point; the OCP bound "
            "is not computed for them.",
            "Residuals compare each run with the base controller's run on the same scenario; "
            "`residual_v_dc` is the largest difference over the last grid period of the horizon. The base "
            "controller needs about a second to bring v_dc back after a deep fault, so on the 2000-step "
            "scenarios the residual mostly measures how much faster a controller recovers; the test profile, "
            "with 1.45 s between its faults, is where convergence to the same trajectory is checked (claims)."]


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    cfg = config_from(args)
    controllers, missing = _controllers(args.controllers, args.checkpoint)
    if "base" not in controllers:
        raise ValueError("the base controller is needed (residuals, claims); add it to --controllers")
    tasks = _tasks(cfg, controllers, args.scenarios, args.costly_scenarios)
    out = Path(args.out)
    options = {"rpb": {"checkpoint": str(args.checkpoint)}} if args.checkpoint else {}
    folder = RunFolder(out, run_key(cfg, [args.checkpoint] if args.checkpoint else []))
    target = out
    if not args.force and any((out / f).exists() for f in REPORT_FILES):
        target = folder.path
        print(f"afe compare: {out / 'report.md'} exists; writing the new report into {target} "
              "(use --force to replace it)", file=sys.stderr)
    resumed = sum(folder.done(t) for t in tasks)
    records = run_suite(cfg, tasks, folder, workers=args.workers, scheduler=args.scheduler,
                        progress=not args.no_progress, options=options)
    trajs: dict[str, dict] = {}
    for t in tasks:
        if t.scenario.name in TRAJ_SCENARIOS:
            tr = folder.trajectory(t)
            if tr is not None:
                trajs.setdefault(t.scenario.name, {})[t.controller] = tr
    command = (f"afe compare --controllers {','.join(controllers)} --scenarios {args.scenarios} "
               f"--costly-scenarios {args.costly_scenarios}"
               + (f" --checkpoint {args.checkpoint}" if args.checkpoint else ""))
    meta = {"command": command, "run_time_s": time.perf_counter() - t0,
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {args.workers} workers"
            + (f", Dask {args.scheduler}" if args.scheduler else ""),
            "run_key": folder.key, "computed": len(tasks) - resumed, "resumed": resumed,
            "notes": _notes(controllers, args) + missing, "scenarios": _scenario_rows(cfg, tasks)}
    target.mkdir(parents=True, exist_ok=True)
    paths = write_report(records, trajs, cfg, test_profile(cfg), target, meta)
    if args.json:
        print_json({"meta": meta, "records": jsonable(records), "files": [str(p) for p in paths]})
    else:
        print((target / "report.md").read_text().split("## First fault")[0])
        print(f"wrote {len(paths)} files under {target} in {time.perf_counter() - t0:.0f} s")
    failed = [f"{r['controller']} on {r['scenario']}" for r in records if "error" in r]
    if failed:
        print(f"afe compare: {len(failed)} runs failed ({', '.join(failed[:5])}...); see the report; "
              "run again to retry them", file=sys.stderr)
        return 1
    return 0
