"""``afe tune``: linearise the PI cascade, report margins and figures; recompute or check gains."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

from afe.common import add_common, config_from, output_dir, print_json, refuse_overwrite
from ocp.params import load_config, save_config
from ocp.tuning import LOOPS, analyse, gains_from_targets, save_plots, targets_from_specs, unstable_loops

_PLOTS = [f"bode_{lp}.png" for lp in LOOPS] + ["pzmap.png"]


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
    add_common(p, out_default="results/tune")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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
    out = output_dir(args.out) if plots else Path(args.out)
    if args.write:
        output_dir(Path(args.write).parent, "--write's folder")
    refuse_overwrite(plots + ([Path(args.write)] if args.write else []), args.force)
    with warnings.catch_warnings():
        # python-control warns about its own poly-method conditioning; we use the frequency response
        warnings.simplefilter("ignore", UserWarning)
        analysis = analyse(cfg)
    report = analysis.report
    bad = unstable_loops(analysis)
    report["unstable_loops"] = bad
    report["gains"] = {k: getattr(cfg.controller, k) for k in ("K_Pi", "K_Ii", "xi_i_max", "K_Pv", "K_Iv",
                                                                "K_Pw", "K_Iw")}
    written = []
    if plots:
        written = save_plots(analysis, out)
    if args.write:
        written.append(save_config(cfg, args.write, sections=["controller", "tuning"], overwrite=args.force))
    if args.json:
        print_json(report)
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


def _num(x: Any, fmt: str = ".4g") -> str:
    return "inf" if x is None else format(x, fmt)


def format_report(r: dict[str, Any]) -> str:
    """Readable text of the report of :func:`ocp.tuning.analyse`."""
    lines = [f"closed loop (dq, exact Jacobians): max |eig| = {r['max_abs_eigenvalue']:.8f} "
             f"({'stable' if r['stable'] else 'UNSTABLE'})"]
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
