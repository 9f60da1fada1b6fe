"""Figures of the OCP-bound and MPC issue: bound trajectories, solve times, MPC cost and timing.

Run: ``.venv/bin/python benchmarks/bounds.py [--heldout N] [--train N] [--workers W] [--mpc-steps S]
[--out DIR]``. Prints one JSON document; figures (PNG) of the bound and MPC
trajectories against the base controller go to ``--out``. Bounds are cached
(``--cache``, default ``ocp.optimal.bounds.default_cache()``), so a rerun is quick; set
``--cache`` to an empty folder to time the solves again.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from compare.run.scenarios import family
from ocp.optimal.bounds import bound_profiles, default_cache, load_trajectory, timing_summary
from ocp.model.closed_loop import simulate
from ocp.analysis.figures import plot_trajectories
from ocp.model.metrics import step_time_summary, trajectory_metrics
from ocp.control import driver
from ocp.control.mpc import Mpc
from ocp.model.params import Config
from ocp.model.scenarios import Fault, Profile, disturbance, fault_set, phase_drop
from ocp.model.steady_state import operating_point

KEYS = ("cost", "v_dc_min", "time_outside_band", "longest_violation", "i_g_max", "time_above_i_max")


def _first_fault(cfg: Config) -> Profile:
    """The first fault of the test profile with 760 steps of recovery (3000 steps): ``test_first`` of the compare suite."""
    return family(cfg, "test_first")[0].profile


def _figures(rec: dict) -> dict:
    return {"bound": {k: rec["metrics"][k] for k in KEYS}, "base": {k: rec["base_metrics"][k] for k in KEYS},
            "status": rec["status"], "solve_time": rec.get("solve_time"), "nlp_cost": rec.get("nlp_cost"),
            "smoothing_gap": rec.get("smoothing_gap"), "u_max_abs": rec.get("u_max_abs")}


def _cut(profile: Profile, steps: int) -> Profile:
    """``profile`` cut (or extended) to ``steps``, keeping the events inside it."""
    faults = tuple(Fault(f.start, min(f.end, steps), f.depth, f.kind) for f in profile.faults if f.start < steps)
    return Profile(steps, faults, name=profile.name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--heldout", type=int, default=100, help="held-out faults to time (default all 100)")
    ap.add_argument("--train", type=int, default=0, help="training faults to bound (default 0; 300 = all)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--mpc-steps", type=int, default=4000, help="steps of the first test fault run by the MPC")
    ap.add_argument("--cache", default=str(default_cache()))
    ap.add_argument("--out", default="results/benchmarks/bounds")
    args = ap.parse_args()
    cfg = Config()
    eta0 = operating_point(cfg)
    out = Path(args.out)
    report: dict = {}

    cases = [_first_fault(cfg), phase_drop(2000, 300, 1500, 1.0, "phase_c")]  # 1200 steps = 300 ms
    for rec, prof in zip(bound_profiles(cfg, cases, workers=1, cache=args.cache, progress=False), cases):
        report[prof.name] = _figures(rec)
        tr = load_trajectory(rec)
        base = simulate(cfg, eta0, disturbance(prof, cfg.drive))
        plot_trajectories({"base": base, "OCP bound": tr}, cfg, out / f"bound_{prof.name}.png",
                          title=f"OCP bound on {prof.name}")

    for name, n in (("heldout", args.heldout), ("train", args.train)):
        if n:
            t0 = time.perf_counter()
            recs = bound_profiles(cfg, fault_set(cfg, name)[:n], workers=args.workers, cache=args.cache,
                                  progress=True)
            report[f"{name}_set"] = {**timing_summary(recs), "wall_time": time.perf_counter() - t0,
                                     "workers": args.workers, "failed": sum(not r["success"] for r in recs),
                                     "bound_cost_mean": float(np.mean([r["replay_cost"] for r in recs])),
                                     "base_cost_mean": float(np.mean([r["base_cost"] for r in recs])),
                                     "bound_time_outside_band_max": max(r["metrics"]["time_outside_band"]
                                                                        for r in recs)}

    if args.mpc_steps:
        prof = _cut(_first_fault(cfg), args.mpc_steps)
        trajs = {}
        for oracle in (False, True):
            label = "mpc-oracle" if oracle else "mpc"
            tr = driver.run(Mpc(cfg, oracle), cfg, prof, eta0)
            st = tr["step_time"]
            m = trajectory_metrics(tr, cfg)
            report[f"{label}_{prof.name}"] = {
                **{k: m[k] for k in KEYS}, **step_time_summary(st, cfg.drive.h),
                "solver_success_fraction": float(tr["solver_success"].mean())}
            trajs[label] = tr
        plot_trajectories(trajs, cfg, out / f"mpc_{prof.name}.png", title=f"NMPC on {prof.name}")
    print(json.dumps(report, indent=1, allow_nan=False))


if __name__ == "__main__":
    main()
