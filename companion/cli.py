"""The ``companion`` command line: experiments, tools and (later) the service itself."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from offboard import export_csv, trajectory_statistics

from . import experiments, sweep
from .config import ConfigError
from .report import error_table, stats_table, to_json


def _experiment_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trajectory", default="race", help="hover, line, race, circle or a CSV file (rpg format)")
    p.add_argument("--mode", type=int, default=1, help="trajectory mode (race 1-3, circle 1-2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--delay", type=float, default=0.0, help="GNSS latency in seconds (compensated unless --no-compensation)")
    p.add_argument("--no-compensation", action="store_true", help="tell the estimator the GNSS has no latency")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override, e.g. gnss.sigma=0.05")
    p.add_argument("--world", action="append", default=[], metavar="KEY=VALUE",
                   help="simulated airframe differs from the configured one (model error), e.g. mass=0.935")
    p.add_argument("--datasheet", action="store_true",
                   help="configure the estimator's IMU noise from the simulated IMU (after --noise)")
    p.add_argument("--preset", default=None, help="estimator noise preset (see estimator.presets)")
    p.add_argument("--config", action="append", default=[], type=Path, help="extra TOML merged over the defaults")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@T[:DURATION]")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR", help="write PNG plots here")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="companion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("trajectory", help="statistics / CSV export of a trajectory")
    p.add_argument("name", help="hover, line, race, circle or a CSV file")
    p.add_argument("--mode", type=int, default=1)
    p.add_argument("--csv", type=Path, default=None, metavar="OUT", help="export in the rpg/agilicious format")
    p.add_argument("--dt", type=float, default=0.01, help="CSV sample period (s)")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("fly", help="closed-loop lockstep experiment (thesis 5.5)")
    _experiment_args(p)
    p.add_argument("--state", choices=("truth", "ekf"), default="truth")
    p.add_argument("--controller", choices=("mpc", "geometric"), default="mpc")
    p.add_argument("--compare", action="store_true", help="also fly the --state truth benchmark and print both")

    p = sub.add_parser("estimate", help="open-loop estimation experiment (thesis 5.4)")
    _experiment_args(p)
    p.add_argument("--compare", action="store_true", help="with --delay: also run it uncompensated and report both")

    p = sub.add_parser("calibrate-mag", help="magnetometer hard/soft-iron calibration (TOML for --config)")
    p.add_argument("--simulate", action="store_true", help="fit a simulated calibration dance (the only input so far)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=120.0, help="length of the dance (s)")
    p.add_argument("--min-coverage", type=float, default=0.8, help="share of directions the dance must visit")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override, e.g. mag.hard_iron=[0.3,0,0]")
    p.add_argument("--config", action="append", default=[], type=Path, help="extra TOML merged over the defaults")
    p.add_argument("--out", type=Path, default=None, metavar="FILE", help="write the [estimator.mag_calibration] TOML here")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("identify-thrust", help="thrust model (hover throttle, curve) from a flight (TOML for --config)")
    p.add_argument("--simulate", action="store_true", help="fly the simulated identification flight (the only input so far)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE",
                   help="simulation override, e.g. fc.thrust_curve=0.3 (the true motor curve)")
    p.add_argument("--world", action="append", default=[], metavar="KEY=VALUE",
                   help="simulated airframe differs from the configured one, e.g. rotor_thrust_max=8.075")
    p.add_argument("--config", action="append", default=[], type=Path, help="extra TOML merged over the defaults")
    p.add_argument("--out", type=Path, default=None, metavar="FILE", help="write the [thrust] TOML here")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("sweep", help="maximum noise levels, race mode 3 closed loop (thesis 5.6)")
    p.add_argument("--scenario", type=int, choices=(1, 2, 3), required=True,
                   help="1 angular rate (attitude at 20°), 2 position, 3 acceleration + angular rate")
    p.add_argument("--trajectory", default="race", help="hover, line, race, circle or a CSV file (rpg format)")
    p.add_argument("--mode", type=int, default=3)
    p.add_argument("--delay", type=float, default=0.4, help="GNSS latency in seconds (compensated)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=2, help="refinement rounds after the ladder")
    p.add_argument("--jobs", type=int, default=None, help="parallel flights (default: all cores)")
    p.add_argument("--preset", default=None, help="estimator noise preset (see estimator.presets)")
    p.add_argument("--untuned", action="store_true",
                   help="keep the preset's IMU noise instead of configuring it from each case's simulated IMU")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override for every case")
    p.add_argument("--config", action="append", default=[], type=Path, help="extra TOML merged over the defaults")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("bench", help="estimator, lockstep and MPC timing")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--json", action="store_true")
    return parser


def _print_result(result: dict, args, title: str, prefixes: list[str], benchmark: dict | None = None) -> None:
    if args.json:
        print(to_json(result))
        return
    for prefix in prefixes:
        if f"{prefix}_position_rmse_m" in result:
            print(error_table(result, prefix, f"{title}: {prefix} error", benchmark if prefix == "tracking" else None))
            print()
    if "uncompensated_position_rmse_m" in result:
        print(error_table(result, "uncompensated", f"{title}: same delay left uncompensated"))
        print()
    for key in ("estimation_nees_mean", "gnss_nis_mean_per_dof", "mag_nis_mean_per_dof", "attitude_nis_mean_per_dof",
                "gnss_rejected", "mag_rejected", "controller_fallbacks",
                "completed", "crashed", "mpc_solve_ms_median", "mpc_solve_ms_p99", "wall_s"):
        if key in result and result[key] is not None:
            v = result[key]
            print(f"{key:28s}{v:.3f}" if isinstance(v, float) else f"{key:28s}{v}")


def _print_calibration(result: dict, toml: str, args, keys: tuple[str, ...]) -> None:
    """A calibration's TOML goes to ``--out``; printed: the JSON, or the TOML with ``keys``
    as comments (so the output can itself be saved as the config file)."""
    if args.out is not None:
        args.out.write_text(toml)
    if args.json:
        print(to_json(result))
        return
    print(toml, end="")
    for k in keys:
        print(f"# {k:36s}{result[k]:.4g}")
    if args.out is not None:
        print(f"# written {args.out}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "trajectory":
            traj = experiments.load_trajectory(args.name, args.mode)
            stats = trajectory_statistics(traj)
            if args.csv is not None:
                export_csv(traj, args.csv, dt=args.dt)
            if args.json:
                print(to_json(stats))
            else:
                print(stats_table(stats, f"Trajectory {traj.name} (mode {args.mode})"))
                if args.csv is not None:
                    print(f"written {args.csv}")
        elif args.command == "fly":
            result, benchmark = experiments.run_fly(args)
            title = f"{args.trajectory} mode {args.mode}, {args.controller}, state {args.state}, delay {args.delay} s"
            _print_result(result, args, title, ["tracking", "estimation"], benchmark)
        elif args.command == "estimate":
            result = experiments.run_estimate(args)
            title = f"{args.trajectory} mode {args.mode}, delay {args.delay} s"
            _print_result(result, args, title, ["estimation"])
        elif args.command == "calibrate-mag":
            _print_calibration(*experiments.run_calibrate_mag(args), args, (
                "mag_samples", "mag_residual_rms", "mag_coverage", "mag_heading_rmse_deg_uncalibrated",
                "mag_heading_rmse_deg_calibrated"))
        elif args.command == "identify-thrust":
            _print_calibration(*experiments.run_identify_thrust(args), args, (
                "thrust_hover_throttle", "thrust_residual_rms_n", "thrust_u_min", "thrust_u_max", "thrust_samples"))
        elif args.command == "sweep":
            summary, plan = sweep.run_sweep(args.scenario, sweep.FlightSpec.from_args(args), args.steps, args.jobs)
            print(to_json(summary) if args.json else sweep.sweep_table(summary, plan))
        elif args.command == "bench":
            result = experiments.run_bench(args.seconds)
            if args.json:
                print(to_json(result))
            else:
                for k, v in result.items():
                    print(f"{k:32s}{v:.3f}" if isinstance(v, float) else f"{k:32s}{v}")
    except ConfigError as e:
        print(f"companion: configuration error: {e}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as e:
        print(f"companion: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
