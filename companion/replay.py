"""Replay: a recording through fresh decoders into a fresh companion core (or estimator),
compared with what the service recorded.

The decoders, the estimator, the flight director and the controller are deterministic in
the recorded (t, bytes) sequence, so feeding the chunks in file order and ticking the core
where the service ticked reproduces every estimate, every setpoint and every decision bit
for bit. Where it ticked: every tick with an estimate recorded one (``/estimate`` at the
tick's time, first of the tick's records); a tick before alignment leaves a record only
when it decided something (``/event``), and the ticks that left none changed nothing that
a later decision depends on. Compared: each estimate (every recorded field), each
setpoint (every field of the ``PilotCommand`` but ``solve_ms``, a wall time), each phase
or failsafe event (kind and detail). A live tick flown on the fallback because its solve
overran the wall-clock budget (the replayed solve takes its own time) is replayed as an
overrun (``Pilot.overrun_next``) where the recording shows a fallback setpoint, so the
controller, the fallback and the observer go on from what was flown; such ticks are
counted (with the ticks a failed solve put on the fallback) in ``setpoints_fallback`` and
compared like any other.
"""
from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from estimator import NavState
from links import Decoder

from .core import CompanionCore
from .flight import Phase
from .recording import (
    _STATE_FIELDS, ESTIMATOR_INPUTS, EstimateRecord, EventRecord, RawRecord, SetpointRecord, read_recording,
)

# Events the core decides (the service's own, such as "started" or "queue_dropped", are not replayed).
DECISION_KINDS = frozenset(p.value for p in Phase) | {"failsafe"}
_SETPOINT_FIELDS = ("body_rates", "thrust_normalized", "angular_accel", "thrust", "source")


@dataclass
class ReplayResult:
    """What replaying a recording gave.

    ``estimates``: recorded estimates compared; ``exact``: of those, how many the replay
    reproduced bit-for-bit (every recorded field equal); ``no_state``: how often the
    replayed estimator had no state there; ``max_abs_diff``: per field over the estimates
    it had (``covariance`` only if recorded in full). With a core: ``setpoints`` /
    ``setpoints_exact`` / ``setpoints_fallback`` and ``decisions`` / ``decisions_exact``
    (module docstring); ``first_divergence`` the first setpoint or decision that differed.
    ``chunks`` / ``bytes`` per link fed, ``skipped_chunks`` per link without a decoder,
    ``measurements`` per type fed to the estimator, ``decoder_counters`` after the replay.
    ``t`` (k,) and ``recorded`` / ``replayed``: per field (k, n) arrays for plotting, NaN
    rows where there was no state. ``bad_records``: malformed messages skipped (see
    :class:`~companion.recording.RecordingReader`).
    """

    estimates: int = 0
    exact: int = 0
    no_state: int = 0
    max_abs_diff: dict[str, float] = field(default_factory=dict)
    setpoints: int = 0
    setpoints_exact: int = 0
    setpoints_fallback: int = 0
    decisions: int = 0
    decisions_exact: int = 0
    first_divergence: dict | None = None
    chunks: dict[str, int] = field(default_factory=dict)
    bytes: dict[str, int] = field(default_factory=dict)
    skipped_chunks: dict[str, int] = field(default_factory=dict)
    measurements: dict[str, int] = field(default_factory=dict)
    decoder_counters: dict[str, dict] = field(default_factory=dict)
    truncated: bool = False
    error: str | None = None
    bad_records: int = 0
    corrupt_chunks: int = 0
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    recorded: dict[str, np.ndarray] = field(default_factory=dict)
    replayed: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def compared(self) -> int:
        return self.estimates + self.setpoints + self.decisions

    @property
    def identical(self) -> bool:
        """Something was compared, and every estimate, setpoint and decision
        was reproduced exactly."""
        return (self.compared > 0 and self.exact == self.estimates and self.decisions_exact == self.decisions
                and self.setpoints_exact == self.setpoints)

    def summary(self) -> dict:
        """The scalar results (for JSON output)."""
        return {"estimates": self.estimates, "exact": self.exact, "identical": self.identical,
                "compared": self.compared, "no_state": self.no_state, "max_abs_diff": self.max_abs_diff,
                "setpoints": self.setpoints, "setpoints_exact": self.setpoints_exact,
                "setpoints_fallback": self.setpoints_fallback, "decisions": self.decisions,
                "decisions_exact": self.decisions_exact, "first_divergence": self.first_divergence,
                "chunks": self.chunks, "skipped_chunks": self.skipped_chunks,
                "measurements": self.measurements, "decoder_counters": self.decoder_counters,
                "truncated": self.truncated, "error": self.error, "bad_records": self.bad_records,
                "corrupt_chunks": self.corrupt_chunks}


def _recorded_fields(r: EstimateRecord) -> dict[str, np.ndarray]:
    """The fields a recorded estimate carries (the covariance parts as far as recorded)."""
    out = {name: getattr(r, name) for name in _STATE_FIELDS}
    if r.covariance_diagonal is not None:
        out["covariance_diagonal"] = r.covariance_diagonal
    if r.covariance is not None:
        out["covariance"] = r.covariance
    return out


def _state_fields(s: NavState) -> dict[str, np.ndarray]:
    """The same fields of a live state."""
    out = {name: np.asarray(getattr(s, name), dtype=float) for name in _STATE_FIELDS}
    if s.covariance is not None:
        P = np.asarray(s.covariance, dtype=float)
        out["covariance_diagonal"], out["covariance"] = np.diagonal(P), P
    return out


def _plot_rows(rows: list[dict[str, np.ndarray] | None]) -> dict[str, np.ndarray]:
    """Per field (k, n): the rows stacked, NaN where a row has no state (or not the field,
    or the field in another size than the first row that has it)."""
    out = {}
    for name in (*_STATE_FIELDS, "covariance_diagonal"):
        n = next((r[name].size for r in rows if r is not None and name in r), 0)
        out[name] = np.array([r[name] if r is not None and name in r and r[name].size == n else np.full(n, np.nan)
                              for r in rows]).reshape(len(rows), n)
    return out


def add_measurements(estimator, measurements) -> int:
    """Every estimator input among ``measurements`` into ``estimator.add``, in order; how many."""
    n = 0
    for m in measurements:
        if isinstance(m, ESTIMATOR_INPUTS):
            estimator.add(m)
            n += 1
    return n


def _same(a, b) -> bool:
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.array_equal(a, b))


def _as_recorded(detail: dict) -> dict:
    """An event's detail as it reads back from the recording (JSON)."""
    return json.loads(json.dumps(detail, default=float))


class _Comparison:
    """The core's side of a replay: ticks where the service ticked, and what they decided."""

    def __init__(self, core: CompanionCore, res: ReplayResult, fallback_ticks: set[float]) -> None:
        self.core, self.res = core, res
        self.last = None  # the Actions of the latest replayed tick
        self._fallback_ticks = fallback_ticks  # ticks the live pilot flew on the fallback

    def tick(self, t: float):
        if self.last is None or self.last.t != t:
            if t in self._fallback_ticks:
                # A failed solve fails again and says so first; a solve that only overran live
                # is taken as overrun here too.
                self.core.pilot.overrun_next()
            self.last = self.core.tick(t)
        return self.last

    def _diverged(self, t: float, what: str, recorded, replayed) -> None:
        if self.res.first_divergence is None:
            self.res.first_divergence = {"t": t, "what": what, "recorded": recorded, "replayed": replayed}

    def setpoint(self, r: SetpointRecord) -> None:
        self.res.setpoints += 1
        a = self.last
        cmd = a.setpoint.command if a is not None and a.t == r.t and a.setpoint is not None else None
        if r.source == "fallback":
            self.res.setpoints_fallback += 1
        if cmd is not None and all(_same(getattr(r, f), getattr(cmd, f)) for f in _SETPOINT_FIELDS):
            self.res.setpoints_exact += 1
        else:
            self._diverged(r.t, "setpoint", {f: np.asarray(getattr(r, f)).tolist() if f != "source" else r.source
                                             for f in _SETPOINT_FIELDS},
                           None if cmd is None else {f: np.asarray(getattr(cmd, f)).tolist() if f != "source"
                                                     else cmd.source for f in _SETPOINT_FIELDS})

    def event(self, r: EventRecord) -> None:
        self.res.decisions += 1
        a = self.tick(r.t)
        got = None if a.event is None else (a.event.kind, _as_recorded(a.event.detail))
        if got == (r.kind, r.detail):
            self.res.decisions_exact += 1
        else:
            self._diverged(r.t, "decision", [r.kind, r.detail], None if got is None else list(got))


def replay(path: str | Path, decoders: Mapping[str, Decoder], estimator=None, *,
           core: CompanionCore | None = None) -> ReplayResult:
    """Feed the recorded chunks through ``decoders[link].decode(t, data)`` into ``core``
    (``CompanionCore.ingest``), or into ``estimator`` alone, and compare, in the recorded
    order, every recorded estimate (the core's at the tick, or ``estimator.state_at(t)``)
    and, with a core, every setpoint and decision (module docstring). ``decoders`` and the
    core or estimator must be fresh and built from the recording's configuration
    (:func:`~companion.recording.recording_metadata`; :func:`replay_service`)."""
    if (core is None) == (estimator is None):
        raise ValueError("replay needs an estimator or a core, not both")
    res = ReplayResult()
    reader = read_recording(path)
    records = list(reader)
    fallback_ticks = {r.t for r in records if isinstance(r, SetpointRecord) and r.source == "fallback"}
    cmp = _Comparison(core, res, fallback_ticks) if core is not None else None
    chunks, nbytes, skipped, kinds = Counter(), Counter(), Counter(), Counter()
    diff: dict[str, float] = {}
    times: list[float] = []
    rec_rows: list[dict] = []
    rep_rows: list[dict | None] = []
    for r in records:
        if isinstance(r, RawRecord):
            decoder = decoders.get(r.link)
            if decoder is None:
                skipped[r.link] += 1
                continue
            chunks[r.link] += 1
            nbytes[r.link] += len(r.data)
            decoded = decoder.decode(r.t, r.data)
            if core is not None:
                for m in decoded:
                    core.ingest(m, r.t)
            else:
                add_measurements(estimator, decoded)
            kinds.update(type(m).__name__ for m in decoded if isinstance(m, ESTIMATOR_INPUTS))
        elif isinstance(r, EstimateRecord):
            res.estimates += 1
            s = cmp.tick(r.t).estimate if cmp is not None else estimator.state_at(r.t)
            want = _recorded_fields(r)
            got = None if s is None else _state_fields(s)
            times.append(r.t)
            rec_rows.append(want)
            rep_rows.append(got)
            if got is None:
                res.no_state += 1
                continue
            same = True
            for name, a in want.items():
                b = got[name]
                d = float(np.max(np.abs(a - b))) if a.shape == b.shape else math.inf
                diff[name] = max(diff.get(name, 0.0), d)
                same = same and a.shape == b.shape and bool(np.array_equal(a, b))
            res.exact += same
        elif isinstance(r, SetpointRecord) and cmp is not None:
            cmp.setpoint(r)
        elif isinstance(r, EventRecord) and cmp is not None and r.kind in DECISION_KINDS:
            cmp.event(r)
    res.max_abs_diff = diff
    res.chunks, res.bytes, res.skipped_chunks, res.measurements = dict(chunks), dict(nbytes), dict(skipped), dict(kinds)
    res.decoder_counters = {link: dict(getattr(d, "counters", {})) for link, d in decoders.items()}
    res.truncated, res.error, res.bad_records = reader.truncated, reader.error, reader.bad_records
    res.corrupt_chunks = reader.corrupt_chunks
    res.t = np.array(times, dtype=float)
    res.recorded, res.replayed = _plot_rows(rec_rows), _plot_rows(rep_rows)
    return res


def replay_service(path: str | Path) -> ReplayResult:
    """Replay a service recording: decoders, estimator, pilot and flight director rebuilt
    from the configuration it carries (the pilot without a wall-clock solve budget, see
    the module docstring), the trajectory from its ``[mission]``."""
    from . import experiments
    from .recording import recording_metadata
    from .service import make_core, make_decoders, settings_from_table

    meta = recording_metadata(path)
    if "config" not in meta:
        raise ValueError(f"{path}: no service configuration in this recording")
    settings = settings_from_table(meta["config"], f"{path} (recorded configuration)")
    trajectory = experiments.load_trajectory(settings.mission.trajectory, settings.mission.mode)
    core = make_core(settings, trajectory, solve_budget=False)
    return replay(path, make_decoders(settings), core=core)
