"""Per-step computation time of every online controller, in one process, against the period h.

Run: ``.venv/bin/python benchmarks/controllers.py [--out FILE.json] [--horizons 10,20,40]``.

On the first fault of the test profile (``test_first``, 3000 steps), one controller after the
other in this process:

- base: the PI cascade (one step of :func:`ocp.pi_cascade.pi_cascade` as a CasADi Function),
  Python (CasADi SX from Python) and C;
- rPB: :func:`rpb.export.controller_function` (REN, MLP, internal model), Python and C;
- Ipopt NMPC (``mpc``, causal) on its first ``--mpc-steps`` steps (default 600: 300 before the
  fault and 300 into it; a full run takes minutes);
- ``mpc-rti`` (causal) for each horizon of ``--horizons``: the closed loop on the C path, with
  the Python path timed on the same steps (``rti.python_steps`` = all); in C without Python the whole
  step, the feedback phase alone (the latency from the measurement to ``u``: the QP at the new initial
  state, on the memories the whole step carried, first ``--feedback-steps`` steps) and the preparation
  (the whole step minus the feedback, per step).

"C" is the generated code called from Python through ``ctypes`` (what the suite measures; for
``mpc-rti`` each step's time is the least of its timing in the loop and ``rti.timing_replays`` replays);
"C, no Python" replays the same inputs in a generated C program (:func:`ocp.codegen.time_in_c`),
the time a target processor of this kind would see. Prints, per controller and path, median,
p95 and worst step in us, the median and p95 as ratios to h and the median as a ratio to the
median of mpc-rti's C path at the first horizon; ``--out`` writes the same as JSON. Timings on
a shared machine are noisy: compare medians, and rerun on a quiet machine for the record.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from compare.scenarios import family
from ocp import codegen
from ocp.backends import CASADI
from ocp.metrics import step_time_summary, trajectory_metrics
from ocp.mpc import mpc_rollout
from ocp.grid_predictor import sequence_estimates
from ocp.mpc_rti import mpc_rti_rollout, program_step_times, rti_controller
from ocp.params import Config
from ocp.pi_cascade import pi_cascade
from ocp.scenarios import disturbance
from ocp.steady_state import operating_point
from rpb.checkpoint import load_model
from rpb.export import SHIPPED, controller_c, controller_function, run_rpb


def _base_function(cfg: Config) -> ca.Function:
    """The PI cascade alone: ``base(eta[10], d[3]) -> (m_g[2], controller states at t+1 [6], tau_m)``."""
    eta, d = ca.SX.sym("eta", 10), ca.SX.sym("d", 3)
    o = pi_cascade([eta[i] for i in range(10)], [0.0, 0.0], [d[0], d[1], d[2]], cfg.drive, cfg.controller, CASADI)
    return ca.Function("base", [eta, d], [ca.vertcat(o.m_a, o.m_b), ca.vertcat(o.xi_w, o.i_dc, o.xi_d, o.xi_q,
                                                                             o.e_f, o.i_f), o.tau_m])


def _timed_calls(fn: Any, args: list[list[np.ndarray]]) -> np.ndarray:
    out = np.empty(len(args))
    for t, a in enumerate(args):
        t0 = time.perf_counter()
        fn(*a)
        out[t] = time.perf_counter() - t0
    return out


def _ctypes_calls(cf: codegen.CFunction, args: list[list[np.ndarray]]) -> np.ndarray:
    out = np.empty(len(args))
    for t, a in enumerate(args):
        t0 = time.perf_counter()
        for buf, v in zip(cf.inputs, a):
            buf[:] = v
        cf()
        out[t] = time.perf_counter() - t0
    return out


def _row(results: dict[str, Any], name: str, st: np.ndarray | None, h: float, **extra: Any) -> None:
    if st is not None and np.size(st):
        results[name] = {**step_time_summary(st, h, "t"), "steps": int(np.size(st)), **extra}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--horizons", default="10,20,40", help="mpc-rti horizons (default 10,20,40)")
    ap.add_argument("--mpc-steps", type=int, default=600, help="steps of the Ipopt NMPC (default 600)")
    ap.add_argument("--feedback-steps", type=int, default=1500,
                    help="steps on which mpc-rti's feedback phase is timed alone in C (default 1500)")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args()
    cfg = Config()
    h = cfg.drive.h
    sc = family(cfg, "test_first")[0]
    prof, eta0 = sc.profile, operating_point(cfg)
    results: dict[str, Any] = {}
    if codegen.compiler() is None:
        print("no C compiler: the C rows are missing")

    # base and rPB on the states of the rPB run
    model = load_model(SHIPPED, cfg)
    rp = run_rpb(cfg, prof, eta0, model=model)
    d = disturbance(prof, cfg.drive)
    base_fn = _base_function(cfg)
    base_args = [[rp["eta"][t], d[t]] for t in range(prof.steps)]
    _row(results, "base, Python", _timed_calls(base_fn, base_args), h)
    so = codegen.compile_function(base_fn)
    if so is not None:
        _row(results, "base, C", _ctypes_calls(codegen.CFunction(base_fn, so), base_args), h)
        _row(results, "base, C, no Python", codegen.time_in_c(base_fn, base_args[0], base_args[1:]), h)
    m = trajectory_metrics(rp, cfg)
    q = {"v_dc_min": m["v_dc_min"], "time_above_i_max": m["time_above_i_max"]}
    _row(results, "rpb, Python", rp["step_time"], h, **q)
    _row(results, "rpb, C", rp.get("step_time_c"), h, **q)
    if controller_c(model, cfg) is not None:
        f = controller_function(model, cfg)
        n = model.ren.n_states
        # inputs of call 0; then per call the measured inputs, the REN state and the model prediction carried
        z0 = [rp["eta"][0], rp["eta"][0], np.zeros(n), d[0], disturbance(prof, cfg.drive, nominal=True)[0],
              rp["sigma"][:1]]
        d_nom = disturbance(prof, cfg.drive, nominal=True)
        rows = [[rp["eta"][t], d[t], d_nom[t], rp["sigma"][t:t + 1]] for t in range(1, prof.steps)]
        _row(results, "rpb, C, no Python", codegen.time_in_c(f, z0, rows, carry=[(1, 2), (2, 1)]), h, **q)

    # Ipopt NMPC on the first steps
    cut = dataclasses.replace(prof, steps=args.mpc_steps,
                              faults=tuple(dataclasses.replace(f, end=min(f.end, args.mpc_steps))
                                           for f in prof.faults if f.start < args.mpc_steps))
    t0 = time.perf_counter()
    tr = mpc_rollout(cfg, cut, eta0, oracle=False)
    m = trajectory_metrics(tr, cfg)
    _row(results, f"mpc (Ipopt, N={cfg.mpc.horizon}), Python", tr["step_time"], h, v_dc_min=m["v_dc_min"],
         time_above_i_max=m["time_above_i_max"], failed=int((~tr["solver_success"]).sum()))
    print(f"Ipopt NMPC: {time.perf_counter() - t0:.0f} s")

    # mpc-rti per horizon
    horizons = [int(x) for x in args.horizons.split(",")]
    for n in horizons:
        c = cfg.replace(rti=dataclasses.replace(cfg.rti, horizon=n, python_steps=prof.steps))
        t0 = time.perf_counter()
        ctl = rti_controller(c, False)
        build = time.perf_counter() - t0
        tr = mpc_rti_rollout(c, prof, eta0, oracle=False)
        m = trajectory_metrics(tr, c)
        q = {"v_dc_min": m["v_dc_min"], "time_above_i_max": m["time_above_i_max"],
             "failed": int((~tr["solver_success"]).sum()), "build_s": build}
        _row(results, f"mpc-rti (N={n}), Python", tr.get("step_time_py", tr["step_time"]), h, **q)
        _row(results, f"mpc-rti (N={n}), C", tr.get("step_time_c"), h, **q)
        _row(results, f"mpc-rti (N={n}), C, feedback alone", tr.get("step_time_feedback"), h, **q)
        if ctl.so is not None:
            seq = sequence_estimates(tr["d"], c)  # the causal controller's input (ocp.grid_predictor)
            d_ins = [ctl.d_in(tr["d"], seq, t) for t in range(prof.steps)]
            mem0 = np.asarray(ctl.init(eta0, d_ins[0])).ravel()
            whole = program_step_times(ctl, tr["eta"], d_ins, mem0)
            _row(results, f"mpc-rti (N={n}), C, no Python", whole, h, **q)
            # the feedback phase alone on the memories the whole step carried (first --feedback-steps steps)
            k = min(args.feedback_steps, prof.steps)
            cf = codegen.CFunction(ctl.step, ctl.so)
            cf.inputs[2][:] = mem0
            mems = np.zeros((k, mem0.size))
            for t in range(k):
                mems[t] = cf.inputs[2]
                cf.inputs[0][:], cf.inputs[1][:] = tr["eta"][t], d_ins[t]
                cf()
                cf.swap(2, 1)
            fb = codegen.time_in_c(ctl.feedback, [tr["eta"][0], d_ins[0], mems[0]],
                                   [[tr["eta"][t], d_ins[t], mems[t]] for t in range(1, k)], libs=ctl.libs)
            _row(results, f"mpc-rti (N={n}), C, no Python, feedback (latency)", fb, h, **q)
            if fb is not None and whole is not None:
                _row(results, f"mpc-rti (N={n}), C, no Python, preparation (step - feedback)",
                     np.maximum(whole[:k] - fb, 0.0), h, **q)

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
