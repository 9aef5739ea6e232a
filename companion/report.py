"""Human-readable result tables in the thesis' layout (Tables 11, 14, 22)."""
from __future__ import annotations

import json
import math
from typing import Any, Iterable

_ROWS_POSITION = [
    ("Total position RMSE", "position_rmse_m", 100.0, "cm"),
    ("X-axis RMSE", "x_rmse_m", 100.0, "cm"),
    ("Y-axis RMSE", "y_rmse_m", 100.0, "cm"),
    ("Z-axis RMSE", "z_rmse_m", 100.0, "cm"),
    ("3-D position error RMSE", "position3d_rmse_m", 100.0, "cm"),
]
_ROWS_ATTITUDE = [
    ("Total attitude RMSE", "attitude_rmse_deg", 1.0, "°"),
    ("Roll angle RMSE", "roll_rmse_deg", 1.0, "°"),
    ("Pitch angle RMSE", "pitch_rmse_deg", 1.0, "°"),
    ("Yaw angle RMSE", "yaw_rmse_deg", 1.0, "°"),
    ("Geodesic attitude RMSE", "attitude_geodesic_rmse_deg", 1.0, "°"),
]


def _fmt(v: Any, scale: float, unit: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v * scale:.2f} {unit}"


def _change(v: float | None, b: float | None, scale: float) -> str:
    """Relative change against the benchmark, in %; "—" when the benchmark rounds to zero
    in the table (a truth-state benchmark of 0.003 cm would turn 1 cm into +29805066 %)."""
    if v is None or b is None or not (math.isfinite(v) and math.isfinite(b)) or abs(b * scale) < 0.005:
        return "—"
    return f"{(v - b) / b * 100:+.1f}"


def error_table(result: dict, prefix: str, title: str, benchmark: dict | None = None) -> str:
    """Rows of ``{prefix}_*`` errors; with ``benchmark``, the thesis' three columns
    (implementation, benchmark, relative change)."""
    lines = [title]
    if benchmark is None:
        lines.append(f"{'':28s}{'value':>12s}")
    else:
        lines.append(f"{'':28s}{'Implementation':>16s}{'Benchmark':>12s}{'Change (%)':>12s}")
    for label, key, scale, unit in _ROWS_POSITION + _ROWS_ATTITUDE:
        v = result.get(f"{prefix}_{key}")
        if benchmark is None:
            lines.append(f"{label:28s}{_fmt(v, scale, unit):>12s}")
        else:
            b = benchmark.get(f"{prefix}_{key}")
            change = _change(v, b, scale)
            lines.append(f"{label:28s}{_fmt(v, scale, unit):>16s}{_fmt(b, scale, unit):>12s}{change:>12s}")
    return "\n".join(lines)


def stats_table(stats: dict, title: str) -> str:
    """Trajectory statistics in the layout of thesis Table 14."""
    rows = [
        ("Average velocity (m/s)", "avg_velocity_mps"),
        ("Maximum velocity (m/s)", "max_velocity_mps"),
        ("Maximum acceleration (m/s²)", "max_acceleration_mps2"),
        ("Maximum angular rate (deg/s)", "max_rate_dps"),
        ("Duration (s)", "duration_s"),
    ]
    return "\n".join([title] + [f"{label:32s}{stats[key]:10.2f}" for label, key in rows])


def summary_lines(result: dict, keys: Iterable[str]) -> str:
    out = []
    for k in keys:
        v = result.get(k)
        if v is None:
            continue
        out.append(f"{k:32s}{v:.3f}" if isinstance(v, float) else f"{k:32s}{v}")
    return "\n".join(out)


def to_json(result: dict) -> str:
    """One JSON object; non-finite floats become null so every consumer can parse it."""
    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return json.dumps(clean(result), sort_keys=True)
