"""The flight controller's body-rate response as the MPC models it, and its identification.

A PX4 rate loop does not fly a commanded body rate at once: on the SIH airframe at PX4's
default gains the gyro follows a commanded rate with a lag of ~90 ms (roll, pitch) and
~180-200 ms (yaw). The MPC models that per axis as first-order dynamics
``ω̇ = (ω_cmd − ω) / τ``; ``identify_rates`` fits the time constants from a flight:
commanded rates (held between setpoints, as the FC holds them) against the measured rate.

Fit: per axis, the τ that minimises the RMS difference between the measured rate and the
commanded rate through the lag (simulation error, not equation error, so gyro noise does not
bias τ towards zero), over a log-spaced grid refined by golden-section search.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .thrust_model import motor_lag

AXES = ("roll", "pitch", "yaw")
TAU_RANGE = (0.002, 2.0)


@dataclass(frozen=True)
class RateFit:
    """Identified time constants (3,) s, the RMS of measured − modelled rate per axis
    (rad/s), the RMS of the measured rate per axis (how much there was to explain), the
    samples used and their spacing (s)."""

    time_constant: np.ndarray
    residual_rms: np.ndarray
    signal_rms: np.ndarray
    samples: int
    dt: float

    def toml(self, header: str = "") -> str:
        """The ``[mpc]`` table that configures the MPC's rate model with this fit."""
        tau = ", ".join(f"{v:.4g}" for v in self.time_constant)
        return f"{header}[mpc]\nrate_time_constant = [{tau}]\n"


def held(t_cmd: np.ndarray, commands: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The command in effect at each time ``t`` (the newest at or before it), (n, ...);
    times before the first command get the first."""
    i = np.searchsorted(np.asarray(t_cmd, dtype=float), np.asarray(t, dtype=float), side="right") - 1
    return np.asarray(commands)[np.clip(i, 0, len(commands) - 1)]


def _cost(u: np.ndarray, y: np.ndarray, dt: float, tau: float, skip: int) -> float:
    return float(np.sqrt(np.mean((motor_lag(u, dt, tau)[skip:] - y[skip:]) ** 2)))


def _fit_axis(u: np.ndarray, y: np.ndarray, dt: float, skip: int) -> tuple[float, float]:
    grid = np.geomspace(*TAU_RANGE, 40)
    costs = [_cost(u, y, dt, tau, skip) for tau in grid]
    k = int(np.argmin(costs))
    lo, hi = np.log(grid[max(k - 1, 0)]), np.log(grid[min(k + 1, len(grid) - 1)])
    # Golden section on log τ inside the bracket around the best grid point.
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = _cost(u, y, dt, np.exp(a), skip), _cost(u, y, dt, np.exp(b), skip)
    for _ in range(30):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = _cost(u, y, dt, np.exp(a), skip)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = _cost(u, y, dt, np.exp(b), skip)
    tau = float(np.exp(0.5 * (lo + hi)))
    return tau, _cost(u, y, dt, tau, skip)


def identify_rates(t_cmd: np.ndarray, commanded: np.ndarray, t: np.ndarray, measured: np.ndarray,
                   min_signal: float = 0.05) -> RateFit:
    """First-order time constant per axis from commanded body rates ``commanded`` (m, 3) sent
    at ``t_cmd`` (m,) and measured rates ``measured`` (n, 3) at ``t`` (n,), rad/s, one clock.

    The measured series is put on a uniform grid at its median spacing and the command held
    between setpoints. The first 0.5 s only warm the lag up. An axis whose measured rate has
    an RMS below ``min_signal`` rad/s was not excited: ValueError naming it.
    """
    t_cmd, t = np.asarray(t_cmd, dtype=float), np.asarray(t, dtype=float)
    commanded, measured = np.asarray(commanded, dtype=float), np.asarray(measured, dtype=float)
    if commanded.shape != (len(t_cmd), 3) or measured.shape != (len(t), 3):
        raise ValueError(f"commanded must be (m, 3) and measured (n, 3), got {commanded.shape}, {measured.shape}")
    keep = (t >= t_cmd[0]) & (t <= t_cmd[-1]) if len(t_cmd) else np.zeros(len(t), bool)
    t, measured = t[keep], measured[keep]
    if len(t) < 100:
        raise ValueError(f"{len(t)} measured samples inside the commanded span, at least 100 needed")
    dt = float(np.median(np.diff(t)))
    grid = np.arange(t[0], t[-1], dt)
    y = np.column_stack([np.interp(grid, t, measured[:, i]) for i in range(3)])
    # The command in effect over the interval ending at each sample (what motor_lag takes).
    u = held(t_cmd, commanded, grid - 0.5 * dt)
    skip = min(int(np.ceil(0.5 / dt)), len(grid) // 2)
    signal = np.sqrt(np.mean(y[skip:] ** 2, axis=0))
    quiet = [AXES[i] for i in range(3) if signal[i] < min_signal]
    if quiet:
        raise ValueError(f"body rate not excited on {', '.join(quiet)} (RMS below {min_signal} rad/s): "
                         "fly rate steps or an aggressive trajectory")
    fits = [_fit_axis(u[:, i], y[:, i], dt, skip) for i in range(3)]
    return RateFit(time_constant=np.array([f[0] for f in fits]), residual_rms=np.array([f[1] for f in fits]),
                   signal_rms=signal, samples=len(grid) - skip, dt=dt)
