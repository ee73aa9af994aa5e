"""``mhems train``, ``evaluate``, ``preview`` and ``causal`` (dispatched by the ``mhems`` command).

Bad input (unknown cycle, setting or strategy, a strategy file that does not fit) ends with
exit code 2 and one line ``mhems: error: ...`` on stderr. A commanded control that is
infeasible at the plant's state is overridden by the plant's guard (``mhems.model.override``)
and counted (``overrides``): the fuel stays a valid figure. Only a trace miss beyond the
tolerance of ``params/overrides.yaml`` makes ``evaluate`` and ``causal`` exit 1, saying so on
stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Sequence

from mhems import strict_json
from mhems.outputs import add_force_argument, check_output, plant_inputs
from mhems.cli_support import Progress, guard, parse
from mhems.limits import (MAX_HORIZON_S, MAX_PREVIEW_SIGMA_KMH, MAX_SEED, MAX_SPEED_NOISE_M_S, bounded_float,
                          bounded_int, document, number_list)

#: argparse types of the bounded options (mhems.limits)
_SEED = bounded_int("MAX_SEED", 0, MAX_SEED)
_HORIZON = bounded_float("MAX_HORIZON_S", 0.0, MAX_HORIZON_S, lo_open=True)
_SIGMA = bounded_float("MAX_PREVIEW_SIGMA_KMH", 0.0, MAX_PREVIEW_SIGMA_KMH)

#: Default cycles of ``mhems causal --unseen``: two EPA cycles that share nothing with the
#: paper's five (cycles/SOURCES.md): aggressive (US06) and highway (HWFET) driving.
UNSEEN_CYCLES = ("us06", "hwfet")


def _options(items: Sequence[str] | None) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs; VALUE is read as JSON when it parses, else as a string."""
    from mhems.errors import ParameterError

    out: dict[str, Any] = {}
    for it in items or ():
        key, sep, val = it.partition("=")
        if not sep or not key.strip():
            raise ParameterError(f"--set: expected KEY=VALUE, got {it!r}")
        try:
            out[key.strip()] = json.loads(val)
        except ValueError:
            out[key.strip()] = val
    return out


def _names(text: str) -> list[str]:
    return [c.strip() for c in text.split(",") if c.strip()]


#: What ``mhems causal --out DIR`` writes into DIR (an existing DIR may hold only these).
CAUSAL_FILES = ("causal.md", "causal.csv", "causal.json", "causal_*.png")
#: The block of docs/CAUSAL.md that ``--report-into`` writes (``mhems_offline.studies.docs_report``).
CAUSAL_BLOCK = "causal-loo"


def _cycle_files(names: Sequence[str]) -> list[str]:
    """The CSV files of the cycles ``names`` (names or paths), loaded: a bad cycle fails here."""
    from mhems.cycles import load_cycle

    return [load_cycle(n).path for n in names]


def train_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems train",
                                 description="Train a causal EMS (stochastic DP or adaptive ECMS) on a set of cycles.")
    ap.add_argument("--strategy", required=True, choices=("sdp", "ecms"))
    ap.add_argument("--cycles", required=True, metavar="A,B,...", help="training cycles (names or CSV paths)")
    ap.add_argument("--setting", required=True, help="a hybrid Table II setting (hybrid-cold, hybrid-warm)")
    ap.add_argument("--no-theta", action="store_true",
                    help="the warm model without the temperature state (its strategy runs on the real plant)")
    ap.add_argument("--params", metavar="FILE", action="append", help="plant parameter YAML (overlays: repeat)")
    ap.add_argument("--set", metavar="KEY=VALUE", action="append",
                    help="a training option (docs/CAUSAL.md; e.g. energy_step_j=5000, max_iter=50, tune=false)")
    ap.add_argument("--out", required=True, metavar="FILE", help="strategy file to write (.npz)")
    add_force_argument(ap)
    ap.add_argument("--json", action="store_true", help="print the training summary as JSON")
    document(ap)
    return ap


def train_main(argv: Sequence[str] | None = None) -> int:
    """``mhems train ...``; returns the exit code."""
    args = parse(train_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.errors import ParameterError
        from mhems.settings import get_setting
        from mhems_offline.causal.train import train_ecms, train_sdp

        if get_setting(args.setting).powertrain != "hybrid":
            raise ParameterError(f"--setting: {args.setting} is conventional: it has no energy management")
        cycles = _names(args.cycles)
        check_output(args.out, kind="strategy", force=args.force,
                     inputs=[*_cycle_files(cycles), *plant_inputs(args.params)])
        opts = _options(args.set)
        if args.strategy == "sdp":
            bar = Progress("sdp value iteration (of at most max_iter)")
            cap = int(opts.get("max_iter", 600))
            sf, out = train_sdp(cycles, args.setting, args.params, with_theta=not args.no_theta, options=opts,
                                progress=lambda i, _span: bar(min(i, cap), cap))
        else:
            sf, out = train_ecms(cycles, args.setting, args.params, with_theta=not args.no_theta, options=opts)
        path = sf.save(args.out)
        out = dict(out, strategy_file=str(path), strategy_sha256=sf.sha256)
        if args.json:
            print(strict_json.dumps(out, indent=2))
        elif args.strategy == "sdp":
            print(f"sdp{'' if not args.no_theta else ' (no theta)'} on {','.join(out['training_cycles'])}: "
                  f"{out['bins']} bins x {out['states_per_bin']} states = {out['states']} states, "
                  f"{out['iterations']} iterations ({'converged' if out['converged'] else 'NOT converged'}, "
                  f"span {out['span_g']:.4f} g), {out['solve_s']:.1f} s; wrote {path}")
        else:
            lam = ", ".join(f"{x * 1e6:.1f}" for x in out["band_lambda_g_per_j"])
            print(f"ecms{'' if not args.no_theta else ' (no theta)'} on {','.join(out['training_cycles'])}: "
                  f"s = [{lam}] mg/kJ per band, kp {out['kp']:g}, E_target {out['e_target_j'] / 1000:.1f} kJ, "
                  f"{out['train_s']:.1f} s; wrote {path}")
        return 0

    return guard(run)


def evaluate_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems evaluate",
                                 description="Run a causal EMS on any cycle (forward simulation) beside the cycle's "
                                             "DP optimum.")
    ap.add_argument("--strategy-file", metavar="FILE", help="strategy file of mhems train")
    ap.add_argument("--strategy", choices=("sdp", "ecms", "mpc", "rule-based"),
                    help="rule-based (no file), mpc (an sdp file and a --preview), or the kind the file must be "
                         "(default: the file's)")
    ap.add_argument("--cycle", required=True, help="cycle name (cycles/) or CSV path")
    ap.add_argument("--setting", required=True, help="a hybrid Table II setting")
    ap.add_argument("--params", metavar="FILE", action="append", help="plant parameter YAML (overlays: repeat)")
    add_preview_arguments(ap)
    ap.add_argument("--speed-noise", type=bounded_float("MAX_SPEED_NOISE_M_S", 0.0, MAX_SPEED_NOISE_M_S), default=0.0,
                    metavar="SIGMA_M_S",
                    help="perturb the speed trace (coloured noise of this standard deviation [m/s]); the gap is "
                         "reported with and without it")
    ap.add_argument("--seed", type=_SEED, default=0, help="seed of the speed perturbation (default 0)")
    ap.add_argument("--no-dp", action="store_true", help="do not solve the DP optimum (no dp_fuel_g, gap_pct)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    document(ap)
    return ap


def add_preview_arguments(ap: argparse.ArgumentParser) -> None:
    """``--preview NAME --horizon S`` and the providers' options (``mhems.preview``)."""
    from mhems.preview import provider_names

    ap.add_argument("--preview", metavar="NAME", choices=provider_names(),
                    help=f"route preview handed to the strategy each step: {', '.join(provider_names())} "
                         "(required by --strategy mpc)")
    ap.add_argument("--horizon", type=_HORIZON, default=15.0, metavar="S",
                    help="preview look-ahead [s], a whole number of steps (default %(default)s)")
    ap.add_argument("--preview-seed", type=_SEED, default=0, metavar="N", help="seed of --preview noisy (default 0)")
    ap.add_argument("--preview-sigma-kmh", type=_SIGMA, default=None, metavar="X",
                    help="--preview noisy: the forecast error's standard deviation at 15 s ahead [km/h]")
    ap.add_argument("--route", metavar="FILE.json", help="--preview route: the route (mhems route --out); "
                                                         "default: the route extracted from the cycle itself")


def preview_kwargs(args: argparse.Namespace) -> dict:
    """``evaluate``'s preview arguments from ``add_preview_arguments``'s flags."""
    if args.preview is None:
        return {}
    opts: dict = {}
    if args.preview == "noisy":
        opts["seed"] = args.preview_seed
        if args.preview_sigma_kmh is not None:
            opts["sigma_kmh_at_15s"] = args.preview_sigma_kmh
    if args.preview == "route" and args.route is not None:
        opts["route"] = args.route
    return {"preview": args.preview, "horizon_s": args.horizon, "preview_options": opts}


def evaluate_main(argv: Sequence[str] | None = None) -> int:
    """``mhems evaluate ...``; exit 1 for a trace miss beyond the tolerance (no valid fuel)."""
    args = parse(evaluate_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.baseline import overrides_text
        from mhems.errors import ParameterError
        from mhems.strategy_file import load_strategy_file
        from mhems_offline.causal.train import evaluate

        kind = args.strategy
        if args.strategy_file is not None:
            if kind == "rule-based":
                raise ParameterError("--strategy rule-based takes no --strategy-file")
            file_kind = load_strategy_file(args.strategy_file, kind="sdp" if kind == "mpc" else kind).kind
            kind = kind if kind == "mpc" else file_kind
        elif kind != "rule-based":
            raise ParameterError("--strategy-file FILE is required (or --strategy rule-based)")
        kw = dict(strategy_file=args.strategy_file, with_dp=not args.no_dp, **preview_kwargs(args))
        out = evaluate(kind, args.cycle, args.setting, args.params, speed_noise_m_s=args.speed_noise,
                       seed=args.seed, **kw)
        if args.speed_noise > 0:
            clean = evaluate(kind, args.cycle, args.setting, args.params, **kw)
            out["without_noise"] = {k: clean.get(k) for k in ("fuel_g", "dp_fuel_g", "gap_pct", "infeasible_steps",
                                                              "overrides", "trace_miss", "fuel_valid", "fuel_note",
                                                              "warmup_s", "engine_starts")}
        if args.json:
            print(strict_json.dumps(out, indent=2))
        else:
            f = lambda x, n: "-" if x is None else f"{x:.{n}f}"  # noqa: E731
            w = out["warmup_s"]
            print(f"{out['cycle']} {out['setting']} {kind}{'' if out.get('with_theta', True) else ' (no theta)'}: "
                  f"{out['fuel_g']:.2f} g, DP {f(out.get('dp_fuel_g'), 2)} g, gap {f(out.get('gap_pct'), 2)} %, "
                  f"{overrides_text(out['overrides'], out['trace_miss'])}, fuel "
                  f"{'valid' if out['fuel_valid'] else 'INVALID'}, warm-up {'never' if w is None else f'{w:.0f} s'}, "
                  f"engine starts {out['engine_starts']}, decision {out['decision_us_median']:.1f} us median / "
                  f"{out['decision_us_p99']:.1f} us p99")
            if "without_noise" in out:
                c = out["without_noise"]
                print(f"  without noise: {c['fuel_g']:.2f} g, DP {f(c['dp_fuel_g'], 2)} g, gap "
                      f"{f(c['gap_pct'], 2)} %")
        bad = [r["fuel_note"] for r in (out, out.get("without_noise") or {}) if r.get("fuel_valid") is False]
        if bad:
            print(f"mhems evaluate: fuel {bad[0]}", file=sys.stderr)
            return 1
        return 0

    return guard(run)


def preview_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems preview",
                                 description="The predictive EMS (mpc: a receding-horizon DP closed by the SDP's "
                                             "cost-to-go) with a perfect preview of the next H seconds, and with a "
                                             "noisy one, beside the SDP and the DP optimum: what the information a "
                                             "causal EMS lacks is worth, and what a forecast's error costs.")
    ap.add_argument("--strategy-file", required=True, metavar="FILE", help="sdp strategy file of mhems train")
    ap.add_argument("--cycle", required=True, help="cycle name (cycles/) or CSV path")
    ap.add_argument("--setting", required=True, help="a hybrid Table II setting")
    ap.add_argument("--horizons", type=number_list(bounded_float("MAX_HORIZON_S", 0.0, MAX_HORIZON_S)),
                    default="0,1,3,5,10,20", metavar="S,...",
                    help="perfect-preview horizons [s], whole steps (default 0,1,3,5,10,20; 0 is the SDP itself)")
    ap.add_argument("--noise-kmh", type=number_list(_SIGMA, allow_empty=True), default="", metavar="X,...",
                    help="noisy previews: the forecast error's standard deviation at 15 s ahead [km/h], e.g. "
                         "0,1,2,4,8 (default none)")
    ap.add_argument("--noise-horizon", type=_HORIZON, default=15.0, metavar="S",
                    help="the horizon of the noisy previews [s] (default %(default)s)")
    ap.add_argument("--seed", type=_SEED, default=1, help="seed of the noisy previews (default 1)")
    ap.add_argument("--plot", metavar="FILE.png", help="plot the gap against the noisy preview's RMSE at 15 s")
    ap.add_argument("--params", metavar="FILE", action="append", help="plant parameter YAML (overlays: repeat)")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    document(ap)
    return ap


def preview_main(argv: Sequence[str] | None = None) -> int:
    """``mhems preview ...``; exit 1 if a run has no valid fuel figure."""
    args = parse(preview_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.errors import ParameterError
        from mhems_offline.causal.preview import evaluate_preview

        try:
            horizons = [float(x) for x in _names(args.horizons)]
            noise = [float(x) for x in _names(args.noise_kmh)] if args.noise_kmh else []
        except ValueError:
            raise ParameterError(f"--horizons / --noise-kmh: expected numbers separated by commas, got "
                                 f"{args.horizons!r} / {args.noise_kmh!r}") from None
        if not horizons:
            raise ParameterError("--horizons: at least one horizon")
        if args.plot and not noise:
            raise ParameterError("--plot: needs --noise-kmh (the plot is the gap against the noisy preview's error)")
        out = evaluate_preview(args.strategy_file, args.cycle, args.setting, args.params, horizons_s=horizons,
                               noise_kmh=noise, noise_horizon_s=args.noise_horizon, seed=args.seed)
        if args.plot:
            from mhems_offline.causal.preview import plot_noise

            out["plot"] = str(plot_noise(args.plot, out))
        if args.json:
            print(strict_json.dumps(out, indent=2))
        else:
            print(f"{out['cycle']} {out['setting']} mpc on the sdp file (trained on {','.join(out['training_cycles'])}), "
                  f"DP {out['dp_fuel_g']:.2f} g")
            print("| preview [s] | fuel [g] | gap to DP | infeasible steps | engine starts | decision |")
            print("|---|---|---|---|---|---|")
            for r in out["rows"]:
                print(f"| {r['horizon_s']:g} | {r['fuel_g']:.2f} | {r['gap_pct']:.2f} % | {r['infeasible_steps']} | "
                      f"{r['engine_starts']} | {r['decision_us_p99'] / 1000:.2f} ms p99 |")
            if out["noise_rows"]:
                print(f"noisy preview over {out['noise_rows'][0]['horizon_s']:g} s (seed {out['noise_seed']}):")
                print("| sigma at 15 s [km/h] | RMSE at 15 s [km/h] | fuel [g] | gap to DP | infeasible steps |")
                print("|---|---|---|---|---|")
                for r in out["noise_rows"]:
                    print(f"| {r['sigma_kmh_at_15s']:g} | {r['rmse_kmh_15s']:.2f} | {r['fuel_g']:.2f} | "
                          f"{r['gap_pct']:.2f} % | {r['infeasible_steps']} |")
            if "plot" in out:
                print(f"wrote {out['plot']}")
        if out["invalid_runs"]:
            print(f"mhems preview: INVALID: {out['invalid_runs']} run(s) missed the trace beyond the tolerance",
                  file=sys.stderr)
            return 1
        return 0

    return guard(run)


def causal_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="mhems causal",
                                 description="Leave-one-cycle-out table of the causal EMS (SDP, ECMS, with and "
                                             "without theta) against the DP optimum and the rule-based baseline.")
    ap.add_argument("--out", required=True, metavar="DIR", help="output directory (causal.md, .csv, .json, PNGs)")
    ap.add_argument("--cycles", metavar="A,B,...", help="the cycles (default: the paper's five)")
    ap.add_argument("--settings", default="hybrid-cold,hybrid-warm", metavar="S,...",
                    help="settings to evaluate (default hybrid-cold,hybrid-warm)")
    ap.add_argument("--params", metavar="FILE", action="append", help="plant parameter YAML (overlays: repeat)")
    ap.add_argument("--set-sdp", metavar="KEY=VALUE", action="append", help="an SDP training option")
    ap.add_argument("--set-ecms", metavar="KEY=VALUE", action="append", help="an ECMS training option")
    ap.add_argument("--unseen", default=",".join(UNSEEN_CYCLES), metavar="A,B,...|none",
                    help="cycles outside every training set, evaluated with the strategies trained on all of "
                         f"--cycles (default {','.join(UNSEEN_CYCLES)}; none: skip)")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    add_force_argument(ap)
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    ap.add_argument("--report-into", metavar="FILE.md",
                    help="also write the tables into FILE's block <!-- mhems-report:causal-loo:begin --> ... end "
                         "(docs/CAUSAL.md: `make docs`), headed by commit, solver version and date")
    document(ap)
    return ap


def causal_main(argv: Sequence[str] | None = None) -> int:
    """``mhems causal ...``; exit 0 when every run has a valid fuel figure (overrides allowed),
    1 when a run's trace miss is beyond the tolerance."""
    args = parse(causal_parser(), sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args

    def run() -> int:
        from mhems.cycles import PAPER_CYCLES
        from mhems_offline.causal.report import run_causal

        cycles = _names(args.cycles) if args.cycles else list(PAPER_CYCLES)
        unseen = [] if args.unseen.strip().lower() == "none" else _names(args.unseen)
        check_output(args.out, kind="dir", force=args.force, members=CAUSAL_FILES,
                     inputs=[*_cycle_files([*cycles, *unseen]), *plant_inputs(args.params)])
        if args.report_into:  # before the runs: the file must have the block
            from mhems_offline.studies.docs_report import check_blocks

            check_blocks(args.report_into, [CAUSAL_BLOCK])
        res = run_causal(args.out, cycles, _names(args.settings), args.params, sdp_options=_options(args.set_sdp),
                         ecms_options=_options(args.set_ecms), unseen=unseen, plots=not args.no_plots,
                         progress=Progress("causal runs"))
        if args.report_into:
            from mhems_offline.studies.docs_report import command_line, splice, without_title

            splice(args.report_into, CAUSAL_BLOCK, without_title(res["markdown"]),
                   command_line("causal", sys.argv[1:] if argv is None else argv))
        if args.json:
            print(strict_json.dumps(res, indent=2))
        else:
            print(res["markdown"])
            print(f"wrote {', '.join(res['files'])} ({res['wall_s']:.0f} s)")
        if res["invalid_runs"]:
            print(f"mhems causal: {res['invalid_runs']} run(s) without a valid fuel figure: a trace miss beyond "
                  f"the tolerance of params/overrides.yaml (marked INVALID in the table)", file=sys.stderr)
            return 1
        return 0

    return guard(run)
