"""A PX4-like flight controller: arming, offboard mode and its loss failsafe, body-rate PID,
airmode mixer, and the level/descent controller the failsafe flies.

Split in two: ``FlightController`` (Python) keeps the slow logic — arming, modes, setpoint
stream and offboard-loss timer — evaluated by ``sitl.vehicle`` at event boundaries;
``fc_tick`` (numba, see ``sitl.world`` for why) is one control period of the fast loop and
runs inside the vehicle kernel between events.

Rate loop: ``alpha = Kp e + I + Kd (alpha_ff - d(gyro)/dt) + alpha_ff``, in angular
acceleration (rad/s², so gains are independent of the airframe), times the inertia for the
torque. The gyro is filtered like PX4's ``VehicleAngularVelocity``: the rate that P and I
see through a 2nd-order Butterworth low-pass at ``gyro_cutoff_hz`` (IMU_GYRO_CUTOFF), D
the derivative of the unfiltered gyro through its own at ``d_cutoff_hz``
(IMU_DGYRO_CUTOFF). Without them a noisy gyro goes straight into the torque (a P gain of
120 /s turns 1 rad/s of noise per sample into 120 rad/s² of angular acceleration, the
unfiltered derivative into far more), saturates the mixer and shakes the hovering vehicle.
The gains are tuned with the filters in the loop: the filter's lag made the previous roll /
pitch P of 200 /s overshoot a rate step by 25 %; 120 /s rises in 28 ms with 1.4 %.
D acts on the measurement (no kick on setpoint steps); the optional reference angular
acceleration ``alpha_ff`` is the setpoint's derivative, so it also turns D into a D on the
error and a ramp is tracked with only the filter's group delay (5.6 ms at 40 Hz) left.
The integrator is clamped, frozen on an axis whose output the mixer saturated in the
direction of the error, and reset while the vehicle rests on the ground (PX4's landed
state).

Mixer (quad-X, where equal thrust on all rotors is pure collective): roll/pitch first,
scaled down only if their spread alone exceeds the rotor range; then collective shifted
into the range that keeps them (airmode); yaw last, scaled to what is left.

Thrust: the normalised setpoint ``u`` is mapped like PX4 after its linearisation,
``T = u · 4 · rotor_thrust_max`` split over the rotors; the true motors then produce
``f_max (k m² + (1 - k) m)`` for a motor command ``m = f / f_max``, with ``k`` =
``FcConfig.thrust_curve`` the residual curve (0: exact) that a ``ThrustModel``
identification should recover.

Simplifications: the FC's gyro has white noise only (PX4's estimator removes its bias);
the level controller uses the true attitude and vertical velocity (the FC's own EKF is
good at both); landing is detected from ground contact.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum

import numba
import numpy as np

from offboard.model import VehicleParams, allocation_matrix

from .world import rotation

# Kernel mode codes.
MOTORS_OFF, RATES, LEVEL = 0, 1, 2

# Setpoint vector layout: body rates (3), normalised thrust, angular-accel ff (3), vz ref.
SP_RATES, SP_THRUST, SP_FF, SP_VZ = 0, 3, 4, 7
N_SETPOINT = 8

# FC state vector layout.
# Integrator (3), filtered gyro derivative (3), previous gyro (3), mixer saturation (3),
# vertical-velocity integrator, "previous gyro valid" flag, filtered rate (3), the two
# biquads' delay elements (3 axes x 2 each: rate filter, derivative filter), the lagged
# rate setpoint (3) of the rate-lag profile.
_I, _DF, _GPREV, _SAT, _VZ_INT, _HAS_PREV, _RF, _RATE_Z, _D_Z, _SP_LAG = 0, 3, 6, 9, 12, 13, 14, 17, 23, 29
N_FC_STATE = 32

# FC parameter vector layout.
_KP, _KI, _KD, _ILIM = 0, 3, 6, 9
(_GYRO_SIGMA, _DT, _LEVEL_P, _VZ_P, _VZ_I, _VZ_ILIM, _CURVE, _FMIN, _FMAX, _MASS, _G) = range(12, 23)
_J, _RATE_MAX = 23, 26
# Biquad coefficients [b0, b1, b2, a1, a2] of the rate and the derivative low-pass.
_RATE_LPF, _D_LPF = 29, 34
# Per-tick smoothing factor 1 - exp(-dt / tau) of the rate-setpoint lag (3), 1: no lag.
_LAG_ALPHA = 39
N_FC_PARAMS = 42


def butterworth2(sample_hz: float, cutoff_hz: float) -> np.ndarray:
    """``[b0, b1, b2, a1, a2]`` of a 2nd-order Butterworth low-pass (bilinear transform,
    cutoff pre-warped), as PX4's ``LowPassFilter2p``; ``cutoff_hz = 0`` passes through."""
    if cutoff_hz <= 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0, 0.0])
    w = np.tan(np.pi * cutoff_hz / sample_hz)
    c = 1.0 + np.sqrt(2.0) * w + w * w
    b0 = w * w / c
    return np.array([b0, 2.0 * b0, b0, 2.0 * (w * w - 1.0) / c, (1.0 - np.sqrt(2.0) * w + w * w) / c])


@dataclass(frozen=True)
class FcConfig:
    """Flight-controller parameters. Rate gains in angular-acceleration units per axis
    (roll, pitch, yaw): P 1/s, I 1/s², D dimensionless, I limit rad/s²."""

    rate_hz: float = field(default=1000.0, metadata={"range": (400.0, 8000.0), "unit": "Hz"})
    rate_p: tuple[float, float, float] = field(default=(120.0, 120.0, 120.0), metadata={"range": (0.0, 1000.0), "unit": "1/s"})
    rate_i: tuple[float, float, float] = field(default=(40.0, 40.0, 20.0), metadata={"range": (0.0, 10000.0), "unit": "1/s^2"})
    rate_d: tuple[float, float, float] = field(default=(2.5, 2.5, 2.0), metadata={"range": (0.0, 10.0), "unit": ""})
    rate_i_limit: tuple[float, float, float] = field(default=(100.0, 100.0, 50.0), metadata={"range": (0.0, 10000.0), "unit": "rad/s^2"})
    # PX4 IMU_GYRO_CUTOFF / IMU_DGYRO_CUTOFF defaults; 0 turns a filter off.
    gyro_cutoff_hz: float = field(default=40.0, metadata={"range": (0.0, 1000.0), "unit": "Hz"})
    d_cutoff_hz: float = field(default=30.0, metadata={"range": (0.0, 1000.0), "unit": "Hz"})
    # White noise per FC sample. The gyro is the one whose 400 Hz averages the companion
    # gets at 1°/s (Table 8): the same density is 1°/s x sqrt(1000 / 400) per 1 kHz sample.
    gyro_noise: float = field(default=np.radians(1.0) * np.sqrt(2.5), metadata={"range": (0.0, 5.0), "unit": "rad/s"})
    # COM_OF_LOSS_T: setpoint silence after which offboard is lost.
    offboard_loss_timeout: float = field(default=0.5, metadata={"range": (0.01, 60.0), "unit": "s"})
    # Offboard is accepted only after the setpoint stream has lived this long; PX4 (main
    # 2026-03, measured) needs just one setpoint within COM_OF_LOSS_T: 0.
    offboard_entry_time: float = field(default=0.0, metadata={"range": (0.0, 60.0), "unit": "s"})
    level_p: float = field(default=8.0, metadata={"range": (0.1, 100.0), "unit": "1/s"})
    land_speed: float = field(default=0.5, metadata={"range": (0.05, 5.0), "unit": "m/s"})
    vz_p: float = field(default=4.0, metadata={"range": (0.0, 100.0), "unit": "1/s"})
    vz_i: float = field(default=2.0, metadata={"range": (0.0, 100.0), "unit": "1/s^2"})
    vz_i_limit: float = field(default=4.0, metadata={"range": (0.0, 30.0), "unit": "m/s^2"})
    thrust_curve: float = field(default=0.0, metadata={"range": (0.0, 0.99), "unit": ""})
    # Rate-lag profile: the rate setpoint passes a first-order lag with these time constants
    # (roll, pitch, yaw) before the rate loop, which then tracks the lagged setpoint with its
    # derivative as feed-forward (the companion's angular-acceleration feed-forward is not
    # used, as PX4 gets none over SET_ATTITUDE_TARGET). 0 on all axes: no lag, this FC's own
    # fast loop. ``config/fc_px4.toml`` sets the lag measured on PX4 SITL + SIH.
    rate_lag: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata={"range": (0.0, 2.0), "unit": "s"})

    def __post_init__(self) -> None:
        for name in ("gyro_cutoff_hz", "d_cutoff_hz"):
            if getattr(self, name) >= 0.5 * self.rate_hz:
                raise ValueError(f"{name} = {getattr(self, name)} Hz must be below half of rate_hz = {self.rate_hz} Hz")


def fc_parameters(config: FcConfig, vehicle: VehicleParams) -> np.ndarray:
    """Flat parameter vector ``fc_tick`` reads, (N_FC_PARAMS,)."""
    prm = np.zeros(N_FC_PARAMS)
    dt = 1.0 / config.rate_hz
    prm[_KP : _KP + 3] = config.rate_p
    prm[_KI : _KI + 3] = config.rate_i
    prm[_KD : _KD + 3] = config.rate_d
    prm[_ILIM : _ILIM + 3] = config.rate_i_limit
    prm[_RATE_LPF : _RATE_LPF + 5] = butterworth2(config.rate_hz, config.gyro_cutoff_hz)
    prm[_D_LPF : _D_LPF + 5] = butterworth2(config.rate_hz, config.d_cutoff_hz)
    prm[_GYRO_SIGMA] = config.gyro_noise
    prm[_DT] = dt
    prm[_LEVEL_P] = config.level_p
    prm[_VZ_P] = config.vz_p
    prm[_VZ_I] = config.vz_i
    prm[_VZ_ILIM] = config.vz_i_limit
    prm[_CURVE] = config.thrust_curve
    prm[_FMIN] = vehicle.rotor_thrust_min
    prm[_FMAX] = vehicle.rotor_thrust_max
    prm[_MASS] = vehicle.mass
    prm[_G] = vehicle.gravity
    prm[_J : _J + 3] = vehicle.inertia
    prm[_RATE_MAX : _RATE_MAX + 3] = vehicle.body_rate_max
    tau = np.asarray(config.rate_lag, dtype=float)
    prm[_LAG_ALPHA : _LAG_ALPHA + 3] = np.where(tau > 0.0, -np.expm1(-dt / np.maximum(tau, 1e-12)), 1.0)
    return prm


@numba.njit(cache=True)
def mix(thrust: float, tx: float, ty: float, tz: float, B: np.ndarray, fmin: float,
        fmax: float, f: np.ndarray, sat: np.ndarray) -> None:
    """Rotor thrusts ``f`` (4,) N for collective ``thrust`` N and body torques N m.

    ``B`` (4, 4) is the inverse allocation matrix. ``sat`` (3,) gets 1.0 on each axis
    whose torque could not be delivered in full.
    """
    span = fmax - fmin
    rp = np.empty(4)
    for i in range(4):
        rp[i] = B[i, 1] * tx + B[i, 2] * ty
    spread = rp.max() - rp.min()
    sat[:] = 0.0
    if spread > span:
        rp *= span / spread
        sat[0] = 1.0
        sat[1] = 1.0
    base = min(max(0.25 * thrust, fmin - rp.min()), fmax - rp.max())
    s = 1.0
    for i in range(4):
        f[i] = base + rp[i]
        y = B[i, 3] * tz
        if y > 0.0:
            s = min(s, (fmax - f[i]) / y)
        elif y < 0.0:
            s = min(s, (fmin - f[i]) / y)
    s = max(s, 0.0)
    if s < 1.0:
        sat[2] = 1.0
    for i in range(4):
        f[i] = min(max(f[i] + s * B[i, 3] * tz, fmin), fmax)


@numba.njit(cache=True)
def _level_command(x: np.ndarray, vz_ref: float, fs: np.ndarray, prm: np.ndarray,
                   rates: np.ndarray) -> float:
    """Body rates (3,) that level the vehicle at its heading and the collective thrust (N)
    that tracks the vertical velocity ``vz_ref``."""
    R = np.empty((3, 3))
    rotation(x[6:10], R)
    # World up seen in the body frame; rotate body z onto it about their common normal.
    ux, uy, uz = R[2, 0], R[2, 1], R[2, 2]
    s = np.sqrt(ux * ux + uy * uy)
    angle = np.arctan2(s, uz)
    if s > 1e-9:
        rates[0] = prm[_LEVEL_P] * angle * (-uy / s)
        rates[1] = prm[_LEVEL_P] * angle * (ux / s)
    else:
        rates[0] = prm[_LEVEL_P] * angle
        rates[1] = 0.0
    rates[2] = 0.0
    err = vz_ref - x[5]
    lim = prm[_VZ_ILIM]
    fs[_VZ_INT] = min(max(fs[_VZ_INT] + prm[_VZ_I] * err * prm[_DT], -lim), lim)
    az = prm[_VZ_P] * err + fs[_VZ_INT]
    # Tilted, thrust is divided by the up-component; capped so a vehicle on its side
    # does not shoot away sideways while it rights itself.
    thrust = prm[_MASS] * (prm[_G] + az) / max(uz, 0.7)
    return min(max(thrust, 0.0), 4.0 * prm[_FMAX])


@numba.njit(cache=True)
def _biquad(c: np.ndarray, z: np.ndarray, x: float) -> float:
    """One sample ``x`` through the biquad ``c`` = [b0, b1, b2, a1, a2] (direct form II,
    delay elements ``z`` (2,) updated in place)."""
    w = x - c[3] * z[0] - c[4] * z[1]
    y = c[0] * w + c[1] * z[0] + c[2] * z[1]
    z[1] = z[0]
    z[0] = w
    return y


@numba.njit(cache=True)
def _biquad_settle(c: np.ndarray, z: np.ndarray, x: float) -> None:
    """Delay elements ``z`` of the steady state at constant input ``x`` (output ``x``)."""
    z[0] = x / (1.0 + c[3] + c[4])
    z[1] = z[0]


@numba.njit(cache=True)
def _read_gyro(fs: np.ndarray, prm: np.ndarray, gyro: np.ndarray) -> None:
    """Run the gyro filters on a new sample (3,): filtered rate and filtered derivative
    into ``fs``. The first sample after the motors were off settles them on it at rest."""
    rate_c = prm[_RATE_LPF : _RATE_LPF + 5]
    d_c = prm[_D_LPF : _D_LPF + 5]
    dt = prm[_DT]
    for i in range(3):
        zr = fs[_RATE_Z + 2 * i : _RATE_Z + 2 * i + 2]
        zd = fs[_D_Z + 2 * i : _D_Z + 2 * i + 2]
        if fs[_HAS_PREV] > 0.0:
            d_raw = (gyro[i] - fs[_GPREV + i]) / dt
        else:
            _biquad_settle(rate_c, zr, gyro[i])
            _biquad_settle(d_c, zd, 0.0)
            d_raw = 0.0
        fs[_RF + i] = _biquad(rate_c, zr, gyro[i])
        fs[_DF + i] = _biquad(d_c, zd, d_raw)
        fs[_GPREV + i] = gyro[i]
    fs[_HAS_PREV] = 1.0


@numba.njit(cache=True)
def _reset(fs: np.ndarray) -> None:
    fs[_I : _I + 3] = 0.0
    fs[_SP_LAG : _SP_LAG + 3] = 0.0
    fs[_SAT : _SAT + 3] = 0.0
    fs[_VZ_INT] = 0.0


@numba.njit(cache=True)
def fc_tick(mode: int, sp: np.ndarray, fs: np.ndarray, prm: np.ndarray, x: np.ndarray,
            on_ground: bool, noise: np.ndarray, B: np.ndarray, f_target: np.ndarray) -> None:
    """One FC control period: read the gyro (true rate + ``noise`` (3,) standard normals),
    run mode logic, rate PID and mixer, write the true rotor thrust targets ``f_target`` (4,)."""
    if mode == MOTORS_OFF:
        f_target[:] = 0.0
        _reset(fs)
        fs[_HAS_PREV] = 0.0
        return
    fmin, fmax = prm[_FMIN], prm[_FMAX]
    sigma = prm[_GYRO_SIGMA]
    gyro = np.empty(3)
    for i in range(3):
        gyro[i] = x[10 + i] + sigma * noise[i]
    _read_gyro(fs, prm, gyro)
    rates = np.empty(3)
    ff = np.zeros(3)
    if mode == LEVEL:
        if on_ground and sp[SP_VZ] <= 0.0:
            # Armed on the ground and not asked to climb: idle, nothing integrates.
            _reset(fs)
            f_target[:] = fmin
            return
        thrust = _level_command(x, sp[SP_VZ], fs, prm, rates)
        # A lagged offboard setpoint starts from what the level controller flew.
        fs[_SP_LAG : _SP_LAG + 3] = rates
    else:
        for i in range(3):
            r = min(max(sp[SP_RATES + i], -prm[_RATE_MAX + i]), prm[_RATE_MAX + i])
            alpha = prm[_LAG_ALPHA + i]
            if alpha < 1.0:
                # Lag profile: track the lagged setpoint, its own derivative fed forward.
                step = alpha * (r - fs[_SP_LAG + i])
                fs[_SP_LAG + i] += step
                rates[i] = fs[_SP_LAG + i]
                ff[i] = step / prm[_DT]
            else:
                rates[i] = r
                ff[i] = sp[SP_FF + i]
        thrust = min(max(sp[SP_THRUST], 0.0), 1.0) * 4.0 * fmax
    if on_ground:
        fs[_I : _I + 3] = 0.0
    dt = prm[_DT]
    torque = np.empty(3)
    for i in range(3):
        e = rates[i] - fs[_RF + i]
        # The reference's own derivative is ff: D then acts on the error derivative.
        acc = prm[_KP + i] * e + fs[_I + i] + prm[_KD + i] * (ff[i] - fs[_DF + i]) + ff[i]
        torque[i] = prm[_J + i] * acc
        # Conditional integration: stop winding further into a saturated output.
        if not (fs[_SAT + i] > 0.0 and e * acc > 0.0):
            lim = prm[_ILIM + i]
            fs[_I + i] = min(max(fs[_I + i] + prm[_KI + i] * e * dt, -lim), lim)
    f_des = np.empty(4)
    mix(thrust, torque[0], torque[1], torque[2], B, fmin, fmax, f_des, fs[_SAT : _SAT + 3])
    k = prm[_CURVE]
    for i in range(4):
        m = f_des[i] / fmax
        f_target[i] = fmax * (k * m * m + (1.0 - k) * m)


class FcMode(IntEnum):
    """Flight mode. HOLD: level, holding altitude (idle on the ground); OFFBOARD: rate
    setpoints from the companion; LAND: level, descending at ``land_speed``, disarms on
    touchdown."""

    HOLD = 0
    OFFBOARD = 1
    LAND = 2


class FlightController:
    """Arming, modes, the setpoint stream and its loss failsafe, on the FC's own clock.

    ``sitl.vehicle.SimVehicle`` advances the clock with ``update`` and runs ``fc_tick`` on
    ``state`` / ``setpoint`` / ``params``; the methods below are what a pilot (MAVLink
    commands) can do.
    """

    def __init__(self, config: FcConfig, vehicle: VehicleParams) -> None:
        self.config = config
        self.params = fc_parameters(config, vehicle)
        self.mixer_inverse = np.linalg.inv(allocation_matrix(vehicle))
        self.state = np.zeros(N_FC_STATE)
        self.setpoint = np.zeros(N_SETPOINT)
        self._armed = False
        self._mode = FcMode.HOLD
        self._failsafe = False
        self._t = 0.0
        self._on_ground = True
        self._last_setpoint_t: float | None = None
        self._stream_start_t = 0.0

    @property
    def t(self) -> float:
        return self._t

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FcMode:
        return self._mode

    @property
    def failsafe(self) -> bool:
        """True from an offboard loss until a pilot's next accepted mode request."""
        return self._failsafe

    @property
    def kernel_mode(self) -> int:
        if not self._armed:
            return MOTORS_OFF
        return RATES if self._mode == FcMode.OFFBOARD else LEVEL

    def arm(self) -> bool:
        self._armed = True
        return True

    def disarm(self, force: bool = False) -> bool:
        """Refused in the air unless ``force`` (PX4's kill / forced disarm)."""
        if not (self._on_ground or force):
            return False
        self._armed = False
        return True

    def setpoint_stream_alive(self) -> bool:
        last = self._last_setpoint_t
        return last is not None and self._t - last < self.config.offboard_loss_timeout

    def request_offboard(self) -> bool:
        """Accepted only while a setpoint stream has lived ``offboard_entry_time``."""
        if not self.setpoint_stream_alive() or self._t - self._stream_start_t < self.config.offboard_entry_time:
            return False
        self._set_mode(FcMode.OFFBOARD)
        return True

    def request_hold(self) -> bool:
        self._set_mode(FcMode.HOLD)
        return True

    def request_land(self) -> bool:
        self._set_mode(FcMode.LAND)
        return True

    def _set_mode(self, mode: FcMode) -> None:
        self._mode = mode
        self._failsafe = False
        self._apply_vz_reference()

    def _apply_vz_reference(self) -> None:
        self.setpoint[SP_VZ] = -self.config.land_speed if self._mode == FcMode.LAND else 0.0

    def set_setpoint(self, t: float, body_rates: Sequence[float], thrust_normalized: float,
                     angular_accel_ff: Sequence[float] | None = None) -> None:
        """Rate setpoint (3,) body FLU rad/s, normalised thrust, optional reference angular
        acceleration (3,) rad/s², received at ``t``. Non-finite setpoints are dropped."""
        rates = np.asarray(body_rates, dtype=float)
        ff = np.zeros(3) if angular_accel_ff is None else np.asarray(angular_accel_ff, dtype=float)
        if rates.shape != (3,) or ff.shape != (3,) or not (
            np.all(np.isfinite(rates)) and np.all(np.isfinite(ff)) and np.isfinite(thrust_normalized)
        ):
            return
        last = self._last_setpoint_t
        if last is None or t - last >= self.config.offboard_loss_timeout:
            self._stream_start_t = t
        self._last_setpoint_t = t
        self.setpoint[SP_RATES : SP_RATES + 3] = rates
        self.setpoint[SP_THRUST] = float(np.clip(thrust_normalized, 0.0, 1.0))
        self.setpoint[SP_FF : SP_FF + 3] = ff

    def handover(self, t: float, thrust_normalized: float) -> None:
        """Simulation start in flight: armed, in offboard, as if the stream had been
        running, holding zero rates at ``thrust_normalized``."""
        self._t = t
        self._on_ground = False
        self.set_setpoint(t, np.zeros(3), thrust_normalized)
        self._stream_start_t = t - self.config.offboard_entry_time
        self._armed = True
        self._set_mode(FcMode.OFFBOARD)

    def offboard_deadline(self) -> float | None:
        """Time at which offboard will be lost if no setpoint arrives, None outside offboard."""
        if self._mode != FcMode.OFFBOARD or self._last_setpoint_t is None:
            return None
        return self._last_setpoint_t + self.config.offboard_loss_timeout

    def update(self, t: float, on_ground: bool, touched_down: bool) -> None:
        """Advance the FC clock to ``t`` and run the mode logic."""
        self._t = t
        self._on_ground = on_ground
        deadline = self.offboard_deadline()
        if deadline is not None and t >= deadline:
            # PX4 never re-enters offboard by itself: a pilot must request it again.
            if self._armed:
                self._mode = FcMode.LAND
                self._failsafe = True
            else:
                self._mode = FcMode.HOLD
            self._apply_vz_reference()
        if self._mode == FcMode.LAND and touched_down and self._armed:
            self._armed = False
