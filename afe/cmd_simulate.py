"""``afe simulate``: run one controller on one profile; trajectory (npz), figure, metrics."""

from __future__ import annotations

import argparse

import numpy as np

from afe.common import MAX_STEPS, add_common, bounded_int, config_from, out_dir, print_json, refuse_overwrite, save_npz
from compare import controllers as registry
from ocp.figures import plot_trajectories
from ocp.metrics import STEP_TIME_KEYS, step_time_summary, trajectory_metrics
from ocp.scenarios import parse_profile
from ocp.steady_state import initial_state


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
    save_npz(paths[0], **traj)
    plot_trajectories({args.controller: traj}, cfg, paths[1], title=f"{args.controller} on {profile.name}")
    if args.json:
        print_json(metrics, args)
    else:
        for k, v in metrics.items():
            print(f"{k:>22s}  {v:.6g}")
        print(f"wrote {paths[0]} and {paths[1]}")
    return 0
