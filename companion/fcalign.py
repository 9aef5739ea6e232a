"""``companion inspect --ulog FLIGHT.ulg RECORDING.mcap``: the FC's ULog beside a companion
recording, on the recording's clock.

One time base: the recording holds every raw MAVLink byte with its arrival time, and the
FC's HIGHRES_IMU ``time_usec`` / ATTITUDE ``time_boot_ms`` are PX4's boot clock — the clock
of the ULog's timestamps. The recorded configuration's FC decoder is run over the recorded
bytes again; its clock map (``links.FcClock``: lower envelope of arrival − FC time) gives,
chunk by chunk, the offset process time − FC time (taken over the window on both sides, as
only an after-the-fact analysis can). ULog times are mapped with that offset interpolated
over FC time (it moves only by the clocks' drift); an FC reboot or clock jump (the map's
reset) starts a new stretch, and the ULog, one boot, is mapped through the stretch that
covers its FC times most.

Then PX4's EKF2 (``vehicle_local_position``, ``vehicle_attitude``) is compared with the
companion's recorded estimates (the ``ekf2_*`` keys of :func:`companion.sensorlog.compare`),
the companion's rate setpoints with the ones PX4 logged having received them, and PX4's
rate tracking of them (``vehicle_angular_velocity``).
"""
from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from estimator import AttitudeSample, ImuSample

from .recording import EstimateRecord, RawRecord, SetpointRecord, read_recording, recording_metadata
from .sensorlog import Reference, Stream, compare


@dataclass(frozen=True)
class ClockMap:
    """Process time = FC time + ``offset`` at FC time ``fc_t`` (both (N,), s), for one
    stretch of the FC's clock (between the map's resets: an FC reboot or a clock jump),
    with the FC's gyro as received in it (HIGHRES_IMU, FLU rad/s) on the FC's clock."""

    fc_t: np.ndarray
    offset: np.ndarray
    fc_gyro: Stream

    def to_process(self, t_fc: np.ndarray) -> np.ndarray:
        return np.asarray(t_fc, dtype=float) + np.interp(t_fc, self.fc_t, self.offset)


@dataclass(frozen=True)
class CompanionSide:
    """What the recording holds, on the process clock: estimates (p, v, q; none is
    allowed) and the body rates the companion sent (FLU rad/s), with the FC clock map of
    each stretch of the FC's clock."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    setpoints: Stream
    clocks: tuple[ClockMap, ...]


def read_companion_side(path: str | Path) -> CompanionSide:
    """The recording's estimates, setpoints and FC clock map (the recorded FC link decoded
    again with the recorded configuration, as ``companion replay`` does)."""
    from .service import make_decoders, settings_from_table

    meta = recording_metadata(path)
    if "config" not in meta:
        raise ValueError(f"{path}: no service configuration in this recording")
    decoder = make_decoders(settings_from_table(meta["config"], f"{path} (recorded configuration)"))["fc"]
    fc_t, offsets, stretch, est, sp, gyro = [], [], [], [], [], []
    for r in read_recording(path):
        if isinstance(r, RawRecord) and r.link == "fc":
            decoded = decoder.decode(r.t, r.data)
            if any(isinstance(m, (ImuSample, AttitudeSample)) for m in decoded):
                offset = decoder.clock.offset
                offsets.append(offset)
                fc_t.append(r.t - offset)
                stretch.append(decoder.clock.resets)
                # Back to the FC's clock: the decoder added the offset, subtracted the latency.
                gyro += [(decoder.clock.resets, m.t + decoder.config.imu_latency_s - offset, m.gyro)
                         for m in decoded if isinstance(m, ImuSample)]
        elif isinstance(r, EstimateRecord):
            est.append((r.t, r.p, r.v, r.q))
        elif isinstance(r, SetpointRecord):
            sp.append((r.t, r.body_rates))
    if not offsets:
        raise ValueError(f"{path}: no time-stamped FC message (HIGHRES_IMU, ATTITUDE...) in the recorded FC link")
    fc_t, offsets, stretch = np.array(fc_t), np.array(offsets), np.array(stretch)
    clocks = []
    for k in np.unique(stretch):
        rows = stretch == k
        g = [(tg, w) for kg, tg, w in gyro if kg == k]
        envelope = _two_sided_envelope(fc_t[rows], offsets[rows], decoder.config.clock.window_s)
        clocks.append(ClockMap(fc_t[rows], envelope,
                               Stream(np.array([x[0] for x in g]), np.array([x[1] for x in g]).reshape(-1, 3))))
    t, p, v, q = (np.array(x, dtype=float).reshape(len(est), -1) for x in zip(*est)) if est else (
        np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))
    t = t.reshape(-1)
    setpoints = Stream(np.array([s[0] for s in sp], dtype=float), np.array([s[1] for s in sp], dtype=float).reshape(-1, 3))
    return CompanionSide(t, p, v, q, setpoints, tuple(clocks))


def _two_sided_envelope(fc_t: np.ndarray, causal: np.ndarray, window_s: float) -> np.ndarray:
    """The live map's offset at each sample is the minimum over the window before it; after
    the fact the window after it is known too (the first samples of a flight are otherwise
    mapped with the delay of the few messages seen so far): the minimum of the causal
    offsets over the next ``window_s``, by a monotonic deque from the end."""
    out = causal.copy()
    window: deque[int] = deque()
    for k in range(len(causal) - 1, -1, -1):
        while window and causal[window[-1]] >= causal[k]:
            window.pop()
        window.append(k)
        while fc_t[window[0]] > fc_t[k] + window_s:
            window.popleft()
        out[k] = causal[window[0]]
    return out


def _mapped(s: Stream | None, clock: ClockMap) -> Stream | None:
    return None if s is None else Stream(clock.to_process(s.t), s.v)


def _rms_diff(a: Stream, b: Stream, key: str) -> dict:
    """RMS of ``a − b`` (b interpolated at a's times inside b's span), per vector norm."""
    inside = (a.t >= b.t[0]) & (a.t <= b.t[-1]) if len(b) else np.zeros(len(a), bool)
    if not inside.any():
        return {key: None}
    bi = np.column_stack([np.interp(a.t[inside], b.t, b.v[:, k]) for k in range(b.v.shape[1])])
    d = a.v[inside] - bi
    return {key: float(np.sqrt(np.mean(np.sum(d * d, axis=1)))), f"{key}_samples": int(inside.sum())}


LAG_SEARCH_S = 0.05


def one_clock_check(received: Stream, logged: Stream) -> dict:
    """Whether the FC's messages and its ULog share one clock: the gyro the recording
    received against the ULog's at the same FC time shifted by a lag (±``LAG_SEARCH_S``,
    1 ms steps); the lag of the best match should be 0 (``ulog_gyro_lag_ms``)."""
    if len(received) < 10 or len(logged) < 10:
        return {"ulog_gyro_lag_ms": None}
    inside = (received.t > logged.t[0] + LAG_SEARCH_S) & (received.t < logged.t[-1] - LAG_SEARCH_S)
    t, g = received.t[inside], received.v[inside]
    if len(t) < 10:
        return {"ulog_gyro_lag_ms": None}
    lags = np.arange(-LAG_SEARCH_S, LAG_SEARCH_S + 1e-9, 0.001)
    rms = [float(np.sqrt(np.mean(np.sum((g - np.column_stack(
        [np.interp(t + lag, logged.t, logged.v[:, k]) for k in range(3)])) ** 2, axis=1)))) for lag in lags]
    best = int(np.argmin(rms))
    return {"ulog_gyro_lag_ms": round(1e3 * float(lags[best]), 3), "ulog_gyro_rms_diff_radps": rms[best],
            "ulog_gyro_rms_diff_at_5ms_radps": max(rms[best - 5] if best >= 5 else 0.0,
                                                   rms[best + 5] if best + 5 < len(rms) else 0.0),
            "ulog_gyro_rms_radps": float(np.sqrt(np.mean(np.sum(g * g, axis=1)))), "ulog_gyro_samples": int(len(t))}


def align(companion: CompanionSide, fc) -> tuple[dict, dict]:
    """``fc`` (a :class:`companion.ulog.FcLog`) on the recording's clock, compared with
    the companion; the flat summary and the series for plots."""
    # The ULog is one FC boot: the stretch of the recording's FC clock that covers it most.
    span = (fc.ekf2.pos.t[0], fc.ekf2.pos.t[-1])
    covered = [min(span[1], c.fc_t[-1]) - max(span[0], c.fc_t[0]) for c in companion.clocks]
    stretch = int(np.argmax(covered))
    clock = companion.clocks[stretch]
    ekf2: Reference = fc.ekf2
    ekf2 = dataclasses.replace(ekf2, pos=_mapped(ekf2.pos, clock), vel=_mapped(ekf2.vel, clock),
                               att=_mapped(ekf2.att, clock))
    # Overlap on the recording's clock: of what the recording covers (its FC link) and the log.
    start = max(clock.to_process(clock.fc_t[:1])[0], ekf2.pos.t[0])
    end = min(clock.to_process(clock.fc_t[-1:])[0], ekf2.pos.t[-1])
    out = {
        "ulog_clock_offset_s": float(np.median(clock.offset)),
        "ulog_clock_offset_spread_s": float(np.ptp(clock.offset)),
        "ulog_clock_samples": len(clock.offset),
        "ulog_clock_stretches": len(companion.clocks),
        "ulog_clock_stretch": stretch,
        "ulog_fc_time_covered_s": [float(clock.fc_t[0]), float(clock.fc_t[-1])],
        "ulog_overlap_s": max(0.0, float(end - start)),
        "recording_estimates": len(companion.t),
    }
    if out["ulog_overlap_s"] <= 0.0:
        raise ValueError("the ULog and the recording do not overlap in time (another flight, or another FC boot?)")
    out.update(one_clock_check(clock.fc_gyro, fc.gyro) if fc.gyro is not None else {"ulog_gyro_lag_ms": None})
    diff, series = compare(companion.t, companion.p, companion.v, companion.q, ekf2)
    out.update(diff)
    rates_sp = _mapped(fc.rates_setpoint, clock)
    if rates_sp is not None and len(companion.setpoints):
        # What PX4 logged as its rate setpoint against what the companion sent just before.
        out.update(_rms_diff(rates_sp, companion.setpoints, "setpoint_rates_rms_diff_radps"))
    if fc.rates_setpoint is not None and fc.angular_velocity is not None:
        out.update(_rms_diff(fc.angular_velocity, fc.rates_setpoint, "px4_rate_tracking_rms_radps"))
    series.update({"rates_sp_px4": rates_sp, "rates_sp_companion": companion.setpoints,
                   "omega_px4": _mapped(fc.angular_velocity, clock)})
    return out, series


def inspect_with_ulog(recording: str | Path, ulog: str | Path, plot_dir: Path | None = None) -> dict:
    from .ulog import read_fc_log

    summary, series = align(read_companion_side(recording), read_fc_log(ulog))
    summary = {"format": "mcap+ulog", "recording": str(recording), "ulog": str(ulog), **summary}
    if plot_dir is not None:
        summary["plots"] = [str(p) for p in write_align_plots(series, plot_dir)]
    return summary


def format_alignment(s: dict) -> str:
    fmt = lambda v, unit: "-" if v is None else f"{v:.3f} {unit}"
    lines = [
        f"{s['ulog']} beside {s['recording']}",
        f"  {'FC clock → recording clock':38s}offset {s['ulog_clock_offset_s']:.6f} s "
        f"(spread {1e3 * s['ulog_clock_offset_spread_s']:.2f} ms over {s['ulog_clock_samples']} FC chunks, "
        f"stretch {s['ulog_clock_stretch'] + 1} of {s['ulog_clock_stretches']} of the FC clock)",
        f"  {'overlap':38s}{s['ulog_overlap_s']:.2f} s, {s['recording_estimates']} companion estimates",
    ]
    lag = s.get("ulog_gyro_lag_ms")
    lines.append(f"  {'one clock (gyro received vs logged)':38s}" + ("-" if lag is None else
                 f"best match at {lag:+.0f} ms lag, {s['ulog_gyro_rms_diff_radps']:.4f} rad/s RMS over "
                 f"{s['ulog_gyro_samples']} samples"))
    rows = [("EKF2 vs companion: horizontal", "ekf2_horizontal_rms_diff_m", "m"),
            ("EKF2 vs companion: vertical", "ekf2_vertical_rms_diff_m", "m"),
            ("EKF2 vs companion: velocity", "ekf2_velocity_rms_diff_mps", "m/s"),
            ("EKF2 vs companion: attitude", "ekf2_attitude_rms_diff_deg", "°"),
            ("rate setpoint PX4 vs sent", "setpoint_rates_rms_diff_radps", "rad/s"),
            ("PX4 rate tracking", "px4_rate_tracking_rms_radps", "rad/s")]
    lines += [f"  {label:38s}{fmt(s.get(key), unit)} RMS" for label, key, unit in rows]
    lines += [f"  written {p}" for p in s.get("plots", [])]
    return "\n".join(lines)


def write_align_plots(series: dict, out_dir: Path) -> list[Path]:
    from estimator import quaternion as quat

    from .plots import _pyplot

    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    if len(series.get("t_pos", ())):
        fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
        for i, label in enumerate(("east (m)", "north (m)", "up (m)")):
            axes[i].plot(series["t_pos"], series["est_p"][:, i], "b-", lw=1, label="companion")
            axes[i].plot(series["t_pos"], series["ref_p"][:, i], "k--", lw=1, label="EKF2")
            axes[i].set_ylabel(label)
        if len(series.get("t_att", ())):
            axes[3].plot(series["t_att"], np.degrees(quat.angle_between(series["est_q"], series["ref_q"])), "r-", lw=1)
        axes[3].set_ylabel("attitude diff (°)")
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel("recording time (s)")
        fig.tight_layout()
        written.append(out_dir / "ulog_estimates.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    if series.get("rates_sp_px4") is not None:
        fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for i, label in enumerate(("roll rate (rad/s)", "pitch rate (rad/s)", "yaw rate (rad/s)")):
            sp = series["rates_sp_companion"]
            axes[i].plot(sp.t, sp.v[:, i], "b-", lw=1, label="companion sent")
            axes[i].plot(series["rates_sp_px4"].t, series["rates_sp_px4"].v[:, i], "k--", lw=1, label="PX4 setpoint")
            if series.get("omega_px4") is not None:
                axes[i].plot(series["omega_px4"].t, series["omega_px4"].v[:, i], "g-", lw=0.6, label="PX4 measured")
            axes[i].set_ylabel(label)
        axes[0].legend(loc="upper right")
        axes[-1].set_xlabel("recording time (s)")
        fig.tight_layout()
        written.append(out_dir / "ulog_setpoints.png")
        fig.savefig(written[-1], dpi=110)
        plt.close(fig)
    return written
