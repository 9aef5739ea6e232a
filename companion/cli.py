"""The ``companion`` command line: the service, the loopback flight, experiments and tools."""
from __future__ import annotations

import argparse
import functools
import os
import sys
from pathlib import Path

from . import cliargs as ca
from .config import SITE_DIR, ConfigError
from .report import error_table, stats_table, to_json
from .logcommands import add_log_estimate_arguments, add_log_input_arguments

# Commands that need the simulator (the `[sim]` extra); the others never import it, so the
# vehicle's install (`pip install .`) runs `run`, `trajectory`, `inspect`, `replay`, `ground`.
SIM_COMMANDS = ("fly", "estimate", "calibrate-mag", "identify-thrust", "identify-rates", "sweep", "bench", "sitl")


def _experiment_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trajectory", type=ca.trajectory, default="race", help="hover, line, race, circle or a CSV file (rpg format)")
    p.add_argument("--mode", type=ca.mode, default=1, help="trajectory mode (race 1-3, circle 1-2)")
    p.add_argument("--seed", type=ca.seed, default=0)
    p.add_argument("--delay", type=ca.latency, default=0.0,
                   help="GNSS latency in seconds, 0-2 (compensated unless --no-compensation)")
    p.add_argument("--no-compensation", action="store_true", help="tell the estimator the GNSS has no latency")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override, e.g. gnss.sigma=0.05")
    p.add_argument("--world", action="append", default=[], metavar="KEY=VALUE",
                   help="simulated airframe differs from the configured one (model error), e.g. mass=0.935")
    p.add_argument("--datasheet", action="store_true",
                   help="configure the estimator's IMU noise from the simulated IMU (after --noise)")
    p.add_argument("--preset", default=None, help="estimator noise preset (see estimator.presets)")
    p.add_argument("--config", action="append", default=[], type=ca.input_file, help="extra TOML merged over the defaults")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@T[:DURATION][=MAGNITUDE]",
                   help="fly: fault at trajectory time T s under the service's failsafe rules, repeatable, "
                        "e.g. gps_loss@3:1 (kinds and defaults: sitl/faults.py)")
    p.add_argument("--plot", type=ca.output_dir, default=None, metavar="DIR", help="write PNG plots here")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``command`` given and not ``sitl``, without the
    simulated vehicle's options (which would import the simulator)."""
    parser = ca.Parser(prog="companion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("trajectory", help="statistics / CSV export of a trajectory")
    p.add_argument("name", type=ca.trajectory, help="hover, line, race, circle or a CSV file")
    p.add_argument("--mode", type=ca.mode, default=1)
    p.add_argument("--csv", type=ca.output_file, default=None, metavar="OUT", help="export in the rpg/agilicious format")
    p.add_argument("--dt", type=ca.csv_dt, default=0.01, help="CSV sample period (s), 0.001-1")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("fly", help="closed-loop lockstep experiment (thesis 5.5)")
    _experiment_args(p)
    p.add_argument("--state", choices=("truth", "ekf"), default="truth")
    p.add_argument("--controller", choices=("mpc", "geometric"), default="mpc")
    p.add_argument("--compare", action="store_true", help="also fly the --state truth benchmark and print both")

    p = sub.add_parser("estimate", help="open-loop estimation experiment (thesis 5.4)")
    _experiment_args(p)
    p.add_argument("--compare", action="store_true", help="with --delay: also run it uncompensated and report both")
    add_log_estimate_arguments(p)

    p = sub.add_parser("calibrate-mag", help="magnetometer hard/soft-iron calibration (TOML for --config)")
    p.add_argument("--simulate", action="store_true", help="fit a simulated calibration dance")
    p.add_argument("--recording", type=ca.input_file, default=None, metavar="FILE.mcap",
                   help="fit the magnetometer samples of a recorded calibration dance")
    p.add_argument("--seed", type=ca.seed, default=0)
    p.add_argument("--duration", type=ca.positive_seconds, default=120.0, help="length of the dance (s)")
    p.add_argument("--min-coverage", type=ca.number(0.0, 1.0), default=0.8, help="share of directions the dance must visit")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override, e.g. mag.hard_iron=[0.3,0,0]")
    p.add_argument("--config", action="append", default=[], type=ca.input_file, help="extra TOML merged over the defaults")
    p.add_argument("--out", type=ca.output_file, default=None, metavar="FILE", help="write the [estimator.mag_calibration] TOML here")
    p.add_argument("--json", action="store_true")
    add_log_input_arguments(p)

    p = sub.add_parser("identify-thrust", help="thrust model (hover throttle, curve) from a flight (TOML for --config)")
    p.add_argument("--simulate", action="store_true", help="fly the simulated identification flight (the only input so far)")
    p.add_argument("--seed", type=ca.seed, default=0)
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE",
                   help="simulation override, e.g. fc.thrust_curve=0.3 (the true motor curve)")
    p.add_argument("--world", action="append", default=[], metavar="KEY=VALUE",
                   help="simulated airframe differs from the configured one, e.g. rotor_thrust_max=8.075")
    p.add_argument("--config", action="append", default=[], type=ca.input_file, help="extra TOML merged over the defaults")
    p.add_argument("--out", type=ca.output_file, default=None, metavar="FILE", help="write the [thrust] TOML here")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("identify-rates", help="FC body-rate time constants from a flight (TOML [mpc] for --config)")
    p.add_argument("--simulate", action="store_true", help="fly the simulated rate-doublet flight on the [sim.fc] FC")
    p.add_argument("--recording", type=ca.input_file, default=None, metavar="FILE",
                   help="fit the setpoints against the estimated body rates of a recording (.mcap)")
    p.add_argument("--seed", type=ca.seed, default=0)
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE",
                   help="simulation override, e.g. fc.rate_lag=[0.1,0.1,0.2]")
    p.add_argument("--config", action="append", default=[], type=ca.input_file, help="extra TOML merged over the defaults")
    p.add_argument("--out", type=ca.output_file, default=None, metavar="FILE", help="write the [mpc] TOML here")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("sweep", help="maximum noise levels, race mode 3 closed loop (thesis 5.6)")
    p.add_argument("--scenario", type=int, choices=(1, 2, 3), required=True,
                   help="1 angular rate (attitude at 20°), 2 position, 3 acceleration + angular rate")
    p.add_argument("--trajectory", type=ca.trajectory, default="race", help="hover, line, race, circle or a CSV file (rpg format)")
    p.add_argument("--mode", type=ca.mode, default=3)
    p.add_argument("--delay", type=ca.latency, default=0.4, help="GNSS latency in seconds, 0-2 (compensated)")
    p.add_argument("--seed", type=ca.seed, default=0)
    p.add_argument("--steps", type=ca.number(0, 100, kind=int), default=2, help="refinement rounds after the ladder")
    p.add_argument("--jobs", type=ca.count, default=None, help="parallel flights (default: all cores)")
    p.add_argument("--preset", default=None, help="estimator noise preset (see estimator.presets)")
    p.add_argument("--untuned", action="store_true",
                   help="keep the preset's IMU noise instead of configuring it from each case's simulated IMU")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override for every case")
    p.add_argument("--config", action="append", default=[], type=ca.input_file, help="extra TOML merged over the defaults")
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("bench", help="estimator, lockstep and MPC timing")
    p.add_argument("--seconds", type=ca.positive_seconds, default=20.0, help="simulated seconds per timing")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("run", help="the service on the vehicle")
    p.add_argument("--config", action="append", default=[], type=ca.input_file,
                   help=f"site TOML merged over config/companion.toml (default: {SITE_DIR / 'companion.toml'} if it exists)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override, e.g. mission.start=auto")
    p.add_argument("--check-config", action="store_true",
                   help="run every pre-arm check `run` would (configuration, trajectory, keys, devices), print the verdict, exit")
    p.add_argument("--clear-interrupted", action="store_true",
                   help="after inspecting the vehicle: allow flying again after a flight that never ended, exit")
    p.add_argument("--record", type=ca.new_file, default=None, metavar="FILE.mcap", help="record here (default: [recording] path)")
    p.add_argument("--summary", type=ca.output_file, default=None, metavar="FILE.json", help="write the exit summary here")
    p.add_argument("--json", action="store_true", help="print the exit summary (with --check-config: the checks) as JSON")

    p = sub.add_parser("sitl", help="loopback flight: virtual vehicle + service processes on real links")
    p.add_argument("--trajectory", type=ca.trajectory, default="race", help="hover, line, race, circle or a CSV file (rpg format)")
    p.add_argument("--mode", type=ca.mode, default=1)
    p.add_argument("--delay", type=ca.latency, default=0.0, help="GNSS latency in seconds, 0-2 (compensated)")
    p.add_argument("--noise", action="append", default=[], metavar="KEY=VALUE", help="sensor override ([sim] keys)")
    p.add_argument("--vehicle-only", action="store_true", help="run only the virtual vehicle until interrupted")
    p.add_argument("--vehicle-config", type=ca.input_file, default=None, metavar="FILE",
                   help="TOML with a [virtual] table merged over config/virtual.toml")
    if command in (None, "sitl"):
        from sitl.virtual import add_vehicle_arguments

        add_vehicle_arguments(p)
        ca.retype(p, {"companion_port": ca.port, "companion_local_port": ca.port, "gcs_port": ca.port,
                      "gcs_local_port": ca.port, "seed": ca.seed, "duration": ca.positive_seconds,
                      "signing_key_file": ca.input_name})
    p.add_argument("--keep", type=ca.output_dir, default=None, metavar="DIR", help="keep the run's files (recording, truth) here")
    p.add_argument("--timeout", type=ca.positive_seconds, default=None, help="give up after this many seconds")
    p.add_argument("--autopilot", choices=("virtual", "px4"), default="virtual",
                   help="the vehicle: the project's virtual one, or the real PX4 SITL + SIH")
    p.add_argument("--px4", type=Path, default=None, metavar="DIR",
                   help="PX4 SITL build for --autopilot px4 (default ../shared/px4-sitl)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                   help="serve the flight's telemetry on a Foxglove WebSocket (ground bridge beside the loopback)")

    p = sub.add_parser("inspect", help="summary of a capture: NMEA log, MAVLink tlog, recording")
    p.add_argument("path", type=ca.input_file)
    p.add_argument("--json", action="store_true")
    p.add_argument("--ulog", type=ca.input_file, default=None, metavar="FLIGHT.ulg",
                   help="with a recording: the FC's ULog beside it on one time base (EKF2, setpoints)")
    p.add_argument("--plot", type=Path, default=None, metavar="DIR", help="with --ulog: write PNG plots here")

    p = sub.add_parser("replay", help="the companion core over a recording: estimates, setpoints and decisions compared")
    p.add_argument("path", type=ca.input_file)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("ground", help="ground-station view of Zenoh telemetry")
    p.add_argument("--config", action="append", default=[], type=ca.input_file, help="TOML with a [ground] table")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/192.168.1.10:7447")
    p.add_argument("--pattern", default=None, help="vehicle key expression (default agile/*)")
    p.add_argument("--duration", type=ca.positive_seconds, default=None, help="stop after this many seconds")
    p.add_argument("--json", action="store_true", help="JSON lines instead of the table")
    p.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                   help="also serve the telemetry on a Foxglove WebSocket (host default 127.0.0.1)")
    return parser


def _run(args) -> int:
    from .service import check_config, clear_interrupted, load_service_settings, run_service

    import logging

    # stderr, which systemd hands to the journal; the journal adds the time.
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(name)s %(levelname)s %(message)s")
    from .prearm import failures, service_checks, verdict
    from .trajectories import load_trajectory

    # The check plans the mission's trajectory (the race: tens of seconds); the flight reuses it.
    load_trajectory = functools.lru_cache(maxsize=1)(load_trajectory)

    config = args.config or [p for p in [SITE_DIR / "companion.toml"] if p.is_file()]
    settings, table = load_service_settings(config, args.set)
    if args.clear_interrupted:
        marker = clear_interrupted(settings)
        print(f"removed {marker}" if marker else "no interrupted flight recorded")
        return 0
    checks = service_checks(settings, load_trajectory)
    if args.check_config:
        # Every check `run` makes; devices count here (on the vehicle they must be there).
        ready = not failures(checks, at_start=False)
        if args.json:
            print(to_json({"ready": ready, "checks": [c.as_dict() for c in checks],
                           "configuration": check_config(settings)}))
        else:
            print(verdict(checks))
        return 0 if ready else 1
    log = logging.getLogger("companion.run")
    refused = failures(checks)
    for c in checks:
        if not c.ok:
            (log.error if c in refused else log.warning)("pre-arm %s: %s", c.name, c.detail)
    if refused:
        log.error("refusing to start: %d pre-arm check(s) failed (companion run --check-config lists them)",
                  len(refused))
        return 2  # a configuration to fix, like any other refused input
    traj = load_trajectory(settings.mission.trajectory, settings.mission.mode)
    status = run_service(settings, table, traj, recording_path=args.record)
    if args.summary is not None:
        args.summary.write_text(to_json(status))
    if args.json:
        print(to_json(status))
    signal_name = status.get("stopped_by")
    if status["phase"] != "done":  # the journal's last word: where it stopped, and why
        reason = status.get("failsafe_reason")
        log.warning("stopped in phase %s%s%s", status["phase"], f" by {signal_name}" if signal_name else "",
                    f" (failsafe: {reason})" if reason else "")
    # Asked to stop: SIGTERM (systemd's stop) is a clean end, Ctrl-C the shell's 130.
    if signal_name is not None:
        return 130 if signal_name == "SIGINT" else 0
    return 0 if status["phase"] == "done" else 1


def _replay(args) -> int:
    from .replay import replay_service

    summary = replay_service(args.path).summary()
    if args.json:
        print(to_json(summary))
    else:
        for k, v in summary.items():
            print(f"{k:28s}{v}")
    # Nothing compared is no evidence of anything (a damaged or empty recording).
    return 0 if summary.get("identical") and summary.get("estimates", 0) > 0 else 1


def _ground(args) -> int:
    from .config import build, merge
    from .ground import GroundConfig, ground_table, run_ground

    table = ground_table(args.config)
    if args.connect:
        table = merge(table, {"session": {"connect": args.connect, "multicast_scouting": False}})
    if args.pattern:
        table["pattern"] = args.pattern
    foxglove = None
    if args.foxglove is not None:
        from .foxglove_bridge import FoxgloveConfig, parse_endpoint

        try:
            host, port = parse_endpoint(args.foxglove)
        except ValueError as e:
            raise ConfigError(f"--foxglove {e}") from None
        foxglove = FoxgloveConfig(host=host, port=port)
    return run_ground(build(GroundConfig, table, "ground", "ground"), args.duration, args.json, foxglove=foxglove)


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


def _command(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (its first word that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def _dispatch(args) -> int:
    """Run the parsed command; its exit code."""
    if args.command == "trajectory":
        from offboard import export_csv, trajectory_statistics

        from .trajectories import load_trajectory

        traj = load_trajectory(args.name, args.mode)
        stats = trajectory_statistics(traj)
        if args.csv is not None:
            export_csv(traj, args.csv, dt=args.dt)
        if args.json:
            print(to_json(stats))
        else:
            print(stats_table(stats, f"Trajectory {traj.name} (mode {args.mode})"))
            if args.csv is not None:
                print(f"written {args.csv}")
    elif args.command in ("fly", "estimate"):
        from . import experiments

        if args.command == "fly":
            result, benchmark = experiments.run_fly(args)
            title = f"{args.trajectory} mode {args.mode}, {args.controller}, state {args.state}, delay {args.delay} s"
            _print_result(result, args, title, ["tracking", "estimation"], benchmark)
            # A crash, or a flight that did not finish without a fault injected to stop it, is
            # a failed experiment whatever was printed (a fault's failsafe is its result).
            failed = result.get("crashed") or not (result.get("completed") or args.fault)
            return 1 if failed else 0
        if args.ulog or args.csv:
            from .logcommands import run_log_estimate
            from .sensorlog import format_log_result

            result = run_log_estimate(args)
            print(to_json(result) if args.json else format_log_result(result))
            return 0
        result = experiments.run_estimate(args)
        _print_result(result, args, f"{args.trajectory} mode {args.mode}, delay {args.delay} s", ["estimation"])
    elif args.command == "calibrate-mag":
        from . import experiments

        _print_calibration(*experiments.run_calibrate_mag(args), args, (
            "mag_samples", "mag_residual_rms", "mag_coverage", "mag_heading_rmse_deg_uncalibrated",
            "mag_heading_rmse_deg_calibrated"))
    elif args.command == "identify-thrust":
        from . import experiments

        _print_calibration(*experiments.run_identify_thrust(args), args, (
            "thrust_hover_throttle", "thrust_residual_rms_n", "thrust_u_min", "thrust_u_max", "thrust_samples"))
    elif args.command == "identify-rates":
        from . import experiments

        _print_calibration(*experiments.run_identify_rates(args), args, (
            "rate_time_constant_roll_s", "rate_time_constant_pitch_s", "rate_time_constant_yaw_s",
            "rate_residual_rms_roll", "rate_residual_rms_pitch", "rate_residual_rms_yaw", "rate_samples"))
    elif args.command == "sweep":
        from . import sweep

        summary, plan = sweep.run_sweep(args.scenario, sweep.FlightSpec.from_args(args), args.steps, args.jobs)
        print(to_json(summary) if args.json else sweep.sweep_table(summary, plan))
    elif args.command == "run":
        return _run(args)
    elif args.command == "sitl" and args.autopilot == "px4":
        from .px4_loopback import run_px4_command

        return run_px4_command(args)
    elif args.command == "sitl":
        from .loopback import run_sitl_command

        return run_sitl_command(args)
    elif args.command == "inspect" and args.ulog is not None:
        from .fcalign import format_alignment, inspect_with_ulog

        summary = inspect_with_ulog(args.path, args.ulog, args.plot)
        print(to_json(summary) if args.json else format_alignment(summary))
    elif args.command == "inspect":
        from .inspect import format_inspect, inspect_path

        summary = inspect_path(args.path)
        print(to_json(summary) if args.json else format_inspect(summary))
    elif args.command == "replay":
        return _replay(args)
    elif args.command == "ground":
        return _ground(args)
    elif args.command == "bench":
        from . import experiments

        result = experiments.run_bench(args.seconds)
        if args.json:
            print(to_json(result))
        else:
            for k, v in result.items():
                print(f"{k:32s}{v:.3f}" if isinstance(v, float) else f"{k:32s}{v}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 1 the command ran and failed (a flight that did not complete,
    a replay that differs), 2 a user error (option, file, configuration: one line naming
    it, no traceback), 130 interrupted (Ctrl-C), 141 output pipe closed (``| head``).
    Anything else is a crash: the traceback and a non-zero code, as Python gives it."""
    argv = sys.argv[1:] if argv is None else argv
    command = _command(argv) or ""  # "": the top-level help, which lists no command's options
    try:
        args = build_parser(command).parse_args(argv)
    except SystemExit as e:  # a refused option (2, message printed) or --help (0)
        return e.code if isinstance(e.code, int) else 2
    except ModuleNotFoundError as e:  # `sitl` adds the simulator's options
        print(f"companion {command}: needs {e.name}: pip install 'agile-companion[sim]'", file=sys.stderr)
        return 2
    try:
        return _dispatch(args)
    except ConfigError as e:
        print(f"companion {args.command}: configuration error: {e}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as e:
        if isinstance(e, BrokenPipeError):
            raise
        where = f"{e.filename}: " if getattr(e, "filename", None) and str(e.filename) not in str(e) else ""
        print(f"companion {args.command}: {where}{e.strerror if isinstance(e, OSError) and e.strerror else e}",
              file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        if args.command in SIM_COMMANDS and e.name in ("numba", "matplotlib"):
            extra = "sim" if e.name == "numba" else "plots"
            print(f"companion {args.command}: needs {e.name}: pip install 'agile-companion[{extra}]'", file=sys.stderr)
            return 2
        raise
    except KeyboardInterrupt:
        print(f"companion {args.command}: interrupted", file=sys.stderr)
        return 130


def entry() -> int:
    """The console script: ``main`` with a closed output pipe (``companion ... | head``)
    ending quietly, as a Unix tool does."""
    try:
        code = main()
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        # Python would report the flush at exit again: point stdout at nothing first.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(entry())
