"""``afe bounds``: offline OCP bounds of a fault set (parallel, cached, resumable)."""

from __future__ import annotations

import argparse
import os
import sys

from afe.common import MAX_STEPS, add_common, bounded_int, config_from, max_workers, out_dir, print_json, seconds
from ocp.runtime.atomic import atomic_write
from ocp.optimal.bounds import bound_profiles, default_cache, timing_summary
from ocp.runtime.executor import WORKER_TIMEOUT
from ocp.runtime.jsonio import dumps
from ocp.model.params import Config
from ocp.model.scenarios import Profile, fault_set, parse_profile, test_profile

SETS = ("train", "heldout", "test")
#: figures of ``--json`` per fault, besides the replayed metrics
FIELDS = ("name", "status", "success", "iterations", "solve_time", "nlp_cost", "replay_cost", "smoothing_gap",
          "replay_max_dv_dc", "base_cost", "u_max_abs", "retries")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bounds", help="offline OCP bounds of a fault set with Ipopt",
                       description="Offline OCP bounds (non-causal optimal u, replayed on the exact model) of a "
                                   "fault set. Results are cached per configuration and fault in --out, so an "
                                   "interrupted run resumes; failed solves are recorded with their Ipopt status.")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--set", choices=SETS, default="heldout", help="fault set (default heldout)")
    what.add_argument("--profile", action="append", metavar="SPEC",
                      help="a profile as in afe simulate --profile (repeatable) instead of a set")
    p.add_argument("--steps", type=bounded_int(1, MAX_STEPS),
                   help=f"horizon for --profile given by events (default scenarios.horizon; at most {MAX_STEPS})")
    p.add_argument("--limit", type=int, metavar="N", help="only the first N faults of the set")
    p.add_argument("--workers", type=bounded_int(1, max_workers, " (4 per CPU)"), default=os.cpu_count() or 1,
                   help="local worker processes, at most 4 per CPU and used up to the number of faults "
                        "(default: CPU count)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address, e.g. tcp://host:8786 "
                                                          "(workers: dask worker --nthreads 1)")
    p.add_argument("--worker-timeout", type=seconds, default=WORKER_TIMEOUT, metavar="S",
                   help=f"with --scheduler: seconds to wait while no worker is connected before the faults left "
                        f"are reported as not run (default {WORKER_TIMEOUT:g})")
    p.add_argument("--resume", action="store_true",
                   help="solve again the faults whose cached solve failed (their retries included); reuse the "
                        "cached successes")
    add_common(p, out_default=str(default_cache()))
    p.set_defaults(func=run)


def _profiles(args: argparse.Namespace, cfg: Config) -> tuple[str, list[Profile]]:
    if args.profile:
        return "profiles", [parse_profile(spec, cfg, args.steps) for spec in args.profile]
    profiles = [test_profile(cfg)] if args.set == "test" else fault_set(cfg, args.set)
    if args.limit is not None:
        if args.limit < 1:
            raise ValueError(f"--limit {args.limit} is invalid: must be >= 1")
        profiles = profiles[:args.limit]
    return args.set, profiles


def run(args: argparse.Namespace) -> int:
    cfg = config_from(args)
    label, profiles = _profiles(args, cfg)
    out = out_dir(args)
    records = bound_profiles(cfg, profiles, workers=args.workers, scheduler=args.scheduler, cache=out,
                             force=args.force, retry_failed=args.resume, worker_timeout=args.worker_timeout)
    failures = [{"name": r["name"], "status": r["status"], "retries": r.get("retries", [])}
                for r in records if not r["success"]]
    summary = {"set": label, "n": len(records), "failed": len(failures),
               "retried": sum(bool(r.get("retries")) for r in records), **timing_summary(records)}
    # the summary is derived from the cache entries, so rewriting it loses nothing
    summary_path = out / f"summary_{label}.json"
    atomic_write(summary_path, lambda tmp: tmp.write_text(dumps({"summary": summary, "records": records}, indent=1)))
    if args.json:
        print_json({"summary": summary, "failures": failures,
                    "bounds": [{**{k: r.get(k) for k in FIELDS}, "metrics": r.get("metrics")} for r in records]},
                   args)
        return _exit(records)
    print(f"{'fault':>14s} {'status':>24s} {'it':>4s} {'time s':>7s} {'bound':>10s} {'base':>10s} "
          f"{'v_dc min':>9s} {'base min':>9s} {'outside s':>9s}")
    for r in records:
        m, b = r.get("metrics") or {}, r.get("base_metrics") or {}
        print(f"{r['name']:>14s} {r['status'][:24]:>24s} {r.get('iterations', -1):>4d} {r.get('solve_time', 0):7.2f} "
              f"{r.get('replay_cost', float('nan')):10.3g} {r.get('base_cost', float('nan')):10.3g} "
              f"{m.get('v_dc_min', float('nan')):9.1f} {b.get('v_dc_min', float('nan')):9.1f} "
              f"{m.get('time_outside_band', float('nan')):9.4f}")
    print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in summary.items()))
    for f in failures:
        tried = "; ".join(f"from {r['from']}, {r['max_iter']} iterations: {r['status']}" for r in f["retries"])
        print(f"failed: {f['name']}: {f['status']}" + (f" (retried {tried})" if tried else "")
              + "; afe bounds --resume solves it again")
    print(f"wrote {summary_path}")
    return _exit(records)


def _names(names: list[str]) -> str:
    return f"{', '.join(names[:5])}{', ...' if len(names) > 5 else ''}"


def _exit(records: list[dict]) -> int:
    """1 when a fault has no bound (its solve failed, or its worker was lost; named on stderr), else 0:
    as ``afe compare`` exits 1 when a run failed."""
    lost = [r["name"] for r in records if r.get("lost")]
    failed = [r["name"] for r in records if not r["success"] and not r.get("lost")]
    if lost:
        print(f"afe bounds: {len(lost)} faults not run ({_names(lost)}); the others are kept; run again to "
              "compute them", file=sys.stderr)
    if failed:
        print(f"afe bounds: {len(failed)} of {len(records)} solves failed ({_names(failed)}); the others are "
              "kept; afe bounds --resume solves them again", file=sys.stderr)
    return 1 if lost or failed else 0
