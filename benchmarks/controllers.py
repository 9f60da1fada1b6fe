"""Per-step computation time of every online controller, in one process, against the period h.

Run: ``.venv/bin/python benchmarks/controllers.py [--out FILE.json] [--horizons 10,20,40]``.

On the first fault of the test profile (``test_first``, 3000 steps), one controller after the
other in this process, each through the one closed-loop driver (:func:`ocp.control.driver.run`, which
owns the timing):

- base: the PI cascade's law (:class:`ocp.control.cascades.Cascade`), C;
- rPB: :class:`rpb.export.RpbController` (window, REN, MLP, internal model), Python and C;
- Ipopt NMPC (``mpc``, causal) on its first ``--mpc-steps`` steps (default 600: 300 before the
  fault and 300 into it; a full run takes minutes);
- ``mpc-rti`` (causal) for each horizon of ``--horizons``: Python and C paths; the feedback phase
  alone (the latency from the measurement to ``u``) and the preparation (the whole step minus the
  feedback, per step) on the C path.

"C" is the generated code called from Python through ``ctypes``; "C, no Python" is the whole step of the
same run in a generated C program (:func:`ocp.runtime.codegen.time_in_c`, the driver's ``time_program``:
per step the least of :data:`ocp.control.driver.PROGRAM_RUNS` runs), the time a target processor of this
kind would see. Prints, per controller and path, median, p95 and worst step in us, the median and p95 as
ratios to h and the median as a ratio to the median of mpc-rti's C path at the first horizon; ``--out``
writes the same as JSON. Timings on a shared machine are noisy: compare medians, and rerun on a quiet
machine for the record.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from compare.run.scenarios import family
from ocp.control import driver
from ocp.control.cascades import Cascade
from ocp.control.mpc import Mpc
from ocp.control.rti.controller import Rti
from ocp.model.metrics import step_time_summary, trajectory_metrics
from ocp.model.params import Config
from ocp.model.steady_state import operating_point
from ocp.runtime import codegen
from rpb.checkpoint import load_model
from rpb.export import SHIPPED, RpbController


def _row(results: dict[str, Any], name: str, st: np.ndarray | None, h: float, **extra: Any) -> None:
    if st is not None and np.size(st):
        results[name] = {**step_time_summary(st, h, "t"), "steps": int(np.size(st)), **extra}


def _rows(results: dict[str, Any], name: str, tr: dict[str, np.ndarray], cfg: Config, **extra: Any) -> None:
    """The timing rows of one run: its path, its feedback phase and preparation, its C program."""
    h = cfg.drive.h
    m = trajectory_metrics(tr, cfg)
    q = {"v_dc_min": m["v_dc_min"], "time_above_i_max": m["time_above_i_max"], **extra}
    if "solver_success" in tr:
        q["failed"] = int((~tr["solver_success"]).sum())
    c = "step_time_c" in tr
    _row(results, f"{name}, {'C' if c else 'Python'}", tr["step_time"], h, **q)
    if "step_time_feedback" in tr:
        _row(results, f"{name}, {'C' if c else 'Python'}, feedback (latency)", tr["step_time_feedback"], h, **q)
        _row(results, f"{name}, {'C' if c else 'Python'}, preparation (step - feedback)",
             tr["step_time"] - tr["step_time_feedback"], h, **q)
    _row(results, f"{name}, C, no Python", tr.get("step_time_c_program"), h, **q)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--horizons", default="10,20,40", help="mpc-rti horizons (default 10,20,40)")
    ap.add_argument("--mpc-steps", type=int, default=600, help="steps of the Ipopt NMPC (default 600)")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args()
    cfg = Config()
    h = cfg.drive.h
    sc = family(cfg, "test_first")[0]
    prof, eta0 = sc.profile, operating_point(cfg)
    results: dict[str, Any] = {}
    if codegen.compiler() is None:
        print("no C compiler: the C rows are missing")

    _rows(results, "base", driver.run(Cascade(cfg), cfg, prof, eta0, time_program=True), cfg)
    model = load_model(SHIPPED, cfg)
    for path in ("python", "c"):
        if path == "c" and codegen.compiler() is None:
            continue
        _rows(results, "rpb", driver.run(RpbController(model, cfg, path=path), cfg, prof, eta0,
                                         time_program=path == "c"), cfg)

    # Ipopt NMPC on the first steps
    cut = dataclasses.replace(prof, steps=args.mpc_steps,
                              faults=tuple(dataclasses.replace(f, end=min(f.end, args.mpc_steps))
                                           for f in prof.faults if f.start < args.mpc_steps))
    t0 = time.perf_counter()
    _rows(results, f"mpc (Ipopt, N={cfg.mpc.horizon})", driver.run(Mpc(cfg, oracle=False), cfg, cut, eta0), cfg)
    print(f"Ipopt NMPC: {time.perf_counter() - t0:.0f} s")

    # mpc-rti per horizon
    horizons = [int(x) for x in args.horizons.split(",")]
    for n in horizons:
        c = cfg.replace(rti=dataclasses.replace(cfg.rti, horizon=n))
        t0 = time.perf_counter()
        Rti(c, False)  # builds and compiles
        build = time.perf_counter() - t0
        for path in ("python", "c"):
            if path == "c" and codegen.compiler() is None:
                continue
            tr = driver.run(Rti(c, False, path=path), c, prof, eta0, time_program=path == "c")
            _rows(results, f"mpc-rti (N={n})", tr, c, build_s=build)

    ref_key = f"mpc-rti (N={horizons[0]}), C"
    ref = results.get(ref_key, {}).get("t_median")
    print(f"\nper-step time on {sc.name} ({prof.steps} steps), h = {1e6 * h:.0f} us; "
          f"{platform.machine()}, {platform.node()}")
    print(f"{'controller, path':36s} {'median':>9s} {'p95':>9s} {'worst':>9s} {'med/h':>7s} {'p95/h':>7s} "
          f"{'/' + ref_key:>12s}  quality")
    for name, r in results.items():
        qual = ", ".join(f"{k} {v:.4g}" for k, v in r.items() if k in ("v_dc_min", "time_above_i_max", "failed"))
        rel = f"{r['t_median'] / ref:12.3f}" if ref else f"{'-':>12s}"
        print(f"{name:36s} {1e6 * r['t_median']:9.1f} {1e6 * r['t_p95']:9.1f} {1e6 * r['t_max']:9.1f} "
              f"{r['t_ratio']:7.3f} {r['t_p95_ratio']:7.3f} {rel}  {qual}")
    if args.out:
        Path(args.out).write_text(json.dumps({"h": h, "machine": platform.machine(), "results": results}, indent=1, allow_nan=False))


if __name__ == "__main__":
    main()
