"""The simulated vehicle: world + flight controller + sensors on one simulated clock.

``advance`` runs one numba kernel per event-free segment (see ``sitl.world`` for why numba):
it steps the world on its grid (RK4 at ``world_rate_hz``), ticks the FC on its own grid and
lands exactly on every sensor sample time in between, recording the truth there. Python
handles what is slow and rare: the FC's mode logic (segments end at the offboard-loss
deadline and at touchdowns), turning truth rows into measurements, and delivery at
``t + latency``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np

from offboard.model import VehicleParams, allocation_matrix
from offboard.thrust_model import ThrustModel

from .fc import FcConfig, FlightController, fc_tick
from .sensors import (
    AttitudeConfig, AttitudeSensor, GnssConfig, GnssSensor, ImuConfig, ImuSensor, MagConfig,
    MagSensor, NormalBlocks, Sensor,
)
from .world import F, P, Q, ROW_SIZE, V, W, GroundConfig, World, step, truth_row

# Times closer than this are the same instant (grids are built from integer counters).
_EPS = 1e-9


@dataclass
class TruthState:
    """True state at ``t``: ``p``, ``v`` (3,) ENU; ``q`` (4,) body -> world; ``omega`` (3,)
    body; ``accel`` (3,) world linear acceleration; ``specific_force`` (3,) body, what an
    accelerometer reads; ``rotor_thrust`` (4,) N."""

    t: float
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    omega: np.ndarray
    accel: np.ndarray
    specific_force: np.ndarray
    rotor_thrust: np.ndarray


@dataclass(frozen=True)
class SimConfig:
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    fc: FcConfig = field(default_factory=FcConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)
    gnss: GnssConfig = field(default_factory=GnssConfig)
    mag: MagConfig = field(default_factory=MagConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    world_rate_hz: float = field(default=1000.0, metadata={"range": (1000.0, 20000.0), "unit": "Hz"})


def hover_throttle(config: SimConfig) -> float:
    """Normalised thrust that holds this vehicle's weight, true motor curve included."""
    v = config.vehicle
    return ThrustModel(thrust_max=v.thrust_max, curve=config.fc.thrust_curve).hover_throttle(v.hover_thrust)


def _sample_times(k0: int, rate: float, t_end: float) -> np.ndarray:
    """Times k / rate for k >= k0 up to ``t_end``, from integers so grids never drift."""
    k1 = int(np.floor((t_end + _EPS) * rate))
    return np.arange(k0, k1 + 1) / rate


@numba.njit(cache=True)
def _simulate(x, contact, f_target, fs, fc_prm, sp, mode, B, w_prm, A, work, clock,
              world_rate, fc_rate, t_end, sample_t, rows, gyro_noise):
    """Run from ``clock[0]`` to ``t_end`` or the first touchdown, whichever comes first.

    ``clock`` (3,) = [t, world nodes passed, next FC tick index], updated in place. Truth
    rows at ``sample_t`` (n,) up to the time reached go to ``rows`` (n, ROW_SIZE). Returns
    (FC gyro-noise rows used, touched down).
    """
    t, kw, kf = clock[0], clock[1], clock[2]
    n = sample_t.shape[0]
    i = 0
    used = 0
    touched = False
    while True:
        t_fc = kf / fc_rate
        if t >= t_fc - _EPS:
            fc_tick(mode, sp, fs, fc_prm, x, contact[0] > 0.0, gyro_noise[used], B, f_target)
            used += 1
            kf += 1.0
            t_fc = kf / fc_rate
        while i < n and sample_t[i] <= t + _EPS:
            truth_row(x, contact, w_prm, rows[i])
            i += 1
        if touched or t >= t_end - _EPS:
            break
        t_w = (kw + 1.0) / world_rate
        t_next = min(t_w, t_fc, t_end)
        if i < n:
            t_next = min(t_next, sample_t[i])
        touched = step(x, contact, f_target, t_next - t, w_prm, A, work)
        t = t_next
        if t >= t_w - _EPS:
            kw += 1.0
    clock[0], clock[1], clock[2] = t, kw, kf
    return used, touched


class SimVehicle:
    """World, FC and sensors on simulated time, driven by ``set_setpoint`` / ``advance``.

    ``hovering=True``: in the air at ``position``, armed, in offboard, rotors at hover
    thrust (steady state). ``hovering=False``: disarmed at ``position``; resting on the
    ground for z <= 0 (the default), else falling from there.
    """

    def __init__(self, config: SimConfig, seed: int = 0, position=(0.0, 0.0, 0.0), yaw: float = 0.0,
                 hovering: bool = True) -> None:
        self.config = config
        streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(5)]
        self.world = World(config.vehicle, config.ground, config.world_rate_hz)
        self.fc = FlightController(config.fc, config.vehicle)
        self.imu = ImuSensor(config.imu, streams[0])
        self.attitude = AttitudeSensor(config.attitude, streams[1])
        self.gnss = GnssSensor(config.gnss, streams[2])
        self.mag = MagSensor(config.mag, streams[3])
        self._sensors: tuple[Sensor, ...] = (self.imu, self.attitude, self.gnss, self.mag)
        self._next_k = [1] * len(self._sensors)
        self._fc_noise = NormalBlocks(streams[4], 3)
        self._clock = np.zeros(3)
        self._f_target = np.zeros(4)
        self._pending: list[tuple[float, object]] = []
        if hovering:
            hover = np.linalg.solve(allocation_matrix(config.vehicle), [config.vehicle.hover_thrust, 0.0, 0.0, 0.0])
            self.world.reset(position, yaw, rotor_thrust=hover)
            self._f_target[:] = hover
            self.fc.handover(0.0, hover_throttle(config))
        else:
            self.world.reset(position, yaw)
        self.fc.update(0.0, self.world.on_ground, False)

    @property
    def t(self) -> float:
        return float(self._clock[0])

    @property
    def crashed(self) -> bool:
        return self.world.crashed

    def set_setpoint(self, body_rates: np.ndarray, thrust_normalized: float,
                     angular_accel_ff: np.ndarray | None = None) -> None:
        """Rate setpoint (3,) body FLU rad/s and normalised thrust in [0, 1], optional
        reference angular acceleration (3,) rad/s², stamped now."""
        self.fc.set_setpoint(self.t, body_rates, thrust_normalized, angular_accel_ff)

    def advance(self, until: float) -> list[tuple[float, object]]:
        """Simulate up to ``until``; every measurement delivered in (previous t, until] as
        (arrival time, measurement), sorted by arrival (ties in sensor order)."""
        w = self.world
        while self.t < until - _EPS:
            t = self.t
            self.fc.update(t, w.on_ground, False)
            seg_end = until
            deadline = self.fc.offboard_deadline()
            if deadline is not None and deadline > t + _EPS:
                seg_end = min(seg_end, deadline)
            times = [_sample_times(k, s.rate_hz, seg_end) for k, s in zip(self._next_k, self._sensors)]
            sample_t = np.unique(np.concatenate(times))
            rows = np.empty((sample_t.shape[0], ROW_SIZE))
            n_ticks = int(np.floor((seg_end + _EPS) * self.fc.config.rate_hz) - self._clock[2]) + 2
            used, touched = _simulate(
                w.state, w.contact, self._f_target, self.fc.state, self.fc.params, self.fc.setpoint,
                self.fc.kernel_mode, self.fc.mixer_inverse, w.params, w.allocation, w.work, self._clock,
                w.rate_hz, self.fc.config.rate_hz, seg_end, sample_t, rows, self._fc_noise.peek(max(n_ticks, 1)),
            )
            self._fc_noise.consume(used)
            t_reached = self.t
            if touched:
                self.fc.update(t_reached, w.on_ground, True)
            for j, (sensor, ts) in enumerate(zip(self._sensors, times)):
                ts = ts[ts <= t_reached + _EPS]
                if ts.size == 0:
                    continue
                self._next_k[j] += ts.size
                sensor_rows = rows[np.searchsorted(sample_t, ts - _EPS)]
                self._pending.extend((m.t + sensor.latency, m) for m in sensor.measure(ts, sensor_rows))
        w.t = self.t
        self.fc.update(self.t, w.on_ground, False)
        self._pending.sort(key=lambda item: item[0])
        cut = 0
        while cut < len(self._pending) and self._pending[cut][0] <= until + _EPS:
            cut += 1
        out, self._pending = self._pending[:cut], self._pending[cut:]
        return out

    def truth(self) -> TruthState:
        x = self.world.state
        a, sf = self.world.accelerations()
        return TruthState(self.t, x[P].copy(), x[V].copy(), x[Q].copy(), x[W].copy(), a, sf, x[F].copy())


def lockstep_speed(seconds: float = 10.0) -> float:
    """Simulated seconds per wall second of world + FC + sensors hovering on a constant
    setpoint re-sent at 100 Hz (as a controller would), after JIT warm-up."""
    config = SimConfig()
    u = hover_throttle(config)
    rates = np.zeros(3)
    SimVehicle(config, hovering=True, position=(0.0, 0.0, 1.0)).advance(0.05)
    vehicle = SimVehicle(config, hovering=True, position=(0.0, 0.0, 1.0))
    steps = int(round(seconds * 100.0))
    start = time.perf_counter()
    for k in range(1, steps + 1):
        vehicle.set_setpoint(rates, u)
        vehicle.advance(k * 0.01)
    return seconds / (time.perf_counter() - start)
