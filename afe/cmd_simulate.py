"""``afe simulate``: run one controller on one profile; trajectory (npz), figure, metrics."""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from afe.common import MAX_STEPS, add_common, bounded_int, config_from, out_dir, print_json, refuse_overwrite, save_npz
from compare.run import controllers as registry
from compare.run.metrics import protection_trips
from ocp.analysis.figures import plot_trajectories
from ocp.model.metrics import STEP_TIME_KEYS, step_time_summary, trajectory_metrics
from ocp.model.params import Config
from ocp.model.scenarios import parse_profile
from ocp.model.steady_state import initial_state


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate a controller on a profile",
                       description="Simulate a controller on a grid profile from the steady state of its load.")
    p.add_argument("--controller", default="base", choices=registry.closed_loop())
    p.add_argument("--profile", default="test",
                   help="test | balanced | train|heldout|robust|robust_heldout:N | "
                        "phase_a|phase_b|phase_c|two_phase|symmetric:START:END:DEPTH[:LOAD] "
                        "| load:START:END:FRACTION (default: test)")
    p.add_argument("--steps", type=bounded_int(1, MAX_STEPS),
                   help=f"horizon for profiles given by events (default scenarios.horizon; at most {MAX_STEPS})")
    p.add_argument("--checkpoint", metavar="FILE", help="rPB checkpoint (default: the shipped one)")
    add_common(p, out_default="results/simulate")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = config_from(args)
    profile = parse_profile(args.profile, cfg, args.steps)
    stem = f"{profile.name}_{args.controller}"
    if args.checkpoint:
        from afe.cmd_compare import check_option_files

        check_option_files({"rpb": {"checkpoint": args.checkpoint}}, cfg, args.checkpoint)
    out = out_dir(args)
    paths = [out / f"{stem}.npz", out / f"{stem}.png"]
    refuse_overwrite(paths, args.force)
    options = {"checkpoint": args.checkpoint} if args.checkpoint else {}
    traj = registry.runner(args.controller)(cfg, profile, initial_state(cfg, profile), **options)
    metrics = trajectory_metrics(traj, cfg)
    for key in STEP_TIME_KEYS:
        if key in traj and np.size(traj[key]):
            metrics.update(step_time_summary(traj[key], cfg.drive.h, key))
    metrics.update(protection_trips(traj, cfg))
    save_npz(paths[0], **traj)
    plot_trajectories({args.controller: traj}, cfg, paths[1], title=f"{args.controller} on {profile.name}")
    if args.json:
        print_json(metrics, args)
    else:
        for k, v in metrics.items():
            print(f"{k:>22s}  {'-' if v is None else format(v, '.6g')}")
        print(f"wrote {paths[0]} and {paths[1]}")
    if metrics["tripped"]:
        print(f"afe simulate: the run TRIPPED the drive's protection at step {metrics['trip_step']}: "
              + _trip_text(metrics, cfg), file=sys.stderr)
    return 0


def _trip_text(m: dict[str, Any], cfg: Config) -> str:
    """Which limits a tripped run passed, and first when (steps of :func:`compare.run.metrics.protection_trips`)."""
    p, lim = cfg.drive, cfg.protection
    what = []
    if m["trip_step_i_g"] is not None:
        what.append(f"|i_g| above {lim.i_trip:g} i_max = {lim.i_trip * p.i_max:.0f} A from step {m['trip_step_i_g']}")
    if m["trip_step_v_dc"] is not None:
        what.append(f"v_dc above {lim.v_dc_trip:g} v_ref = {lim.v_dc_trip * p.v_ref:.0f} V from step "
                    f"{m['trip_step_v_dc']}")
    return "; ".join(what) + " (limits: [protection] of the configuration)"
