"""The ``companion`` command line: the service, the loopback flight, experiments and tools."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from offboard import export_csv, trajectory_statistics
from sitl.virtual import add_vehicle_arguments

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
    p.add_argument("--fault", action="append", default=[], metavar="KIND@T[:DURATION][=MAGNITUDE]",
                   help="fly: fault at trajectory time T s under the service's failsafe rules, repeatable, "
                        "e.g. gps_loss@3:1 (kinds and defaults: sitl/faults.py)")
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
    p.add_argument("--simulate", action="store_true", help="fit a simulated calibration dance")
    p.add_argument("--recording", type=Path, default=None, metavar="FILE.mcap",
                   help="fit the magnetometer samples of a recorded calibration dance")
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

    p = sub.add_parser("run", help="the service on the vehicle")
    p.add_argument("--config", action="append", default=[], type=Path, help="site TOML merged over config/companion.toml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override, e.g. mission.start=auto")
    p.add_argument("--check-config", action="store_true", help="validate, print the effective configuration, exit")
    p.add_argument("--clear-interrupted", action="store_true",
                   help="after inspecting the vehicle: allow flying again after a flight that never ended, exit")
    p.add_argument("--record", type=Path, default=None, metavar="FILE.mcap", help="record here (default: [recording] path)")
    p.add_argument("--summary", type=Path, default=None, metavar="FILE.json", help="write the exit summary here")
    p.add_argument("--json", action="store_true", help="print the exit summary as JSON")

    p = sub.add_parser("sitl", help="loopback flight: virtual vehicle + service processes on real links")
    p.add_argument("--trajectory", default="race", help="hover, line, race, circle or a CSV file (rpg format)")
    p.add_argument("--mode", type=int, default=1)
    p.add_argument("--delay", type=float, default=0.0, help="GNSS latency in seconds (compensated)")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override ([sim] keys)")
    p.add_argument("--vehicle-only", action="store_true", help="run only the virtual vehicle until interrupted")
    p.add_argument("--vehicle-config", type=Path, default=None, metavar="FILE",
                   help="TOML with a [virtual] table merged over config/virtual.toml")
    add_vehicle_arguments(p)
    p.add_argument("--keep", type=Path, default=None, metavar="DIR", help="keep the run's files (recording, truth) here")
    p.add_argument("--timeout", type=float, default=None, help="give up after this many seconds")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("inspect", help="summary of a capture: NMEA log, MAVLink tlog, recording")
    p.add_argument("path", type=Path)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("replay", help="the companion core over a recording: estimates, setpoints and decisions compared")
    p.add_argument("path", type=Path)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("ground", help="ground-station view of Zenoh telemetry")
    p.add_argument("--config", action="append", default=[], type=Path, help="TOML with a [ground] table")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/192.168.1.10:7447")
    p.add_argument("--pattern", default=None, help="vehicle key expression (default agile/*)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--json", action="store_true", help="JSON lines instead of the table")
    return parser


def _run(args) -> int:
    from .service import check_config, clear_interrupted, load_service_settings, run_service

    import logging

    # stderr, which systemd hands to the journal; the journal adds the time.
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(name)s %(levelname)s %(message)s")
    settings, table = load_service_settings(args.config, args.set)
    if args.check_config:
        print(to_json(check_config(settings)))
        return 0
    if args.clear_interrupted:
        marker = clear_interrupted(settings)
        print(f"removed {marker}" if marker else "no interrupted flight recorded")
        return 0
    traj = experiments.load_trajectory(settings.mission.trajectory, settings.mission.mode)
    status = run_service(settings, table, traj, recording_path=args.record)
    if args.summary is not None:
        args.summary.write_text(to_json(status))
    if args.json:
        print(to_json(status))
    return 0 if status["phase"] == "done" else 1


def _replay(args) -> int:
    from .replay import replay_service

    summary = replay_service(args.path).summary()
    if args.json:
        print(to_json(summary))
    else:
        for k, v in summary.items():
            print(f"{k:28s}{v}")
    return 0 if summary.get("identical") else 1


def _ground(args) -> int:
    from .config import build, merge
    from .ground import GroundConfig, ground_table, run_ground

    table = ground_table(args.config)
    if args.connect:
        table = merge(table, {"session": {"connect": args.connect, "multicast_scouting": False}})
    if args.pattern:
        table["pattern"] = args.pattern
    return run_ground(build(GroundConfig, table, "ground", "ground"), args.duration, args.json)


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
    for i, f in enumerate(result.get("faults", [])):
        span = "permanent" if f["duration"] is None else f"{f['duration']:g} s"
        rmse = [result[f"fault_{i}_tracking_position_rmse_m_{w}"] for w in ("during", "after")]
        print(f"fault {i} {f['kind']}@{f['t']:g} ({span}): {result[f'fault_{i}_outcome']}, tracking RMSE during "
              + " / after ".join("-" if r is None else f"{r:.3f} m" for r in rmse))
    for e in result.get("failsafe_events", []):
        print(f"  {e['t']:7.2f} s  {e['source']:9s} {e['action']:8s} {e['reason']}")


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
        if k in result:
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
        elif args.command == "run":
            return _run(args)
        elif args.command == "sitl":
            from .loopback import run_sitl_command

            return run_sitl_command(args)
        elif args.command == "inspect":
            from .inspect import format_inspect, inspect_path

            summary = inspect_path(args.path)
            print(to_json(summary) if args.json else format_inspect(summary))
        elif args.command == "replay":
            return _replay(args)
        elif args.command == "ground":
            return _ground(args)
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
