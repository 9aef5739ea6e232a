"""The estimator over a real sensor log (``companion estimate --ulog|--csv``), beside the
log's own estimator.

Importers (:mod:`companion.ulog`, :mod:`companion.csvlog`) turn a file into a
:class:`SensorLog`: the project's frames (ENU/FLU, SI) on the log's own clock. Here it is fed
through the estimator's public API in arrival order, as the service would have received it
(a fix arrives ``fix_arrival`` — plus ``--delay`` — after its time of validity; the estimator
is told that latency and compensates it), and the real-time estimate is compared with the
log's :class:`Reference` (PX4's EKF2 for a ULog).

Divergence, without a truth to compare with: the estimate is non-finite, or
``DIVERGENCE_FIXES`` fixes in a row are inconsistent with it (NIS of fix − estimate, with the
estimate's and the fix's covariance, above the chi-square quantile at 1 − 1e-6: the estimate
left the fixes and does not come back). Each such episode counts once.
"""
from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimator import (
    AttitudeSample, Estimator, EstimatorConfig, FixQuality, GnssFix, ImuSample, InnovationGate, LocalFrame, MagSample,
    fusion,
)
from estimator import quaternion as quat

DIVERGENCE_FIXES = 3
DIVERGENCE_PROBABILITY = 1.0 - 1e-6
PLOT_PERIOD_S = 0.02
"""The estimate is also sampled on this grid for plots."""


@dataclass(frozen=True)
class Stream:
    """Samples ``v`` (N, k) at times ``t`` (N,) seconds."""

    t: np.ndarray
    v: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class Reference:
    """Another estimator's output in the log (EKF2): positions/velocities ENU at ``pos.t``,
    attitudes (body FLU → ENU) at ``att.t``. ``in_frame``: positions are in the log's
    :attr:`SensorLog.frame` (the reference has a geodetic origin); otherwise in its own
    local frame, and the comparison aligns the origins by the least-squares translation
    (the mean difference).
    ``xy_valid``: per position sample, whether the reference itself trusted its horizontal
    position (EKF2 without GNSS aiding dead-reckons near its origin)."""

    name: str
    pos: Stream
    vel: Stream
    att: Stream
    xy_valid: np.ndarray
    in_frame: bool


@dataclass(frozen=True)
class SensorLog:
    """What an importer read. ``imu``: (N, 6) gyro rad/s then specific force m/s², body
    FLU. ``mag``: (M, 3) body FLU, any unit. ``fixes``: valid at ``fix.t``, reaching the
    FC at ``fix_arrival`` (s). ``attitude``: the FC's own attitude (M, 4), if logged.
    ``frame``: origin of the fixes' ENU positions. ``declination_rad``: the magnetic
    declination the log states, if any. ``info``: what the importer chose and
    why (topics, instances, latencies), reported with the result."""

    source: str
    imu: Stream
    fixes: tuple[GnssFix, ...] = ()
    fix_arrival: np.ndarray = field(default_factory=lambda: np.zeros(0))
    mag: Stream | None = None
    attitude: Stream | None = None
    frame: LocalFrame | None = None
    reference: Reference | None = None
    declination_rad: float | None = None
    info: dict = field(default_factory=dict)


def local_frame_and_fixes(t: np.ndarray, lla_deg: np.ndarray, sigma: np.ndarray, quality: np.ndarray,
                          velocity: np.ndarray | None = None, velocity_sigma: np.ndarray | None = None,
                          satellites: np.ndarray | None = None, frame: LocalFrame | None = None,
                          ) -> tuple[LocalFrame | None, tuple[GnssFix, ...], np.ndarray]:
    """GNSS fixes from arrays: ``lla_deg`` (N, 3) degrees and metres, ``sigma`` (N, 3)
    ENU 1-σ m, ``quality`` (N,) :class:`~estimator.FixQuality` codes, ``velocity`` (N, 2)
    east/north m/s (NaN: none). The local frame is ``frame`` or the first fix with a
    position and a non-zero quality (DESIGN.md: origin = first valid fix). Returns the
    frame, the fixes and the row of each (rows without a position are left out)."""
    lla = np.column_stack([np.radians(lla_deg[:, 0]), np.radians(lla_deg[:, 1]), lla_deg[:, 2]])
    valid = np.all(np.isfinite(lla), axis=1) & (quality > 0)
    if frame is None:
        if not valid.any():
            return None, (), np.zeros(0, dtype=int)
        first = lla[np.argmax(valid)]
        frame = LocalFrame(*map(float, first))
    enu = frame.to_enu(np.where(np.isfinite(lla), lla, 0.0))
    fixes = []
    rows = np.flatnonzero(np.all(np.isfinite(lla), axis=1))
    for i in rows:
        vel = None if velocity is None or not np.all(np.isfinite(velocity[i])) else velocity[i].copy()
        vs = None if vel is None or velocity_sigma is None else float(velocity_sigma[i])
        fixes.append(GnssFix(t=float(t[i]), position=enu[i], sigma=np.asarray(sigma[i], dtype=float),
                             fix_quality=FixQuality(int(quality[i])), velocity=vel, velocity_sigma=vs,
                             lla=lla[i], satellites=0 if satellites is None else int(satellites[i])))
    return frame, tuple(fixes), rows


@dataclass
class LogRun:
    """The estimator's real-time estimate at ``t`` (NaN rows before alignment) and what
    happened to the fixes. ``fix_nis``: per fix fed after alignment, NIS of fix − estimate
    before it was fused (the divergence test); ``fix_residual``: that residual (m, ENU)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    q: np.ndarray
    sigma_p: np.ndarray
    fix_outcomes: Counter
    fix_t: np.ndarray
    fix_residual: np.ndarray
    fix_nis: np.ndarray
    divergences: int
    divergence_t: list[float]
    aligned_t: float | None
    health: dict
    config: EstimatorConfig


def _events(log: SensorLog, delay_s: float, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(kind, index) of every input in arrival order; at equal times IMU first (a sample
    and a fix that arrive together: the sample is already in the history)."""
    parts = [(log.imu.t, 0)]
    if log.mag is not None:
        parts.append((log.mag.t, 1))
    if log.attitude is not None:
        parts.append((log.attitude.t, 2))
    parts.append((np.asarray(log.fix_arrival, dtype=float) + delay_s, 3))
    parts.append((queries, 4))
    arrival = np.concatenate([p[0] for p in parts])
    kind = np.concatenate([np.full(len(p[0]), p[1]) for p in parts])
    index = np.concatenate([np.arange(len(p[0])) for p in parts])
    order = np.lexsort((kind, arrival))
    return kind[order], index[order]


def query_times(log: SensorLog) -> np.ndarray:
    """Where the estimate is sampled: the reference's samples and a plot grid."""
    t0, t1 = float(log.imu.t[0]), float(log.imu.t[-1])
    parts = [np.arange(t0, t1, PLOT_PERIOD_S)]
    if log.reference is not None:
        parts += [log.reference.pos.t, log.reference.att.t]
    t = np.unique(np.concatenate(parts))
    return t[(t >= t0) & (t <= t1)]


def run_log(log: SensorLog, config: EstimatorConfig, delay_s: float = 0.0) -> LogRun:
    """Feed ``log`` to ``Estimator(config)`` as it would have arrived with ``delay_s`` more
    GNSS latency; ``config.gnss_latency_s`` must cover the fixes' latency (see
    :func:`estimator_config_for`)."""
    est = Estimator(config)
    queries = query_times(log)
    n = len(queries)
    p, v, sigma_p = (np.full((n, 3), np.nan) for _ in range(3))
    q = np.full((n, 4), np.nan)
    outcomes: Counter = Counter()
    fix_t, residuals, nis_list = [], [], []
    threshold = InnovationGate(DIVERGENCE_PROBABILITY, 1, 1.0).threshold(3)
    noise = config.noise_params
    streak, diverged, divergences, divergence_t = 0, False, 0, []
    aligned_t = None
    imu, fixes = log.imu, log.fixes
    for kind, i in zip(*_events(log, delay_s, queries)):
        if kind == 0:
            est.add_imu(ImuSample(float(imu.t[i]), imu.v[i, :3], imu.v[i, 3:]))
            if aligned_t is None and est.aligned:
                aligned_t = float(imu.t[i])
        elif kind == 1:
            est.add_mag(MagSample(float(log.mag.t[i]), log.mag.v[i]))
        elif kind == 2:
            est.add_attitude(AttitudeSample(float(log.attitude.t[i]), log.attitude.v[i]))
        elif kind == 3:
            fix = fixes[i]
            s = est.state_at(fix.t) if aligned_t is not None else None
            r = fusion.gnss.sigma(fix, noise)
            if s is not None and r is not None:
                d = np.asarray(fix.position) - s.p
                S = s.covariance[:3, :3] + np.diag(r * r)
                nis = float(d @ np.linalg.solve(S, d)) if np.all(np.isfinite(d)) else math.inf
                fix_t.append(fix.t), residuals.append(d), nis_list.append(nis)
                streak = streak + 1 if nis > threshold else 0
                if streak >= DIVERGENCE_FIXES and not diverged:
                    diverged, divergences = True, divergences + 1
                    divergence_t.append(fix.t)
                elif streak == 0 and diverged:
                    diverged = False
            outcomes[est.add_gnss(fix)] += 1
        else:
            s = est.state_at(float(queries[i]))
            if s is None:
                continue
            finite = np.all(np.isfinite(s.p)) and np.all(np.isfinite(s.q))
            if not finite and not diverged:
                diverged, divergences = True, divergences + 1
                divergence_t.append(float(queries[i]))
            p[i], v[i], q[i] = s.p, s.v, s.q
            sigma_p[i] = np.sqrt(np.clip(np.diag(s.covariance)[:3], 0.0, None))
    return LogRun(t=queries, p=p, v=v, q=q, sigma_p=sigma_p, fix_outcomes=outcomes, fix_t=np.array(fix_t),
                  fix_residual=np.array(residuals).reshape(-1, 3), fix_nis=np.array(nis_list),
                  divergences=divergences, divergence_t=divergence_t, aligned_t=aligned_t, health=est.health(),
                  config=config)


def estimator_config_for(log: SensorLog, base: EstimatorConfig, delay_s: float = 0.0,
                         declination_rad: float | None = None) -> EstimatorConfig:
    """``base`` with what the log determines: the IMU rate (median sample interval), the
    fixes' latency (receiver + ``delay_s``) and the FC attitude's and magnetometer's
    (none: both are stamped at validity), and ``declination_rad`` where known."""
    dt = np.diff(log.imu.t)
    rate = 1.0 / float(np.median(dt[dt > 0])) if len(dt) else base.imu_rate_hz
    lat = np.asarray(log.fix_arrival, dtype=float) - np.array([f.t for f in log.fixes]) if log.fixes else np.zeros(1)
    changes = {"imu_rate_hz": rate, "gnss_latency_s": float(max(lat.max(), 0.0)) + delay_s}
    if declination_rad is not None:
        changes["mag_declination_rad"] = declination_rad
    if log.mag is None:
        changes["use_mag"] = False
    return dataclasses.replace(base, **changes)


def _interp(t_from: np.ndarray, values: np.ndarray, t_to: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t_to, t_from, values[:, k]) for k in range(values.shape[1])])


def _rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x))) if len(x) else None


def compare(t: np.ndarray, p: np.ndarray, v: np.ndarray, q: np.ndarray, ref: Reference) -> tuple[dict, dict]:
    """Flat ``ekf2_*`` keys: the difference between an estimate (``p``, ``v``, ``q`` at
    ``t``; NaN rows: none) and ``ref``, RMS over the reference's samples inside the
    estimate's span (positions and velocities interpolated, attitude the nearest sample);
    and the aligned series for plots."""
    out: dict = {}
    have = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
    t, p, v, q = t[have], p[have], v[have], q[have]
    if not len(t):
        return out, {}
    inside = lambda tr: tr[(tr >= t[0]) & (tr <= t[-1])]
    tp = inside(ref.pos.t)
    est_p, est_v = _interp(t, p, tp), _interp(t, v, tp)
    ref_p = _interp(ref.pos.t, ref.pos.v, tp)
    ref_v = _interp(ref.vel.t, ref.vel.v, tp)
    series: dict = {"t_pos": tp, "ref_p": ref_p, "est_p": est_p}
    if len(tp):
        # Without a geodetic origin the reference's is unknown: the least-squares translation.
        offset = np.zeros(3) if ref.in_frame else np.mean(est_p - ref_p, axis=0)
        ref_p = ref_p + offset
        series["ref_p"] = ref_p
        d = est_p - ref_p
        dv = est_v - ref_v
        valid = np.interp(tp, ref.pos.t, ref.xy_valid.astype(float)) > 0.5
        out.update({
            "ekf2_horizontal_rms_diff_m": _rms(np.sum(d[:, :2] ** 2, axis=1)),
            "ekf2_vertical_rms_diff_m": _rms(d[:, 2] ** 2),
            "ekf2_horizontal_max_diff_m": float(np.max(np.linalg.norm(d[:, :2], axis=1))),
            "ekf2_velocity_rms_diff_mps": _rms(np.sum(dv ** 2, axis=1)),
            "ekf2_horizontal_velocity_rms_diff_mps": _rms(np.sum(dv[:, :2] ** 2, axis=1)),
            "ekf2_position_samples": len(tp),
            "ekf2_xy_valid_fraction": float(valid.mean()),
            "ekf2_origin": "reference point" if ref.in_frame else "least-squares offset",
            "ekf2_origin_offset_m": offset.tolist(),
        })
    ta = inside(ref.att.t)
    near = np.clip(np.searchsorted(t, ta), 0, len(t) - 1)
    prev = np.maximum(near - 1, 0)  # the nearer of the two neighbours
    near = np.where(np.abs(t[prev] - ta) < np.abs(t[near] - ta), prev, near)
    est_q = q[near]
    qr = ref.att.v[np.searchsorted(ref.att.t, ta)] if len(ta) else np.zeros((0, 4))
    series.update({"t_att": ta, "ref_q": qr, "est_q": est_q})
    if len(ta):
        angle = quat.angle_between(est_q, qr)
        e_est, e_ref = quat.to_euler(est_q), quat.to_euler(qr)
        de = np.degrees(quat.wrap_angle(e_est - e_ref))
        out.update({
            "ekf2_attitude_rms_diff_deg": float(np.degrees(np.sqrt(np.mean(angle ** 2)))),
            "ekf2_roll_rms_diff_deg": float(np.sqrt(np.mean(de[:, 0] ** 2))),
            "ekf2_pitch_rms_diff_deg": float(np.sqrt(np.mean(de[:, 1] ** 2))),
            "ekf2_yaw_rms_diff_deg": float(np.sqrt(np.mean(de[:, 2] ** 2))),
            "ekf2_yaw_mean_diff_deg": float(np.degrees(np.angle(np.mean(np.exp(1j * np.radians(de[:, 2])))))),
            "ekf2_attitude_samples": len(ta),
        })
    return out, series


def summarize(log: SensorLog, run: LogRun, delay_s: float) -> dict:
    """The flat result of a run (fix counts, divergences, alignment) without the reference."""
    o = run.fix_outcomes
    h = run.health
    t0 = float(log.imu.t[0])
    out = {
        "source": log.source,
        "duration_s": float(log.imu.t[-1] - t0),
        "imu_samples": len(log.imu),
        "imu_rate_hz": run.config.imu_rate_hz,
        "mag_samples": 0 if log.mag is None else len(log.mag),
        "attitude_samples": 0 if log.attitude is None else len(log.attitude),
        "fixes": len(log.fixes),
        "fixes_fused": o["accepted"] + o["recovered"],
        "fixes_rejected": o["rejected"],
        "fixes_recovered": o["recovered"],
        "fixes_before_alignment": o["aligning"],
        "fixes_dropped": o["dropped"],
        "fixes_invalid": o["invalid"],
        "divergences": run.divergences,
        "divergence_t_s": run.divergence_t,
        "aligned": run.aligned_t is not None,
        "aligned_after_s": None if run.aligned_t is None else run.aligned_t - t0,
        "delay_s": delay_s,
        "gnss_latency_s": run.config.gnss_latency_s,
        "mag_declination_deg": math.degrees(run.config.mag_declination_rad),
        "fix_nis_median": float(np.median(run.fix_nis)) if len(run.fix_nis) else None,
        "fix_residual_rms_m": _rms(np.sum(run.fix_residual ** 2, axis=1)) if len(run.fix_residual) else None,
        **log.info,
    }
    if run.aligned_t is None:
        out["not_aligned_reason"] = (
            "no GNSS fix in the log" if not log.fixes else
            "no magnetometer sample (use_mag)" if run.config.use_mag and log.mag is None else
            "the estimator's alignment conditions were never met (see its health)")
    have = np.flatnonzero(np.all(np.isfinite(run.p), axis=1))
    if len(have):
        out["final_position_m"] = run.p[have[-1]].tolist()
        out["final_rpy_deg"] = np.degrees(quat.to_euler(run.q[have[-1]])).tolist()
    for kind in ("gnss", "gnss_velocity", "mag", "attitude"):
        if kind in h:
            out[f"{kind}_nis_mean_per_dof"] = h[kind]["nis_mean_per_dof"]
            out[f"{kind}_rejected"] = h[kind]["rejected"]
    return out


def estimate_log(log: SensorLog, base: EstimatorConfig, delay_s: float = 0.0,
                 declination_rad: float | None = None, plot_dir: Path | None = None) -> dict:
    """Run, summarise, compare with the reference when there is one, plot when asked."""
    config = estimator_config_for(log, base, delay_s, declination_rad)
    run = run_log(log, config, delay_s)
    result = summarize(log, run, delay_s)
    series: dict = {}
    if log.reference is not None:
        diff, series = compare(run.t, run.p, run.v, run.q, log.reference)
        result.update(diff)
    if plot_dir is not None:
        result["plots"] = [str(p) for p in write_log_plots(log, run, series, plot_dir)]
    return result


_TABLE_ROWS = [
    ("horizontal position RMS diff", "ekf2_horizontal_rms_diff_m", "m"),
    ("vertical position RMS diff", "ekf2_vertical_rms_diff_m", "m"),
    ("velocity RMS diff (3-D)", "ekf2_velocity_rms_diff_mps", "m/s"),
    ("attitude RMS diff (geodesic)", "ekf2_attitude_rms_diff_deg", "°"),
    ("roll / pitch / yaw RMS diff", ("ekf2_roll_rms_diff_deg", "ekf2_pitch_rms_diff_deg", "ekf2_yaw_rms_diff_deg"), "°"),
]


def format_log_result(r: dict) -> str:
    """The human table: the estimate beside the log's own estimator, then the counts."""
    lines = [f"{r['source']}: {r['duration_s']:.2f} s, {r['imu_samples']} IMU samples at {r['imu_rate_hz']:.0f} Hz, "
             f"{r['fixes']} fixes, {r['mag_samples']} mag, {r['attitude_samples']} FC attitude"]
    if "ekf2_position_samples" in r or "ekf2_attitude_samples" in r:
        lines.append(f"estimate vs the log's EKF2 (origin {r.get('ekf2_origin', '-')}, "
                     f"EKF2 horizontal position valid {100 * r.get('ekf2_xy_valid_fraction', 0):.0f} % of the time)")
        for label, key, unit in _TABLE_ROWS:
            keys = key if isinstance(key, tuple) else (key,)
            vals = [r.get(k) for k in keys]
            text = " / ".join("-" if v is None else f"{v:.3f}" for v in vals)
            lines.append(f"  {label:32s}{text} {unit}")
        if r.get("ekf2_yaw_mean_diff_deg") is not None:
            lines.append(f"  {'yaw mean diff':32s}{r['ekf2_yaw_mean_diff_deg']:+.2f} ° "
                         "(a constant offset is usually a different magnetic declination)")
    aligned = (f"never: {r['not_aligned_reason']}" if r["aligned_after_s"] is None
               else f"{r['aligned_after_s']:.2f} s after the log start")
    lines += [
        f"  {'aligned':32s}{aligned}",
        f"  {'fixes fused / rejected':32s}{r['fixes_fused']} / {r['fixes_rejected']} "
        f"({r['fixes_recovered']} by recovery, {r['fixes_before_alignment']} before alignment, "
        f"{r['fixes_dropped']} dropped)",
        f"  {'divergences':32s}{r['divergences']}",
        f"  {'GNSS latency (compensated)':32s}{r['gnss_latency_s']:.3f} s (added {r['delay_s']:.3f} s)",
        f"  {'magnetic declination':32s}{r['mag_declination_deg']:.2f}° ({r.get('declination_source', 'config')})",
    ]
    for k in ("gnss_nis_mean_per_dof", "mag_nis_mean_per_dof", "attitude_nis_mean_per_dof"):
        if r.get(k) is not None and math.isfinite(r[k]):
            lines.append(f"  {k:32s}{r[k]:.3f}")
    for p in r.get("plots", []):
        lines.append(f"  written {p}")
    return "\n".join(lines)


def write_log_plots(log: SensorLog, run: LogRun, series: dict, out_dir: Path) -> list[Path]:
    """Position, attitude and fix-residual figures (PNG) in ``out_dir``."""
    from .plots import _pyplot

    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    t0 = float(log.imu.t[0])

    def save(fig, name):
        path = out_dir / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    ref_name = log.reference.name if log.reference is not None else "reference"
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ft = np.array([f.t for f in log.fixes]) - t0
    fp = np.array([f.position for f in log.fixes]).reshape(-1, 3)
    for i, label in enumerate(("east (m)", "north (m)", "up (m)")):
        axes[i].plot(run.t - t0, run.p[:, i], "b-", lw=1, label="estimate")
        if "t_pos" in series and len(series["t_pos"]):
            axes[i].plot(series["t_pos"] - t0, series["ref_p"][:, i], "k--", lw=1, label=ref_name)
        if len(ft):
            axes[i].plot(ft, fp[:, i], "g.", ms=4, label="GNSS")
        axes[i].set_ylabel(label)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("log time (s)")
    save(fig, "log_position.png")

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    e_est = np.degrees(quat.to_euler(run.q))
    for i, label in enumerate(("roll (°)", "pitch (°)", "yaw (°)")):
        axes[i].plot(run.t - t0, e_est[:, i], "b-", lw=1, label="estimate")
        if "t_att" in series and len(series["t_att"]):
            axes[i].plot(series["t_att"] - t0, np.degrees(quat.to_euler(series["ref_q"]))[:, i], "k--", lw=1,
                         label=ref_name)
        axes[i].set_ylabel(label)
    axes[0].legend(loc="upper right")
    axes[-1].set_xlabel("log time (s)")
    save(fig, "log_attitude.png")

    if len(run.fix_t):
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        axes[0].plot(run.fix_t - t0, run.fix_residual, ".-")
        axes[0].legend(["east", "north", "up"], loc="upper right")
        axes[0].set_ylabel("fix − estimate (m)")
        axes[1].semilogy(run.fix_t - t0, run.fix_nis, "k.")
        axes[1].axhline(InnovationGate(DIVERGENCE_PROBABILITY, 1, 1.0).threshold(3), color="r", lw=0.8)
        axes[1].set_ylabel("NIS (3 dof)")
        axes[1].set_xlabel("log time (s)")
        save(fig, "log_fix_residuals.png")
    return written
