"""``mhems identify engine|transmission|thermal|synth`` (the paper's Sec. II.D).

Fits the thermal coefficients of the plant to rig data (``mhems_offline.identify``),
prints the estimates with their 95 % intervals (``--json``: the whole fit), and optionally
writes a parameter overlay (``--out``) that every command takes on top of the plant file
(``--params plant.yaml --params overlay.yaml``) and a figure (``--plot``). ``synth``
writes synthetic rig data from a parameter file. Bad input ends with exit code 2 and one
line ``mhems: error: ...`` naming the file and the line; no traceback.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from mhems import strict_json
from mhems.outputs import add_force_argument, check_output, check_outputs, plant_inputs
from mhems.cli_support import guard, parse
from mhems.limits import MAX_NOISE_REL, MAX_SEED, MAX_TEMP_C, MIN_TEMP_C, bounded_float, bounded_int, document
from mhems_offline.identify.synth import MAX_SYNTH_POINTS

#: argparse types of the bounded options (mhems.limits)
_TEMP = bounded_float("MAX_TEMP_C", MIN_TEMP_C, MAX_TEMP_C)
_POINTS = bounded_int("mhems_offline.identify.synth.MAX_SYNTH_POINTS", 4, MAX_SYNTH_POINTS)

#: What ``mhems identify synth --out DIR`` writes into DIR (an existing DIR may hold only these).
SYNTH_FILES = ("engine.csv", "transmission.csv", "thermal.csv", "synth.json")
#: How every overlay ``mhems identify ... --out`` writes begins (mhems_offline.identify.overlay.write_overlay).
OVERLAY_MARKER = "# mhems parameter overlay"

_FITS = {
    "engine": "c_e1, c_e2 of the fuel multiplier mu_e (eq. 3) from temp_c,mu_e[,speed_rpm,torque_nm]",
    "transmission": "c_t1, c_t2 of the CVT loss multiplier mu_t (eq. 4) from temp_c,mu_t[,speed_kmh]",
    "thermal": "the heating coefficient c_h (eq. 2) from an oil temperature trace time_s,temp_c",
}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, metavar="FILE.csv", help="rig data (docs/IDENTIFY.md has the formats)")
    p.add_argument("--params", action="append", metavar="FILE",
                   help="plant parameter YAML; repeat for overlays, later wins (default params/plant.yaml)")
    p.add_argument("--json", action="store_true", help="print the fit as JSON")
    p.add_argument("--out", metavar="overlay.yaml", help="write a parameter overlay of the fitted keys")
    p.add_argument("--plot", metavar="FILE.png", help="write a figure of measurement vs fit")
    add_force_argument(p)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems identify", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True, metavar="WHAT")
    for name in ("engine", "transmission"):
        p = sub.add_parser(name, help=f"fit {_FITS[name]}", description=f"Fit {_FITS[name]}.")
        _common(p)
        p.add_argument("--temp-operating-c", type=_TEMP, metavar="C",
                       help="operating temperature theta_op [C] (default: the parameter file's)")
    p = sub.add_parser("thermal", help=f"fit {_FITS['thermal']}", description=f"Fit {_FITS['thermal']}.")
    _common(p)
    p.add_argument("--cycle", required=True, help="the cycle the rig drove: name (cycles/) or CSV path")
    p.add_argument("--powertrain", required=True, choices=("conventional", "hybrid"))
    p.add_argument("--temp-initial-c", type=_TEMP, metavar="C",
                   help="theta_p at t = 0 of the simulation [C] (default: thermal.temp_ambient_c)")
    p = sub.add_parser("synth", help="write synthetic rig data from a parameter file",
                       description="Write engine.csv, transmission.csv, thermal.csv (and synth.json) "
                                   "generated from a parameter file, with noise.")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    add_force_argument(p)
    p.add_argument("--noise", type=bounded_float("MAX_NOISE_REL", 0.0, MAX_NOISE_REL), default=0.01,
                   metavar="REL",
                   help="relative noise (default 0.01): mu (1 + REL N); temperature + REL (theta_op - theta_amb) N")
    p.add_argument("--seed", type=bounded_int("MAX_SEED", 0, MAX_SEED), default=0, metavar="N",
                   help="random seed (default 0)")
    p.add_argument("--params", action="append", metavar="FILE",
                   help="the truth: plant parameter YAML; repeat for overlays (default params/plant.yaml)")
    p.add_argument("--cycle", default="nedc", help="cycle of the thermal trace (default nedc)")
    p.add_argument("--powertrain", default="conventional", choices=("conventional", "hybrid"),
                   help="powertrain of the thermal trace (default conventional, as the paper's rig)")
    p.add_argument("--engine-points", type=_POINTS, default=2500, metavar="N",
                   help="engine rows from theta_amb to theta_op (default 2500; 5 %% more above it)")
    p.add_argument("--transmission-points", type=_POINTS, default=6000, metavar="N",
                   help="transmission rows per rig speed (default 6000)")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    document(ap)
    return ap


def _print_fit(out: dict) -> None:
    dropped = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in out["dropped_because"].items() if v) or "none"
    print(f"{out['fit']} fit of {out['data_file']}: {out['points_used']} points used, "
          f"{out['points_dropped']} dropped ({dropped}), theta_op {out['temp_operating_c']:g} C, "
          f"{out['fit_s']:.2f} s")
    for k, v in out["coefficients"].items():
        lo, hi = out["ci95"][k]
        unit = out["units"][k]
        print(f"  {out['symbols'][k]:<5} {k:<22} {v:10.5g} {unit:<5} 95 % CI [{lo:.5g}, {hi:.5g}]   "
              f"(parameter file: {out['params_values'][k]:g})")
    unit = "K" if out["residual_unit"] == "K" else "(relative)"
    print(f"  rms residual {out['rms_residual']:.4g} {unit}")
    if out["fit"] == "thermal":
        w = out["warmup_s_fitted"]
        print(f"  {out['cycle']} {out['powertrain']}: fitted warm-up {'never' if w is None else f'{w:.0f} s'}, "
              f"measured trace reaches theta_op at "
              f"{'never' if out['warmup_s_measured'] is None else format(out['warmup_s_measured'], '.0f') + ' s'}")
    for key in ("overlay_file", "plot_file"):
        if key in out:
            print(f"  wrote {out[key]}")


def _run_fit(args: argparse.Namespace) -> int:
    from mhems.params import load_plant_params
    from mhems_offline.identify.fit import fit_engine, fit_thermal, fit_transmission
    from mhems_offline.identify.overlay import write_overlay
    from mhems_offline.identify.rig import read_rig_csv

    inputs = [args.data, *plant_inputs(args.params)]
    cycle = None
    if args.what == "thermal":
        from mhems.cycles import load_cycle

        cycle = load_cycle(args.cycle)
        inputs.append(cycle.path)
    check_outputs([(args.out, "yaml", "--out", {"marker": OVERLAY_MARKER}), (args.plot, "png", "--plot")],
                  inputs=inputs, force=args.force)
    params = load_plant_params(args.params)
    data = read_rig_csv(args.data, args.what)
    if cycle is not None:
        fit = fit_thermal(data, params, cycle, args.powertrain, args.temp_initial_c)
    else:
        fn = fit_engine if args.what == "engine" else fit_transmission
        fit = fn(data, params, args.temp_operating_c)
    out = fit.to_json()
    if args.out:
        out["overlay_file"] = str(write_overlay(args.out, fit, tool=f"mhems identify {args.what}",
                                                         params_files=args.params))
    if args.plot:
        from mhems_offline.identify.plot import plot_fit

        out["plot_file"] = str(plot_fit(args.plot, fit))
    if args.json:
        print(strict_json.dumps(out, indent=2))
    else:
        _print_fit(out)
    return 0


def _run_synth(args: argparse.Namespace) -> int:
    from mhems.cycles import load_cycle
    from mhems.params import load_plant_params
    from mhems_offline.identify.synth import synthesize

    cycle = load_cycle(args.cycle)
    check_output(args.out, kind="dir", force=args.force, members=SYNTH_FILES,
                 inputs=[cycle.path, *plant_inputs(args.params)])
    params = load_plant_params(args.params)
    files = synthesize(args.out, params, noise_rel=args.noise, seed=args.seed, cycle=cycle,
                                powertrain=args.powertrain, engine_points=args.engine_points,
                                transmission_points_per_speed=args.transmission_points)
    out = {k: str(v) for k, v in files.items()}
    if args.json:
        print(strict_json.dumps(out, indent=2))
    else:
        print(f"wrote {', '.join(out.values())} (noise {args.noise:g}, seed {args.seed}, from {params.source})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``mhems identify ...``; returns the exit code."""
    args = parse(build_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args
    return guard(lambda: _run_synth(args) if args.what == "synth" else _run_fit(args))


if __name__ == "__main__":
    sys.exit(main())
