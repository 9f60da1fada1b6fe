"""``afe compare``: every controller on the same scenarios; writes the report (``reports/``)."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from afe.common import add_common, bounded_int, config_from, max_workers, out_dir, print_json, seconds
from compare.run import controllers as registry
from compare.report.plan import DEFAULT_COSTLY, build_tasks, choose, notes, parse_options, scenario_rows
from compare.report import rounding
from compare.report.document import REPORT_FILES, write_report
from compare.run.scenarios import FAMILIES
from compare.run.suite import TRAJ_SCENARIOS, RunFolder, run_key, run_suite
from ocp.runtime.executor import WORKER_TIMEOUT
from ocp.model.params import Config
from ocp.model.scenarios import test_profile


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("compare", help="every controller on the same faults; writes the report",
                       description="Run controllers x scenarios, resumably, and write report.md, metrics.csv, "
                                   "metrics.json and figures. Finished runs are kept under OUT/runs/KEY/ and "
                                   "reused. An existing report is replaced only with --force, or when it is an "
                                   "incomplete report (with failed runs) of the same run key, which this run "
                                   "retries; otherwise the new one goes into the run folder.")
    p.add_argument("--controllers", help=f"comma-separated, from {', '.join(registry.REGISTRY)} "
                                         "(default: every one that is available)")
    p.add_argument("--scenarios", default=",".join(FAMILIES),
                   help="scenarios of the cheap controllers: FAMILY or FAMILY:I-J, comma-separated; families: "
                        f"{', '.join(FAMILIES)} (default: all)")
    p.add_argument("--costly-scenarios", default=DEFAULT_COSTLY,
                   help=f"scenarios of {', '.join(c.name for c in registry.REGISTRY.values() if c.costly)} "
                        f"(default: {DEFAULT_COSTLY})")
    p.add_argument("--workers", type=bounded_int(1, max_workers, " (4 per CPU)"), default=os.cpu_count() or 1,
                   help="worker processes, 1 runs in this process; at most 4 per CPU, used up to the number of runs "
                        "(default: the number of CPUs)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="run on the Dask scheduler at ADDRESS instead")
    p.add_argument("--worker-timeout", type=seconds, default=WORKER_TIMEOUT, metavar="S",
                   help=f"with --scheduler: seconds to wait while no worker is connected before the runs left are "
                        f"reported as not run (default {WORKER_TIMEOUT:g})")
    p.add_argument("--checkpoint", metavar="FILE", type=Path,
                   help="rPB checkpoint (default: the shipped one); short for --option rpb.checkpoint=FILE")
    p.add_argument("--option", metavar="NAME.KEY=VALUE", action="append", default=[],
                   help="an option of one controller's runner, e.g. rpb.checkpoint=FILE (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common(p, out_default="reports")
    p.set_defaults(func=run)


def _check_gains(path: Path, cfg: Config) -> None:
    from ocp.control.cascades import gains_file

    gains_file(path)


def _check_checkpoint(path: Path, cfg: Config) -> None:
    from rpb.checkpoint import load_controller  # torch only when a checkpoint is given

    load_controller(path, cfg)


#: runner options whose value is a file, and the check it passes before any run (it raises naming the file)
FILE_OPTIONS = {"checkpoint": _check_checkpoint, "gains": _check_gains}


def check_option_files(options: dict[str, dict[str, Any]], cfg: Config, checkpoint: Path | None = None) -> None:
    """Refuse, before any run, an option naming a file that is missing or does not hold what it claims
    (FileNotFoundError, ConfigError or ValueError naming the option and the file)."""
    for name, opts in options.items():
        for key, value in opts.items():
            if key not in FILE_OPTIONS:
                continue
            flag = "--checkpoint" if checkpoint is not None and name == "rpb" and key == "checkpoint" \
                else f"--option {name}.{key}"
            if not Path(value).is_file():
                raise FileNotFoundError(f"{flag} {value}: no such file")
            FILE_OPTIONS[key](Path(value), cfg)


def incomplete_report(out: Path, key: str) -> bool:
    """Whether the report in ``out`` is one of the run key ``key`` with failed runs (its ``metrics.json``
    says so): a retry of that suite completes it in place."""
    try:
        data = json.loads((out / "metrics.json").read_text())
        return data["meta"]["run_key"] == key and any("error" in r for r in data["records"])
    except (OSError, ValueError, KeyError, TypeError):
        return False


def run(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    cfg = config_from(args)
    options = parse_options([*args.option, *([f"rpb.checkpoint={args.checkpoint}"] if args.checkpoint else [])])
    check_option_files(options, cfg, args.checkpoint)
    controllers, missing = choose(args.controllers, options)
    tasks = build_tasks(cfg, controllers, args.scenarios, args.costly_scenarios)
    out = out_dir(args)
    folder = RunFolder(out, run_key(cfg, options))
    target = out
    # an existing report is kept, except an incomplete one of this same suite: the retry completes it there
    if not args.force and any((out / f).exists() for f in REPORT_FILES) and not incomplete_report(out, folder.key):
        target = folder.path
        print(f"afe compare: {out / 'report.md'} exists; writing the new report into {target} "
              "(use --force to replace it)", file=sys.stderr)
    resumed = sum(folder.done(t) for t in tasks)
    records = run_suite(cfg, tasks, folder, workers=args.workers, scheduler=args.scheduler,
                        progress=not args.no_progress, options=options, worker_timeout=args.worker_timeout)
    trajs: dict[str, dict] = {}
    for t in tasks:
        if t.scenario.name in TRAJ_SCENARIOS:
            tr = folder.trajectory(t)
            if tr is not None:
                trajs.setdefault(t.scenario.name, {})[t.controller] = tr
    command = (f"afe compare --controllers {','.join(controllers)} --scenarios {args.scenarios} "
               f"--costly-scenarios {args.costly_scenarios}"
               + "".join(f" --option {n}.{k}={v}" for n, o in options.items() for k, v in o.items()))
    meta = {"command": command, "run_time_s": time.perf_counter() - t0,
            "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {args.workers} workers"
            + (f", Dask {args.scheduler}" if args.scheduler else ""),
            "run_key": folder.key, "computed": len(tasks) - resumed, "resumed": resumed,
            "notes": notes(controllers, args.scenarios, args.costly_scenarios) + missing,
            "scenarios": scenario_rows(cfg, tasks), "rounding": rounding.load(out / rounding.FILE, folder.key)}
    target.mkdir(parents=True, exist_ok=True)
    paths = write_report(records, trajs, cfg, test_profile(cfg), target, meta)
    if args.json:
        print_json({"meta": meta, "records": records, "files": [str(p) for p in paths]}, args)
    else:
        print((target / "report.md").read_text().split("## First fault")[0])
        print(f"wrote {len(paths)} files under {target} in {time.perf_counter() - t0:.0f} s")
    failed = [f"{r['controller']} on {r['scenario']}" for r in records if "error" in r]
    if failed:
        print(f"afe compare: {len(failed)} runs failed ({', '.join(failed[:5])}...); see the report; "
              "run again to retry them", file=sys.stderr)
        return 1
    return 0
