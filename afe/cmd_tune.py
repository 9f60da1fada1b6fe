"""``afe tune``: linearise the PI cascade, report margins and figures; recompute or check gains."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from afe.common import MAX_ITERATIONS, add_common, bounded_int, config_from, out_dir, output_dir, print_json, refuse_overwrite
from ocp.runtime import jsonio
from ocp.runtime.atomic import atomic_write
from ocp.model.params import Config, ConfigError, ControllerParams, dumps_config, load_config, save_config
from ocp.analysis.pi_optimize import LOOP_GAINS, OptimizeSettings, margin_rows, optimize_gains, set_costs
from ocp.analysis.tuning import LOOPS, analyse, gains_from_targets, save_plots, targets_from_specs, unstable_loops

_PLOTS = [f"bode_{lp}.png" for lp in LOOPS] + ["pzmap.png"]
#: controller fields reported with the analysis
GAINS = ("K_Pi", "K_Ii", "xi_i_max", "K_Pv", "K_Iv", "K_Pw", "K_Iw", "w_e", "w_f", "K_ff")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="linearise the PI cascade: margins, eigenvalues; recompute or check gains",
                       description="Analyse the configured PI gains at the full-load operating point "
                                   "(eigenvalues, Floquet multipliers, per-loop margins and step figures, "
                                   "Bode and pole-zero plots), recompute gains from bandwidth and damping "
                                   "targets, or check a gain file.")
    p.add_argument("--bandwidth", metavar="SPEC",
                   help="loop bandwidths w_d, e.g. current=130Hz,dc=2.78Hz,speed=0.159Hz (Hz or rad/s)")
    p.add_argument("--damping", metavar="SPEC", help="loop dampings, e.g. current=1,dc=1.618,speed=1.4")
    p.add_argument("--write", metavar="FILE", help="write the recomputed gains as a TOML preset "
                                                   "(sections controller and tuning)")
    p.add_argument("--check", metavar="FILE", help="check the gains of a config TOML; exit 1 if a loop is "
                                                   "unstable")
    p.add_argument("--no-plots", action="store_true", help="do not write the Bode and pole-zero plots")
    p.add_argument("--optimize", action="store_true",
                   help="choose the gains (speed, DC-link and current PI, DC filter corners) that minimise the "
                        "barrier cost over training faults, keeping the nominal tracking and a phase margin of "
                        "30 deg (ocp.analysis.pi_optimize); writes OUT/gains.toml and OUT/summary.json")
    p.add_argument("--feedforward", action="store_true",
                   help="with --optimize: also tune the load-power feedforward gain controller.K_ff (from 1)")
    d = OptimizeSettings()
    p.add_argument("--iterations", type=bounded_int(1, MAX_ITERATIONS), default=d.iterations,
                   help=f"--optimize: Adam steps ({d.iterations}; at most {MAX_ITERATIONS})")
    p.add_argument("--faults", type=int, default=d.n_faults,
                   help=f"--optimize: training faults in the objective ({d.n_faults})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"--optimize: seed of the fault subset ({d.seed})")
    p.add_argument("--loops", default=",".join(d.loops),
                   help=f"--optimize: loops whose gains are tuned, of {','.join(LOOP_GAINS)} ({','.join(d.loops)}; "
                        "dc includes its filter corners)")
    add_common(p, out_default="results/tune")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.optimize:
        return run_optimize(args)
    if args.feedforward:
        raise ValueError("--feedforward goes with --optimize")
    if args.check and (args.config or args.bandwidth or args.damping or args.write):
        raise ValueError("--check FILE takes the gains from FILE; it combines with none of "
                         "--config, --bandwidth, --damping, --write")
    if args.write and not (args.bandwidth or args.damping):
        raise ValueError("--write needs --bandwidth and/or --damping (the targets to recompute gains from)")
    cfg = load_config(args.check) if args.check else config_from(args)
    if args.bandwidth or args.damping:
        targets = targets_from_specs(cfg.tuning, args.bandwidth, args.damping)
        cfg = cfg.replace(tuning=targets, controller=gains_from_targets(targets, cfg.drive, cfg.controller))
    plots = [] if args.check or args.no_plots else [Path(args.out) / name for name in _PLOTS]
    out = out_dir(args) if plots else Path(args.out)
    if args.write:
        output_dir(Path(args.write).parent, "--write's folder")
    refuse_overwrite(plots + ([Path(args.write)] if args.write else []), args.force)
    with warnings.catch_warnings():
        # python-control warns about its own poly-method conditioning; we use the frequency response
        warnings.simplefilter("ignore", UserWarning)
        try:
            analysis = analyse(cfg)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # e.g. infs from a gain of 1e300
            raise ConfigError(_not_analysable(args.check or args.config, cfg, exc)) from None
    report = analysis.report
    bad = unstable_loops(analysis)
    report["unstable_loops"] = bad
    report["gains"] = {k: getattr(cfg.controller, k) for k in GAINS}
    written = []
    if plots:
        written = save_plots(analysis, out)
    if args.write:
        written.append(save_config(cfg, args.write, sections=["controller", "tuning"], overwrite=args.force))
    if args.json:
        print_json(report, args)
    else:
        print(format_report(report))
        for path in written:
            print(f"wrote {path}")
    if args.check and bad:
        worst = max(e["abs"] for e in report["eigenvalues"])
        print(f"afe tune: refused {args.check}: the {' and '.join(bad)} loop"
              f"{'s are' if len(bad) > 1 else ' is'} unstable (largest |eigenvalue| {worst:.6g} >= 1)",
              file=sys.stderr)
        return 1
    if args.check:
        print(f"{args.check}: all loops stable")
    return 0


#: gains this many times the paper's (or fewer) are named when the linearisation fails
_FAR = 1e6


def _not_analysable(path: str | None, cfg: Config, exc: Exception) -> str:
    """Why the gains of ``path`` cannot be analysed, naming the gains far from the paper's and their loops."""
    preset = ControllerParams()
    far = []
    for loop, names in LOOP_GAINS.items():
        for k in names:
            v, ref = getattr(cfg.controller, k), getattr(preset, k)
            if ref and not 1 / _FAR <= abs(v / ref) <= _FAR:
                far.append(f"{k} = {v:g} in the {loop} loop ({abs(v / ref):.3g} times the paper's)")
    where = path or "the configuration"
    return (f"{where}: the closed loop cannot be linearised with these gains ({type(exc).__name__}: {exc})"
            + (f": {'; '.join(far)}" if far else "; check the [controller] gains"))


def _num(x: Any, fmt: str = ".4g") -> str:
    return "inf" if x is None else format(x, fmt)


def format_report(r: dict[str, Any]) -> str:
    """Readable text of the report of :func:`ocp.analysis.tuning.analyse`."""
    lines = [f"closed loop (dq, exact Jacobians): max |eig| = {r['max_abs_eigenvalue']:.8f} "
             f"({'stable' if r['stable'] else 'UNSTABLE'})"]
    if "gains" in r:
        lines.insert(0, "gains: " + ", ".join(f"{k} = {v:.6g}" for k, v in r["gains"].items()))
    if "floquet" in r:
        f = r["floquet"]
        lines.append(f"Poincare map ({f['steps_per_period']} steps): max |multiplier| = "
                     f"{f['multiplier_max_abs']:.8f}, max |eig^{f['steps_per_period']}| = "
                     f"{f['eig_pow_max_abs']:.8f}, match error {f['eig_match_error']:.2e}, "
                     f"|M - A^N| {f['matrix_error']:.2e}")
    lines.append("eigenvalues: |z|, w_n rad/s, zeta, loop")
    lines += [f"  {e['abs']:.6f}  {e['wn_rad_s']:10.4g}  {e['zeta']:6.3f}  {e['loop']}" for e in r["eigenvalues"]]
    for lp, v in r["loops"].items():
        t = v["targets"]
        lines.append(f"{lp} loop: target w_d = {t['wd_rad_s']:.5g} rad/s, zeta = {t['zeta']:.4g}")
        for kind in ("model", "exact", "exact_q", "exact_at_modulation"):
            if kind not in v:
                continue
            m = v[kind]
            step = m.get("step", {})
            lines.append(
                f"  {kind:>19s}: PM {_num(m['phase_margin_deg'], '.1f')} deg at "
                f"{_num(m['gain_crossover_rad_s'])} rad/s, "
                + (f"GM {m['gain_margin']:.4g} ({m['gain_margin_db']:.1f} dB) at "
                   f"{m['phase_crossover_rad_s']:.4g} rad/s" if m["gain_margin"] is not None
                   else "GM inf (no phase crossover below Nyquist)")
                + (f", lower GM {m['gain_margin_lower']:.3g}" if m["gain_margin_lower"] is not None else "")
                + f", min|1+L| {m['stability_margin']:.3f}"
                + (f"; step: rise {step['rise_time_s']:.4g} s, overshoot {step['overshoot_pct']:.3g} %, "
                   f"settling {step['settling_time_s']:.4g} s" if step else "; closed loop unstable"))
        poles = ", ".join(f"{p['wn_rad_s']:.4g}/{p['zeta']:.3f}" for p in v["exact_poles"])
        lines.append(f"  exact poles (w_n rad/s / zeta): {poles}; model poles within "
                     f"{v['model_pole_mismatch']:.3g} of them (z plane)")
    if r.get("unstable_loops"):
        lines.append(f"UNSTABLE: {', '.join(r['unstable_loops'])}")
    return "\n".join(lines)


def _analysis(cfg: Any) -> dict[str, Any]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return analyse(cfg).report


def run_optimize(args: argparse.Namespace) -> int:
    """``afe tune --optimize``: gains, margins before and after, training and validation cost."""
    if args.check or args.bandwidth or args.damping or args.write:
        raise ValueError("--optimize combines with none of --check, --bandwidth, --damping, --write")
    cfg = config_from(args)
    out = out_dir(args)
    gains_path, summary_path = out / "gains.toml", out / "summary.json"
    refuse_overwrite([gains_path, summary_path], args.force)
    settings = OptimizeSettings(iterations=args.iterations, n_faults=args.faults, seed=args.seed,
                                feedforward=args.feedforward,
                                loops=tuple(lp.strip() for lp in args.loops.split(",") if lp.strip()))
    bar = tqdm(total=settings.iterations, desc="tune --optimize", unit="it", dynamic_ncols=True,
               disable=args.json)

    refused = [0]
    finished: list[dict[str, Any]] = []

    def progress(row: dict[str, Any]) -> None:
        finished.append(row)
        refused[0] += bool(row["refused"])
        bar.update()
        bar.set_postfix(cost=f"{row['train_cost']:.3g}", nom_v=f"{row['nominal_v']:.2f}",
                        nom_w=f"{row['nominal_w']:.2f}", lr=f"{row['lr']:.2g}", refused=refused[0])

    try:
        res = optimize_gains(cfg, settings, progress)
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: keep the finished iterations, and say what is kept
        bar.close()
        raise type(exc)(_keep_iterations(out / "interrupted.json", settings, finished)) from None
    bar.close()
    tuned = cfg.replace(controller=res.controller)
    before, after = _analysis(cfg), _analysis(tuned)
    summary = {
        "settings": {**{k: getattr(settings, k) for k in ("iterations", "lr", "n_faults", "seed", "rho", "pm_min",
                                                          "max_halvings", "feedforward", "loops",
                                                          "overshoot_slack", "rise_ratio")},
                     "tuned": list(res.names), "faults": list(res.faults)},
        "seconds": res.seconds, "objective_start": res.objective0, "objective": res.objective,
        "gains_before": {k: getattr(cfg.controller, k) for k in GAINS},
        "gains_after": {k: getattr(tuned.controller, k) for k in GAINS},
        "margins_before": margin_rows(before), "margins_after": margin_rows(after),
        "max_abs_eigenvalue": [before["max_abs_eigenvalue"], after["max_abs_eigenvalue"]],
        "costs_before": set_costs(cfg), "costs_after": set_costs(tuned),
        "history": res.history,
    }
    header = (f"# afe tune --optimize{' --feedforward' if settings.feedforward else ''} --iterations "
              f"{settings.iterations} --faults {settings.n_faults} --seed {settings.seed} --loops "
              f"{','.join(settings.loops)}"
              f"{' --config ' + args.config if args.config else ''}\n"
              f"# training cost {summary['costs_before']['train_cost']:.4g} -> "
              f"{summary['costs_after']['train_cost']:.4g}, held-out {summary['costs_before']['heldout_cost']:.4g} "
              f"-> {summary['costs_after']['heldout_cost']:.4g} ({res.seconds:.0f} s)\n")
    atomic_write(gains_path, lambda tmp: tmp.write_text(header + dumps_config(tuned, ["controller"])))
    atomic_write(summary_path, lambda tmp: tmp.write_text(jsonio.dumps(summary, indent=1)))
    if args.json:
        print_json(summary, args)
    else:
        print(format_optimize(summary))
        print(f"wrote {gains_path}\nwrote {summary_path}")
    return 0


def _keep_iterations(path: Path, settings: OptimizeSettings, finished: list[dict[str, Any]]) -> str:
    """Write the iterations an interrupted ``--optimize`` finished to ``path``; what was kept, in words."""
    if not finished:
        return "no iteration had finished; nothing was written"
    atomic_write(path, lambda tmp: tmp.write_text(jsonio.dumps(
        {"interrupted_after": len(finished), "iterations": settings.iterations, "history": finished}, indent=1)))
    return (f"the {len(finished)} finished of {settings.iterations} iterations (objective and gain multipliers "
            f"each) are kept in {path}; no gains.toml was written (it is written when the optimization ends)")


def format_optimize(s: dict[str, Any]) -> str:
    """Readable text of the ``afe tune --optimize`` summary: gains, costs, margins before and after."""
    lines = [f"tuned in {s['seconds']:.0f} s; objective {s['objective_start']:.4g} -> {s['objective']:.4g}",
             "gain          paper-preset        tuned"]
    lines += [f"  {k:9s} {s['gains_before'][k]:14.6g} {s['gains_after'][k]:14.6g}" for k in GAINS]
    cb, ca_ = s["costs_before"], s["costs_after"]
    lines.append(f"cost: training {cb['train_cost']:.4g} -> {ca_['train_cost']:.4g}, held-out "
                 f"{cb['heldout_cost']:.4g} -> {ca_['heldout_cost']:.4g}, test profile {cb['test']['cost']:.4g} -> "
                 f"{ca_['test']['cost']:.4g} (v_dc min {cb['test']['v_dc_min']:.1f} -> {ca_['test']['v_dc_min']:.1f} V)")
    lines.append(f"max |eig| {s['max_abs_eigenvalue'][0]:.6f} -> {s['max_abs_eigenvalue'][1]:.6f}")
    lines.append("exact loop   PM deg (before -> after)   crossover rad/s       GM              step rise / overshoot")
    for lp, b in s["margins_before"].items():
        a = s["margins_after"][lp]
        lines.append(f"  {lp:9s}  {_num(b['phase_margin_deg'], '.1f'):>6s} -> {_num(a['phase_margin_deg'], '.1f'):>6s}"
                     f"   {_num(b['gain_crossover_rad_s']):>8s} -> {_num(a['gain_crossover_rad_s']):>8s}"
                     f"   {_num(b['gain_margin']):>6s} -> {_num(a['gain_margin']):>6s}"
                     f"   {_num(b.get('rise_time_s'))} s / {_num(b.get('overshoot_pct'), '.3g')} % -> "
                     f"{_num(a.get('rise_time_s'))} s / {_num(a.get('overshoot_pct'), '.3g')} %")
    return "\n".join(lines)
