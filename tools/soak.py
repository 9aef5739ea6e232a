#!/usr/bin/env python3
"""Soak runs (issue 6, resource bounds): memory and control-loop deadlines over a long flight.

    .venv/bin/python tools/soak.py lockstep --minutes 30     # simulated time, one process
    .venv/bin/python tools/soak.py loopback --minutes 5      # real time: vehicle + service
    .venv/bin/python tools/soak.py lockstep --minutes 2 --trajectory hover --json

Both fly a trajectory of the given length — ``shuttle`` (default: the ``line`` trajectory
there and back again, repeated) or ``hover`` — and print one row per minute: resident set
size, the Python heap traced by ``tracemalloc``, the control loop's timing, queue and
history depths and counters; then the least-squares trend of memory and timing over the
minutes after the first (warm-up: solver caches, reference tables, the estimator's history
filling), and the allocation sites that grew most between the first and the last snapshot.

``lockstep``: ``companion.lockstep.fly`` with the configured MPC and estimator on the EKF's
state (what ``companion fly --state ekf`` runs), raw measurements not kept. Time is
simulated, so the "period" columns are the wall time each 10 ms tick took (simulation,
estimator and controller together) and ``cmd`` the Pilot's share of it. The runner's own
flight log is preallocated for the whole run with ``np.zeros``, whose pages the kernel
commits only as the run fills them: that is RSS growth by design (``log`` column, ~0.8 MB
per simulated minute). The tracemalloc snapshots are taken at the end of minute 1 and of
the run; the first one is held in memory from then on (its RSS step is measured).
``RSS-net`` is RSS without these two.

``loopback``: the virtual vehicle as its own process (``companion.loopback.Loopback``) and
the service in this process, built exactly as ``companion run`` builds it, on its real links
(MAVLink/UDP, NMEA and magnetometer on ptys, Zenoh, the recording). ``period`` is the time
between control ticks, ``late`` the ticks more than 1.5 periods after the previous one,
``lat`` the service's IMU arrival → setpoint sent. Both run at the priority
``companion.loopback`` gives them (the systemd unit's Nice=-10, when permitted). No
tracemalloc by default: tracing every allocation made the take-off tick (which builds the
flight's reference table) take 330 ms, and the service failed safe on a stale IMU; traced
from the trajectory's start on, solves went over their 8 ms budget and the controller
fell back until the failsafe. With ``--tracemalloc`` tracing starts when the phase becomes
``flying``: ``traced`` is the Python heap allocated in flight and still alive, the top
growth what of it is still alive once the service has stopped. The lockstep soak runs the
same estimator, MPC and Pilot under tracemalloc.

The machine's load average is printed with the results: the timing columns mean little
without it.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion import experiments  # noqa: E402
from companion.loopback import SERVICE_NICE, Loopback, LoopbackRun  # noqa: E402
from companion.report import to_json  # noqa: E402
from companion.flight import Phase  # noqa: E402
from companion.service import LatencyStats, Service, load_service_settings  # noqa: E402
from offboard import ChainedTrajectory, HoverTrajectory, Trajectory, export_csv  # noqa: E402
from companion.lockstep import fly  # noqa: E402
from sitl.metrics import pose_errors  # noqa: E402

MINUTE_S = 60.0
TOP_GROWTH = 8
_SNAPSHOT_FILTERS = (tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen *>"),
                     tracemalloc.Filter(False, "<unknown>"))


def soak_trajectory(kind: str, seconds: float) -> Trajectory:
    """``hover`` at (0, 0, 1) for ``seconds``, or ``shuttle``: the configured ``line``
    there and back again until at least ``seconds`` (each leg starts and ends at rest)."""
    if kind == "hover":
        return HoverTrajectory((0.0, 0.0, 1.0), seconds)
    there = experiments.make_trajectory("line")
    back = experiments.make_trajectory("line", start=tuple(there.sample(there.duration).p[0]),
                                       end=tuple(there.sample(0.0).p[0]))
    laps = max(1, int(np.ceil(seconds / (there.duration + back.duration))))
    return ChainedTrajectory([there, back] * laps, name=f"shuttle x{laps}")


def rss_mb() -> float:
    """Resident set size of this process (MB), from /proc."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


_EMPTY = tracemalloc.Snapshot((), 1)


def _snapshot() -> tracemalloc.Snapshot:
    return tracemalloc.take_snapshot().filter_traces(_SNAPSHOT_FILTERS)


def top_growth(first: tracemalloc.Snapshot, last: tracemalloc.Snapshot, n: int = TOP_GROWTH) -> list[dict]:
    """The ``n`` allocation sites (file:line) whose traced size grew most from ``first`` to ``last``."""
    out = []
    for stat in last.compare_to(first, "lineno")[:n]:
        frame = stat.traceback[0]
        out.append({"site": f"{_short(frame.filename)}:{frame.lineno}", "growth_kb": stat.size_diff / 1024.0,
                    "size_kb": stat.size / 1024.0, "blocks_growth": stat.count_diff})
    return out


def _short(path: str) -> str:
    for marker in ("site-packages/", "/work/main/", "lib/python3"):
        if marker in path:
            return path.split(marker, 1)[1]
    return path


def _percentiles(values: list[float]) -> tuple[float, float, float]:
    if not values:
        return float("nan"), float("nan"), float("nan")
    v = np.asarray(values)
    return float(np.median(v)), float(np.percentile(v, 99)), float(v.max())


def trend_per_minute(rows: list[dict], key: str) -> float:
    """Least-squares slope of ``key`` over the minutes after the first (units per minute)."""
    pts = [(r["minute"], r[key]) for r in rows[1:] if r.get(key) is not None and np.isfinite(r[key])]
    if len(pts) < 2:
        return float("nan")
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0])


class MinuteRows:
    """Per-tick figures gathered into one row per minute (``tick``), with the memory
    columns every row carries."""

    def __init__(self) -> None:
        self.rows: list[dict] = []
        self.period_ms: list[float] = []
        self.cost_ms: list[float] = []

    def close(self, minute: int, **extra) -> dict:
        p50, p99, pmax = _percentiles(self.period_ms)
        c50, c99, cmax = _percentiles(self.cost_ms)
        traced = tracemalloc.get_traced_memory()[0] / 2**20 if tracemalloc.is_tracing() else None
        row = {"minute": minute, "rss_mb": rss_mb(), "traced_mb": traced, "ticks": len(self.period_ms),
               "period_p50_ms": p50, "period_p99_ms": p99, "period_max_ms": pmax,
               "cost_p50_ms": c50, "cost_p99_ms": c99, "cost_max_ms": cmax, "load1": os.getloadavg()[0], **extra}
        self.rows.append(row)
        self.period_ms, self.cost_ms = [], []
        return row


# --- lockstep ---------------------------------------------------------------------------------

class _LockstepProbe:
    """Stands in for the Pilot handed to ``companion.lockstep.fly`` (every attribute is the
    pilot's) and times each tick: the wall time between successive ``command`` calls is a
    whole lockstep tick, the call itself the Pilot's share. At each simulated minute it
    closes a row; at the end of the first it takes the first snapshot (outside the timing)."""

    def __init__(self, pilot, snapshots: bool) -> None:
        self._pilot = pilot
        self.minutes = MinuteRows()
        self.snapshots = snapshots
        self.first: tracemalloc.Snapshot | None = None
        self._last_end: float | None = None
        self._minute_end = MINUTE_S
        self._ticks = 0
        self._tick_log: list[int] = []  # ticks flown at the end of each minute
        self.snapshot_mb = 0.0  # RSS the first snapshot holds from then on

    def __getattr__(self, name):
        return getattr(self._pilot, name)

    def command(self, t, tau, state, trajectory):
        start = time.perf_counter()
        cmd = self._pilot.command(t, tau, state, trajectory)
        end = time.perf_counter()
        if self._last_end is not None:
            self.minutes.period_ms.append((end - self._last_end) * 1e3)
            self.minutes.cost_ms.append((end - start) * 1e3)
        self._ticks += 1
        if t >= self._minute_end - 1e-9:
            self.close_minute(t)
        self._last_end = time.perf_counter()
        return cmd

    def close_minute(self, t: float) -> None:
        est = self._pilot.estimator.health()
        ctrl = self._pilot.controller
        self.minutes.close(
            len(self.minutes.rows) + 1, sim_s=t, history_nodes=est["history_nodes"], mpc_window=len(ctrl.solve_ms),
            fallbacks=sum(v for k, v in self._pilot.counters.items() if k != "ticks"),
            gnss_accepted=est["gnss"]["accepted"], gnss_rejected=est["gnss"]["rejected"],
            gnss_dropped=est["gnss"]["dropped"])
        self._tick_log.append(self._ticks)
        self._minute_end += MINUTE_S
        if self.snapshots and self.first is None:
            before = rss_mb()
            self.first = _snapshot()
            self.snapshot_mb = rss_mb() - before


def _log_bytes_per_tick(log) -> int:
    """Bytes per tick of the flight log's ``np.zeros`` arrays (committed as they fill; the
    estimate arrays are ``np.full`` and committed at once)."""
    arrays = (log.t, log.p, log.v, log.q, log.rates, log.thrust, log.solve_ms, log.fc_mode, log.commanded)
    return sum(a.itemsize * int(np.prod(a.shape[1:])) for a in arrays)


def soak_lockstep(minutes: float, trajectory_kind: str, seed: int, snapshots: bool) -> dict:
    settings = experiments.load_settings()
    trajectory = soak_trajectory(trajectory_kind, minutes * MINUTE_S)
    probe = _LockstepProbe(experiments.make_pilot("mpc", settings), snapshots)
    rss0 = rss_mb()
    log = fly(trajectory, settings.sim, probe, estimator_latency=experiments._estimator_latency(settings),
              state_source="ekf", seed=seed, config=dataclasses.replace(settings.lockstep, keep_measurements=False))
    if probe.minutes.period_ms:
        probe.close_minute(float(log.t[-1]))
    last = _snapshot() if snapshots else None
    per_tick = _log_bytes_per_tick(log)
    for i, (row, ticks) in enumerate(zip(probe.minutes.rows, probe._tick_log)):
        row["log_mb"] = ticks * per_tick / 2**20
        row["rss_net_mb"] = row["rss_mb"] - row["log_mb"] - (probe.snapshot_mb if i > 0 else 0.0)
    inside = (log.tau >= 0.0) & (log.tau <= trajectory.duration)
    ref = trajectory.sample(log.tau[inside])
    errors = pose_errors(log.p[inside], log.q[inside], ref.p, ref.q, "tracking")
    return {
        "mode": "lockstep", "trajectory": trajectory.name, "duration_s": trajectory.duration, "seed": seed,
        "completed": bool(log.completed), "crashed": bool(log.crashed), "wall_s": float(log.wall_s),
        "sim_s": float(log.t[-1]), "rss_before_mb": rss0, "log_bytes_per_tick": per_tick,
        "snapshot_mb": probe.snapshot_mb,
        "tracking_position3d_rmse_m": errors["tracking_position3d_rmse_m"],
        "estimator": log.estimator_health, "pilot": log.pilot_counters,
        "rows": probe.minutes.rows,
        "top_growth": top_growth(probe.first, last) if probe.first is not None and last is not None else [],
    }


# --- loopback ---------------------------------------------------------------------------------

class _TapStats(LatencyStats):
    """The service's latency reservoir, also handing each value to ``sink``."""

    def __init__(self, sink: list[float]) -> None:
        super().__init__()
        self._sink = sink

    def add(self, value_ms: float) -> None:
        super().add(value_ms)
        self._sink.append(value_ms)


class ProbedService(Service):
    """The service with a per-tick probe: tick period, tick cost, queue depth, and at each
    wall-clock minute of running a row with memory, depths and counters. ``trace``: start
    tracemalloc when the phase becomes ``flying``."""

    def __init__(self, *args, trace: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.trace = trace
        self.minutes = MinuteRows()
        self.latency_ms: list[float] = []
        self.latency = _TapStats(self.latency_ms)
        self._period = 1.0 / self.settings.service.control_rate_hz
        self._last_tick: float | None = None
        self._t0: float | None = None
        self._queue_max = 0
        self._late = 0
        self._before = dict(self.counters)

    def tick(self, t: float, imu_arrival: float | None) -> None:
        super().tick(t, imu_arrival)
        end = self.clock()
        if self._t0 is None:
            self._t0 = t
        if self._last_tick is not None:
            period = t - self._last_tick
            self.minutes.period_ms.append(period * 1e3)
            self._late += period > 1.5 * self._period
        self.minutes.cost_ms.append((end - t) * 1e3)
        self._last_tick = t
        self._queue_max = max(self._queue_max, self.queue.qsize())
        if self.trace and not tracemalloc.is_tracing() and self.director.phase == Phase.FLYING:
            tracemalloc.start()
        if end - self._t0 >= MINUTE_S * (len(self.minutes.rows) + 1):
            self.close_minute()

    def close_minute(self) -> None:
        lat = _percentiles(self.latency_ms)
        now = dict(self.counters)
        delta = {k: now[k] - self._before.get(k, 0) for k in ("chunks", "queue_dropped", "ticks", "timer_ticks",
                                                               "setpoints", "estimator_rejected")}
        recorder = self.recorder.health() if self.recorder is not None else {}
        self.minutes.close(
            len(self.minutes.rows) + 1, late=self._late, latency_p50_ms=lat[0], latency_p99_ms=lat[1],
            latency_max_ms=lat[2], queue_max=self._queue_max, recorder_queue=recorder.get("queue_depth"),
            recorder_state=recorder.get("state"), telemetry_queued=self.telemetry.health()["queued"],
            history_nodes=self.estimator.health()["history_nodes"], mpc_window=len(self.pilot.controller.solve_ms),
            fallbacks=sum(v for k, v in self.pilot.counters.items() if k != "ticks"), phase=self.director.phase.value,
            **delta)
        self._before, self._queue_max, self._late = now, 0, 0
        self.latency_ms.clear()


def _raise_priority() -> None:
    """This thread (and the service threads it starts) at the priority ``companion.loopback``
    gives the service process (the systemd unit's); the vehicle, started before, keeps its own."""
    try:
        os.nice(SERVICE_NICE)
    except OSError:
        pass  # not permitted: the default priority, as in companion.loopback


def soak_loopback(minutes: float, trajectory_kind: str, seed: int, snapshots: bool, keep: Path | None) -> dict:
    directory = keep or Path(tempfile.mkdtemp(prefix="companion-soak-"))
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"soak-{trajectory_kind}.csv"
    export_csv(soak_trajectory(trajectory_kind, minutes * MINUTE_S), path)
    run = LoopbackRun(directory)
    loop = Loopback(str(path), 1, run, seed=seed)
    try:
        loop.start_vehicle()
        _raise_priority()
        settings, table = load_service_settings([run.service_config])
        trajectory = experiments.load_trajectory(settings.mission.trajectory, settings.mission.mode)
        service = ProbedService(settings, table, trajectory, recording_path=run.recording, trace=snapshots)
        previous = {sig: signal.signal(sig, lambda *_: service.stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
        rss0 = rss_mb()
        try:
            status = service.run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if service.minutes.period_ms:
            service.close_minute()
        last = _snapshot() if tracemalloc.is_tracing() else None
        run.summary.write_text(to_json(status))
    finally:
        loop.stop()
    scored = loop.result()
    return {
        "mode": "loopback", "trajectory": trajectory.name, "duration_s": trajectory.duration, "seed": seed,
        "completed": scored["completed"], "crashed": scored["crashed"], "phase": status["phase"],
        "failsafe_reason": status["failsafe_reason"], "wall_s": scored["wall_s"], "rss_before_mb": rss0,
        "tracking_position3d_rmse_m": scored.get("tracking_position3d_rmse_m"),
        "latency_ms_p99": status.get("latency_ms_p99"), "counters": status["counters"], "pilot": status["pilot"],
        "recorder": status.get("recorder"), "run_directory": str(directory), "rows": service.minutes.rows,
        "top_growth": top_growth(_EMPTY, last) if last is not None else [],
    }


# --- output -----------------------------------------------------------------------------------

_COMMON = (("min", "minute", "{:>3d}"), ("RSS MB", "rss_mb", "{:7.1f}"), ("traced", "traced_mb", "{:7.1f}"))
_TIMING = (("p50", "period_p50_ms", "{:6.2f}"), ("p99", "period_p99_ms", "{:6.2f}"), ("max", "period_max_ms", "{:6.1f}"))
COLUMNS = {
    "lockstep": _COMMON + (("log", "log_mb", "{:5.1f}"), ("RSS-net", "rss_net_mb", "{:7.1f}")) + _TIMING + (
        ("cmd p99", "cost_p99_ms", "{:7.2f}"), ("hist", "history_nodes", "{:4d}"), ("mpc win", "mpc_window", "{:7d}"),
        ("fallb", "fallbacks", "{:5d}"), ("gnss acc/rej/drop", None, "{gnss_accepted}/{gnss_rejected}/{gnss_dropped}"),
        ("load", "load1", "{:4.1f}")),
    "loopback": _COMMON + _TIMING + (
        ("late", "late", "{:4d}"), ("lat p99", "latency_p99_ms", "{:7.2f}"), ("cost p99", "cost_p99_ms", "{:8.2f}"),
        ("queue", "queue_max", "{:5d}"), ("rec q", "recorder_queue", "{:5d}"), ("tel q", "telemetry_queued", "{:5d}"),
        ("hist", "history_nodes", "{:4d}"), ("chunks", "chunks", "{:6d}"), ("drop", "queue_dropped", "{:4d}"),
        ("fallb", "fallbacks", "{:5d}"), ("phase", "phase", "{:>9s}"), ("load", "load1", "{:4.1f}")),
}


def _cell(fmt: str, key: str | None, row: dict) -> str:
    if key is None:
        return fmt.format(**row)
    value = row.get(key)
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return fmt.format(value)


def table(result: dict) -> str:
    """The per-minute rows, the trends and the top growth as text."""
    cols = COLUMNS[result["mode"]]
    cells = [[h for h, _, _ in cols]] + [[_cell(f, k, r) for _, k, f in cols] for r in result["rows"]]
    widths = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in cells]
    s = result["summary"]
    lines += [
        "",
        f"{result['mode']} {result['trajectory']} ({result['duration_s']:.0f} s), seed {result['seed']}: "
        f"completed {result['completed']}, crashed {result['crashed']}, tracking 3-D RMSE "
        f"{result['tracking_position3d_rmse_m'] or float('nan'):.3f} m, wall {result['wall_s']:.0f} s",
        f"RSS before {result['rss_before_mb']:.1f} MB, after minute 1 {s['rss_first_mb']:.1f} MB, "
        f"at the end {s['rss_last_mb']:.1f} MB (range after minute 1: {s['rss_range_after_first_mb']:.1f} MB)",
        "trend per minute after minute 1: " + ", ".join(
            f"{k} {v:+.3f}" for k, v in s["trend_per_minute"].items() if v is not None and np.isfinite(v)),
        f"load average at start {s['load_start']}, at the end {s['load_end']}",
    ]
    if result["top_growth"]:
        lines += ["", "tracemalloc, largest growth " + ("minute 1 → end" if result["mode"] == "lockstep"
                                                        else "(allocated in flight, alive after the stop)") + ":"]
        lines += [f"  {g['growth_kb']:+10.1f} kB  ({g['size_kb']:.1f} kB, {g['blocks_growth']:+d} blocks)  {g['site']}"
                  for g in result["top_growth"]]
    return "\n".join(lines)


def summarize(result: dict, load_start: tuple[float, ...]) -> dict:
    rows = result["rows"]
    rss_key = "rss_net_mb" if result["mode"] == "lockstep" else "rss_mb"
    after = [r[rss_key] for r in rows[1:]] or [rows[0][rss_key]]
    keys = [rss_key, "traced_mb", "period_p99_ms", "cost_p99_ms"] + (["latency_p99_ms"] if result["mode"] == "loopback" else [])
    return {
        "rss_first_mb": rows[0]["rss_mb"], "rss_last_mb": rows[-1]["rss_mb"],
        "rss_range_after_first_mb": max(after) - min(after),
        "trend_per_minute": {k: trend_per_minute(rows, k) for k in keys},
        "load_start": [round(x, 2) for x in load_start], "load_end": [round(x, 2) for x in os.getloadavg()],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=("lockstep", "loopback"))
    parser.add_argument("--minutes", type=float, default=None, help="trajectory length (default 30 lockstep, 5 loopback)")
    parser.add_argument("--trajectory", choices=("shuttle", "hover"), default="shuttle")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tracemalloc", action=argparse.BooleanOptionalAction, default=None,
                        help="trace Python allocations (default: on for lockstep, off for loopback, where "
                             "its cost pushes the solves over their budget)")
    parser.add_argument("--keep", type=Path, default=None, help="loopback: run directory to keep (default: a temporary one)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    lockstep = args.mode == "lockstep"
    minutes = args.minutes if args.minutes is not None else (30.0 if lockstep else 5.0)
    trace = args.tracemalloc if args.tracemalloc is not None else lockstep
    load_start = os.getloadavg()
    if lockstep:
        if trace:
            tracemalloc.start()
        result = soak_lockstep(minutes, args.trajectory, args.seed, trace)
    else:
        result = soak_loopback(minutes, args.trajectory, args.seed, trace, args.keep)
    result["summary"] = summarize(result, load_start)
    print(to_json(result) if args.json else table(result))
    return 0 if result["completed"] else 1


if __name__ == "__main__":
    sys.exit(main())
