"""The experiment commands (``fly``, ``estimate``, ``bench``, ``trajectory``, ``calibrate-mag``,
``identify-thrust``): settings from TOML, the pieces built from them, a lockstep run, its metrics."""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimator import (
    AttitudeSample, Estimator, EstimatorConfig, GnssFix, MagCalibration, MagSample, NoiseParams, fit_ellipsoid,
)
from offboard import (
    GeometricConfig, GeometricController, MpcConfig, MpcController, Pilot, PilotConfig, VehicleParams,
)
from offboard.rate_model import identify_rates
from offboard.thrust_model import ThrustModel, identify_thrust
from sitl import (
    ImuConfig, SimConfig, calibration_dance, heading_errors, lockstep_speed, rate_identification_flight,
    thrust_identification_flight,
)
from sitl.faults import FaultConfig, FaultInjector, fault_metrics, parse_fault

from .config import CONFIG_DIR, apply_overrides, build, load_toml, merge
from .flight import FailsafeConfig, MissionConfig
from .lockstep import LockstepConfig, flight_metrics, fly
from .trajectories import library_config, load_trajectory, make_trajectory  # noqa: F401 (re-exported)

DEFAULT_FILES = ("vehicle.toml", "sitl.toml", "estimator.toml", "controller.toml")
# The service's file, of which experiments take the mission's take-off and the failsafe
# rules' settings (a lockstep mission always starts itself).
SERVICE_FILE = "companion.toml"


@dataclass(frozen=True)
class ExperimentSettings:
    """Everything a lockstep experiment is built from; one TOML table per field.
    ``mission`` and ``failsafe`` default to the service's (``config/companion.toml``)."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    thrust: ThrustModel = field(default_factory=ThrustModel)
    sim: SimConfig = field(default_factory=SimConfig)
    lockstep: LockstepConfig = field(default_factory=LockstepConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    geometric: GeometricConfig = field(default_factory=GeometricConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    mission: MissionConfig = field(default_factory=MissionConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)


def load_settings(
    extra: list[Path] = (), sim_overrides: list[str] = (), overrides: list[str] = (), world_overrides: list[str] = ()
) -> ExperimentSettings:
    """Defaults from ``config/`` (and the service's ``[mission]`` and ``[failsafe]`` tables) merged with
    ``extra`` files, then ``--noise`` overrides
    (keys relative to ``[sim]``) and general overrides (dotted from the top).

    The simulator flies the configured airframe, changed by ``world_overrides`` (keys of
    ``[vehicle]``) only on the simulated side: that is how model error is injected.
    The table is validated after each file is merged in, so an error names the file that made it invalid.
    """
    service = CONFIG_DIR / SERVICE_FILE
    service_table = load_toml(service)
    table: dict = {name: service_table.get(name, {}) for name in ("mission", "failsafe")}
    build(ExperimentSettings, table, str(service))
    for path in [CONFIG_DIR / name for name in DEFAULT_FILES] + list(extra):
        t = load_toml(path)
        # Merged first, then checked: an error names the file that made the table invalid.
        table = merge(table, t)
        build(ExperimentSettings, table, str(path))
    if sim_overrides:
        table["sim"] = apply_overrides(table.get("sim", {}), sim_overrides)
        build(ExperimentSettings, table, "--noise")
    table = apply_overrides(table, overrides)
    settings = build(ExperimentSettings, table, "configuration")
    world = build(VehicleParams, apply_overrides(table.get("vehicle", {}), world_overrides), "--world")
    return dataclasses.replace(settings, sim=dataclasses.replace(settings.sim, vehicle=world))


def _settings_for(args) -> ExperimentSettings:
    settings = load_settings(args.config, args.noise, world_overrides=args.world)
    sim = dataclasses.replace(settings.sim, gnss=dataclasses.replace(settings.sim.gnss, latency=args.delay))
    est = settings.estimator
    if args.preset:
        est = dataclasses.replace(est, preset=args.preset)
    # The estimator is told the latency a careful integrator would configure: the true
    # one, unless the experiment is to show what leaving it uncompensated costs.
    est = dataclasses.replace(est, gnss_latency_s=0.0 if args.no_compensation else args.delay)
    if getattr(args, "datasheet", False):
        est = dataclasses.replace(est, noise=imu_noise_from_sensor(est.noise_params, sim.imu))
    return dataclasses.replace(settings, sim=sim, estimator=est)


def imu_noise_from_sensor(noise: NoiseParams, imu: ImuConfig) -> NoiseParams:
    """The filter's IMU noise densities set from the (simulated) IMU's datasheet values, as an
    integrator configures a new sensor: white noise σ per sample at ``rate_hz`` is a density
    σ/sqrt(rate); bias walks carry over as they are."""
    root = math.sqrt(imu.rate_hz)
    return dataclasses.replace(
        noise, gyro_noise=imu.gyro_noise / root, accel_noise=imu.accel_noise / root,
        gyro_bias_walk=imu.gyro_bias_walk, accel_bias_walk=imu.accel_bias_walk,
    )


def _estimator_latency(settings: ExperimentSettings) -> dict[type, float]:
    e = settings.estimator
    return {GnssFix: e.gnss_latency_s, MagSample: e.mag_latency_s, AttitudeSample: e.attitude_latency_s}


def make_pilot(controller: str, settings: ExperimentSettings, with_estimator: bool = True) -> Pilot:
    """The configured Pilot: ``controller`` ("mpc" or "geometric") with the geometric
    fallback, the thrust model and (``with_estimator``) a fresh estimator."""
    if controller == "geometric":
        ctrl = GeometricController(settings.vehicle, settings.geometric)
    elif controller == "mpc":
        ctrl = MpcController(settings.vehicle, settings.mpc)
    else:
        raise ValueError(f"unknown controller {controller!r}: mpc or geometric")
    estimator = Estimator(settings.estimator) if with_estimator else None
    # Simulated time does not wait for a slow solve, so lockstep flies without a budget and
    # stays deterministic; solve times are still measured and reported.
    return Pilot(ctrl, settings.vehicle, settings.thrust, estimator,
                 PilotConfig(solve_budget_ms=None, fallback=settings.geometric))


def _fly(traj, settings: ExperimentSettings, controller: str, state_source: str, with_estimator: bool, seed: int,
         faults: FaultInjector | None = None):
    """One lockstep flight through the companion core, under the service's mission and failsafe rules."""
    return fly(
        traj, settings.sim, make_pilot(controller, settings, with_estimator), mission=settings.mission,
        failsafe=settings.failsafe, estimator_latency=_estimator_latency(settings), state_source=state_source,
        seed=seed, config=settings.lockstep, faults=faults,
    )


def _plot(args, log, traj, estimation: bool, tracking: bool) -> None:
    if args.plot is not None:
        from .plots import write_plots

        write_plots(log, traj, args.plot, estimation=estimation, tracking=tracking)


def fly_experiment(traj, settings: ExperimentSettings, controller: str, state_source: str, seed: int,
                   fault_specs: tuple[str, ...] | list[str] = ()):
    """One closed-loop flight: ``(metrics, FlightLog)``. With ``fault_specs``
    (``KIND@T[:DURATION][=MAGNITUDE]``, see ``sitl.faults``; a bad one is a ValueError
    before anything flies) the metrics add ``faults``, ``failsafe_events``, ``fc_final_mode`` and the
    ``fault_<i>_*`` keys."""
    faults = tuple(parse_fault(spec, settings.faults) for spec in fault_specs)
    injector = FaultInjector(faults, settings.faults, seed, settings.sim.gnss.frame) if faults else None
    log = _fly(traj, settings, controller, state_source, with_estimator=state_source == "ekf", seed=seed,
               faults=injector)
    result = flight_metrics(log, traj)
    result["estimator_health"] = log.estimator_health
    if injector is not None:
        result.update(fault_metrics(log, traj, faults, injector, settings.faults))
    return result, log


def run_fly(args) -> tuple[dict, dict | None]:
    """Thesis 5.5, closed loop, with ``--fault`` as in ``fly_experiment``."""
    settings = _settings_for(args)
    traj = load_trajectory(args.trajectory, args.mode)
    ekf = args.state == "ekf"
    result, log = fly_experiment(traj, settings, args.controller, args.state, args.seed, args.fault)
    _plot(args, log, traj, estimation=ekf, tracking=True)
    benchmark = None
    if args.compare and ekf:
        benchmark = flight_metrics(_fly(traj, settings, args.controller, "truth", False, args.seed), traj)
        result.update({f"benchmark_{k}": v for k, v in benchmark.items() if k.startswith("tracking_")})
    return result, benchmark


def run_estimate(args) -> dict:
    """Thesis 5.4: the geometric baseline flies on truth; the estimator runs alongside."""
    if args.fault:
        raise ValueError("--fault is for companion fly (closed loop under the service's failsafe rules)")
    settings = _settings_for(args)
    traj = load_trajectory(args.trajectory, args.mode)
    log = _fly(traj, settings, "geometric", "truth", with_estimator=True, seed=args.seed)
    _plot(args, log, traj, estimation=True, tracking=False)
    m = flight_metrics(log, traj)
    out = {k: v for k, v in m.items() if k.startswith("estimation_")}
    out.update({"completed": m["completed"], "crashed": m["crashed"], "wall_s": m["wall_s"]})
    health = out["estimator_health"] = log.estimator_health
    for kind in ("gnss", "gnss_velocity", "mag", "attitude"):
        if kind in health:
            out[f"{kind}_nis_mean_per_dof"] = health[kind]["nis_mean_per_dof"]
            out[f"{kind}_rejected"] = health[kind]["rejected"]
    if args.compare and args.delay > 0.0 and not args.no_compensation:
        # What compensation buys: the same flight with the estimator told "no latency".
        blind = dataclasses.replace(settings, estimator=dataclasses.replace(settings.estimator, gnss_latency_s=0.0))
        um = flight_metrics(_fly(traj, blind, "geometric", "truth", True, args.seed), traj)
        out.update({f"uncompensated_{k[len('estimation_'):]}": v for k, v in um.items() if k.startswith("estimation_")})
    return out


def recorded_mag_fields(path: Path) -> np.ndarray:
    """Every magnetometer sample (N, 3) body frame in a recording, decoded again with the
    recorded configuration's decoder (axis mapping and scale applied, no calibration)."""
    from links import MagDecoder

    from .recording import RawRecord, read_recording, recording_metadata
    from .service import settings_from_table

    meta = recording_metadata(path)
    if "config" not in meta:
        raise ValueError(f"{path}: no service configuration in this recording")
    decoder = MagDecoder(settings_from_table(meta["config"], f"{path} (recorded configuration)").links.mag.decoder)
    fields = [m.field for r in read_recording(path) if isinstance(r, RawRecord) and r.link == "mag"
              for m in decoder.decode(r.t, r.data)]
    return np.array(fields).reshape(-1, 3)


def run_calibrate_mag(args) -> tuple[dict, str]:
    """Hard/soft-iron fit of a calibration dance — simulated with the ``[sim.mag]``
    distortion (``--simulate``, ``--noise``/``--config``) or flown and recorded
    (``--recording``, ``--ulog``, ``--csv``) — its quality; returns the JSON result and the TOML table to store.
    ``mag_heading_rmse_deg_*`` (simulated only): heading error of the noise-free distorted
    sensor through a level turn, raw and calibrated."""
    from .logcommands import measured_mag_fields

    t0 = time.perf_counter()
    measured = measured_mag_fields(args)
    if args.simulate == (measured is not None):
        raise ValueError("calibrate-mag: give --simulate, --recording FILE, --ulog FILE or --csv FILE")
    if measured is not None:
        path, fields = measured
        if len(fields) < 20:
            raise ValueError(f"{path}: {len(fields)} magnetometer samples, too few to calibrate")
        cal = fit_ellipsoid(fields, min_coverage=args.min_coverage)
        result = {"mag_offset": cal.offset.tolist(), "mag_matrix": cal.matrix.tolist(), "mag_samples": len(fields),
                  "mag_residual_rms": cal.residual_rms, "mag_coverage": cal.coverage}
    else:
        mag = load_settings(args.config, args.noise).sim.mag
        samples = calibration_dance(mag, seed=args.seed, duration_s=args.duration)
        cal = fit_ellipsoid(np.array([s.field for s in samples]), min_coverage=args.min_coverage)
        rms_deg = lambda c: float(np.degrees(np.sqrt(np.mean(heading_errors(mag, c) ** 2))))
        result = {
            "mag_offset": cal.offset.tolist(), "mag_matrix": cal.matrix.tolist(), "mag_samples": len(samples),
            "mag_residual_rms": cal.residual_rms, "mag_coverage": cal.coverage,
            "mag_heading_rmse_deg_uncalibrated": rms_deg(MagCalibration()),
            "mag_heading_rmse_deg_calibrated": rms_deg(cal),
        }
    result["wall_s"] = time.perf_counter() - t0
    rows = ", ".join(f"[{', '.join(f'{v:.9g}' for v in row)}]" for row in cal.matrix)
    toml = (
        "# companion calibrate-mag: hard/soft iron, calibrated = matrix @ (raw - offset)\n"
        "[estimator.mag_calibration]\n"
        f"offset = [{', '.join(f'{v:.9g}' for v in cal.offset)}]\n"
        f"matrix = [{rows}]\n"
        "fitted = true\n"
        f"residual_rms = {cal.residual_rms:.6g}\n"
        f"coverage = {cal.coverage:.6g}\n"
    )
    return result, toml


def run_identify_thrust(args) -> tuple[dict, str]:
    """Simulated thrust identification flight in the ``[sim]`` world (``--noise``, e.g.
    ``fc.thrust_curve=0.3``) with the ``--world`` airframe, flown on the configured thrust
    model and fitted with the configured mass and motor time constant; returns the JSON
    result and the ``[thrust]`` TOML table to store. ``sim_*``: the simulated truth."""
    if not args.simulate:
        raise ValueError("identify-thrust: no flight-log input exists yet; use --simulate")
    t0 = time.perf_counter()
    settings = load_settings(args.config, args.noise, world_overrides=args.world)
    vehicle, sim = settings.vehicle, settings.sim
    u, specific_force_z = thrust_identification_flight(sim, args.seed, prior=settings.thrust, mass=vehicle.mass)
    fit = identify_thrust(u, vehicle.mass * specific_force_z, dt=1.0 / sim.imu.rate_hz,
                          motor_time_constant=vehicle.motor_time_constant)
    model = fit.model
    true_model = ThrustModel(thrust_max=sim.vehicle.thrust_max, curve=sim.fc.thrust_curve)
    result = {
        "thrust_max": model.thrust_max, "thrust_curve": model.curve,
        "thrust_hover_throttle": model.hover_throttle(vehicle.hover_thrust),
        "thrust_residual_rms_n": fit.residual_rms_n, "thrust_u_min": fit.u_min, "thrust_u_max": fit.u_max,
        "thrust_samples": fit.samples,
        "prior_hover_throttle": settings.thrust.hover_throttle(vehicle.hover_thrust),
        "sim_thrust_max": true_model.thrust_max, "sim_thrust_curve": true_model.curve,
        "sim_hover_throttle": true_model.hover_throttle(sim.vehicle.hover_thrust),
        "wall_s": time.perf_counter() - t0,
    }
    toml = (
        "# companion identify-thrust: T = thrust_max (curve u^2 + (1 - curve) u), u the FC's normalised thrust\n"
        "[thrust]\n"
        f"thrust_max = {model.thrust_max:.6g}\n"
        f"curve = {model.curve:.6g}\n"
    )
    return result, toml


def recorded_rates(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(t_cmd, commanded (m, 3), t, measured (n, 3))`` of a recording: the body rates of
    every setpoint sent and the estimator's body rate (bias-corrected gyro) of every estimate."""
    from .recording import EstimateRecord, SetpointRecord, read_recording

    cmd_t, cmd, est_t, est = [], [], [], []
    for r in read_recording(path):
        if isinstance(r, SetpointRecord):
            cmd_t.append(r.t)
            cmd.append(r.body_rates)
        elif isinstance(r, EstimateRecord):
            est_t.append(r.t)
            est.append(r.omega)
    if not cmd_t or not est_t:
        raise ValueError(f"{path}: {len(cmd_t)} setpoints and {len(est_t)} estimates; both are needed")
    return np.array(cmd_t), np.array(cmd).reshape(-1, 3), np.array(est_t), np.array(est).reshape(-1, 3)


def run_identify_rates(args) -> tuple[dict, str]:
    """The FC's body-rate time constants (``offboard.rate_model``) from a flight: the
    simulated rate-doublet flight on the ``[sim.fc]`` FC (``--simulate``; ``--noise
    fc.rate_lag=[...]`` or ``--config config/fc_px4.toml`` for PX4's lag) or a recording
    (``--recording``: setpoints against estimated body rates); returns the JSON result and
    the ``[mpc]`` TOML table to store. ``sim_rate_lag`` (simulated only): the FC's setpoint lag."""
    if args.simulate == (args.recording is not None):
        raise ValueError("give --simulate or --recording FILE")
    t0 = time.perf_counter()
    if args.recording is not None:
        data = recorded_rates(args.recording)
    else:
        sim = load_settings(args.config, args.noise).sim
        data = rate_identification_flight(sim, seed=args.seed)
    fit = identify_rates(*data)
    result = {f"rate_time_constant_{a}_s": float(v) for a, v in zip(("roll", "pitch", "yaw"), fit.time_constant)}
    result.update({f"rate_residual_rms_{a}": float(v) for a, v in zip(("roll", "pitch", "yaw"), fit.residual_rms)})
    result.update({"rate_time_constant": fit.time_constant.tolist(), "rate_samples": fit.samples})
    if args.recording is None:
        result["sim_rate_lag"] = list(sim.fc.rate_lag)
    result["wall_s"] = time.perf_counter() - t0
    return result, fit.toml("# companion identify-rates: first-order FC body-rate response per axis (roll, pitch, yaw), s\n")


def run_bench(seconds: float = 20.0) -> dict:
    from estimator import benchmark as ekf_benchmark
    from offboard import mpc_benchmark

    out: dict = {}
    out.update(ekf_benchmark(seconds=seconds, delay=0.4, config=load_settings().estimator))
    out["lockstep_realtime_factor"] = lockstep_speed(seconds=min(seconds, 10.0))
    t0 = time.perf_counter()
    out.update(mpc_benchmark(make_trajectory("race", 3)))
    out["mpc_bench_wall_s"] = time.perf_counter() - t0
    return out
