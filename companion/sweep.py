"""``companion sweep``: the thesis' maximum-noise scenarios (§5.6, Tables 27-30).

A closed-loop flight (race mode 3 by default, ``--state ekf``, MPC, GNSS delay) is flown
with one noise group raised from the Table 8 level until the tracking RMSE (thesis total)
passes the limit or the flight crashes / does not complete.

Levels. Every raised noise follows one geometric path, ``σ(λ) = σ₀ (σ_thesis / σ₀)^λ``:
``λ = 0`` is the Table 8 level, ``λ = 1`` the thesis' maximum of that scenario (so
scenario 3 raises acceleration and angular-rate noise together and meets Table 30 at
``λ = 1``), and beyond 1 the path continues up to the largest value the configuration
accepts. The search is a fixed ladder in λ whose step raises the fastest-growing noise by
at most √2 and lands exactly on ``λ = 1``, scanned upwards ``jobs`` rungs at a time until
a rung fails; then ``steps`` refinement rounds split the interval between the last pass
and the first failure into ``jobs + 1`` parts (a bisection for one job). The result
assumes a pass/fail boundary, i.e. that the RMSE grows with the noise: with one seed each
level scales the same noise draws, so it does up to the controller's own variability.

One gyro, two streams: the FC's rate loop samples it at ``fc.rate_hz``, the companion's
IMU stream carries its average over each ``1 / imu.rate_hz`` (PX4's HIGHRES_IMU is the
delta angle over the interval divided by it, not a raw sample). The thesis put its noise on
the data its estimator received, so a channel's σ is per IMU-stream sample; the FC's raw
samples have the same white-noise density, i.e. √(fc.rate_hz / imu.rate_hz) times that σ
per sample (1.58× at 1 kHz / 400 Hz), before the FC's own gyro low-pass.

What the estimator is told: GNSS fixes carry their σ (the simulator's GST, which the
default preset uses with a floor), FC attitude samples carry theirs (× the preset's
inflation), so scenarios 1 and 2 retune those measurements by themselves. The IMU noise
densities follow each case's simulated IMU (``companion fly --datasheet``), as the thesis
retuned its filter per scenario; ``--untuned`` keeps the preset's (overconfident at high
noise), ``--preset`` picks another set.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from estimator import FixQuality, GnssFix, fusion

from .experiments import ExperimentSettings, imu_noise_from_sensor, load_settings, run_fly

TRACKING_LIMIT_M = 0.2
"""Thesis' specification for autonomous flight: total tracking position RMSE."""

LADDER_RATIO = math.sqrt(2.0)
"""Largest factor between neighbouring ladder rungs, on the fastest-growing noise."""


@dataclass(frozen=True)
class Channel:
    """One row of the thesis' table: a measurement's noise and the ``[sim]`` keys it sets.

    ``thesis``: its value in the thesis' final run of the scenario (SI), None where the
    scenario leaves the configured value alone (the thesis: its Table 8 value, ``table8``).
    A ramped channel follows the λ path from the configured value to ``thesis``; a fixed
    one is held at it.
    """

    label: str
    name: str
    keys: tuple[str, ...]
    unit: str
    display_scale: float
    table8: float
    thesis: float | None
    ramped: bool = False


def _channels(rate: float | None = None, attitude: float | None = None, position: float | None = None,
              accel: float | None = None, ramped: Sequence[str] = ()) -> tuple[Channel, ...]:
    """The five rows of Tables 27-30; ``None`` keeps the Table 8 level."""
    rows = [
        ("Position", "position_noise_m", ("gnss.noise",), "m", 1.0, position, 0.01),
        ("Acceleration", "accel_noise_mps2", ("imu.accel_noise",), "m/s²", 1.0, accel, 0.1),
        # The FC's rate loop reads the same gyro as the IMU stream (see key_scales).
        ("Angular rate", "gyro_noise_dps", ("imu.gyro_noise", "fc.gyro_noise"), "°/s", math.degrees(1.0), rate,
         math.radians(1.0)),
        ("Attitude", "attitude_noise_deg", ("attitude.noise",), "°", math.degrees(1.0), attitude, math.radians(0.5)),
        ("Magnetic field", "mag_noise", ("mag.noise",), "", 1.0, None, 0.05),
    ]
    return tuple(Channel(label, name, keys, unit, scale, table8, thesis, name in ramped)
                 for label, name, keys, unit, scale, thesis, table8 in rows)


# The thesis' rate maxima are 1 and 0.75 rad/s (printed as 57.3 and 42.97 °/s).
SCENARIOS: dict[int, tuple[Channel, ...]] = {
    1: _channels(rate=1.0, attitude=math.radians(20.0), ramped=("gyro_noise_dps",)),
    2: _channels(position=0.5, ramped=("position_noise_m",)),
    3: _channels(accel=1.25, rate=0.75, ramped=("accel_noise_mps2", "gyro_noise_dps")),
}
THESIS_TRACKING_M = {1: 0.42, 2: 0.24, 3: 0.17}
"""The thesis' final tracking RMSE of each scenario."""


def key_scales(settings: ExperimentSettings) -> dict[str, float]:
    """σ per sample of a ``[sim]`` key over its channel's (the IMU stream's), where not 1:
    the FC samples the gyro whose averages the stream carries (module docstring)."""
    return {"fc.gyro_noise": math.sqrt(settings.sim.fc.rate_hz / settings.sim.imu.rate_hz)}


def _sim_field(settings: ExperimentSettings, key: str) -> tuple[float, tuple[float, float]]:
    """Configured value (the largest element of a vector) and accepted range of ``[sim]`` ``key``."""
    section, name = key.split(".")
    table = getattr(settings.sim, section)
    value = getattr(table, name)
    meta = next(f for f in dataclasses.fields(table) if f.name == name).metadata
    return float(np.max(value)), meta["range"]


@dataclass(frozen=True)
class Plan:
    """A scenario resolved against the configuration: the path σ(λ) of every channel."""

    scenario: int
    channels: tuple[Channel, ...]
    original: dict[str, float]
    cap: float
    """Largest λ every ramped key's configured range accepts."""
    scale: dict[str, float]
    """Per-key σ factor over the channel's σ (``key_scales``)."""

    def sigma(self, ch: Channel, level: float) -> float:
        if ch.thesis is None:
            return self.original[ch.name]
        if not ch.ramped:
            return ch.thesis
        s0 = self.original[ch.name]
        return s0 * (ch.thesis / s0) ** level

    def overrides(self, level: float, settings: ExperimentSettings) -> tuple[str, ...]:
        """``--noise`` items for ``level``: the channels the scenario sets."""
        out = []
        for ch in self.channels:
            if ch.thesis is None:
                continue
            for key in ch.keys:
                # The cap is computed in floating point; never step past the accepted range.
                s = min(self.sigma(ch, level) * self.scale.get(key, 1.0), _sim_field(settings, key)[1][1])
                out.append(f"{key}=[{s!r},{s!r},{s!r}]" if key == "gnss.noise" else f"{key}={s!r}")
        return tuple(out)

    def ladder(self) -> list[float]:
        """Rungs from 0 to the cap, λ = 1 among them, neighbours at most LADDER_RATIO apart."""
        growth = max(math.log(ch.thesis / self.original[ch.name]) for ch in self.channels if ch.ramped)
        per_unit = math.ceil(growth / math.log(LADDER_RATIO))
        # k / per_unit (not k * step) so that λ = 1 is exactly a rung.
        rungs = [k / per_unit for k in range(math.floor(self.cap * per_unit + 1e-9) + 1)]
        return rungs if rungs[-1] >= self.cap - 1e-9 else rungs + [self.cap]


def make_plan(scenario: int, settings: ExperimentSettings) -> Plan:
    channels = SCENARIOS[scenario]
    original = {ch.name: _sim_field(settings, ch.keys[0])[0] for ch in channels}
    scale = key_scales(settings)
    cap = min(
        math.log(_sim_field(settings, key)[1][1] / (scale.get(key, 1.0) * original[ch.name]))
        / math.log(ch.thesis / original[ch.name])
        for ch in channels if ch.ramped for key in ch.keys
    )
    return Plan(scenario, channels, original, cap, scale)


def passed(m: dict) -> bool:
    rmse = m.get("tracking_position_rmse_m")
    return bool(m["completed"]) and not m["crashed"] and rmse is not None and rmse <= TRACKING_LIMIT_M


Evaluate = Callable[[Sequence[float]], list[dict]]
"""Flights at a batch of levels (λ), metrics in the same order."""


@dataclass
class SearchResult:
    results: dict[float, dict]
    max_level: float | None
    """Highest λ that passed below the first failure; None if the Table 8 level failed."""
    first_fail: float | None
    """Lowest λ known to fail; None if the ladder passed up to the cap."""


def search(evaluate: Evaluate, ladder: Sequence[float], steps: int, jobs: int) -> SearchResult:
    """Ladder scan, ``jobs`` rungs per batch, then ``steps`` (jobs+1)-section rounds;
    λ = 1 (the thesis' maximum) is always flown for the leeway check."""
    results: dict[float, dict] = {}

    def scan(levels: Sequence[float], lo: float | None) -> tuple[float | None, float | None]:
        """Fly ``levels`` (ascending); last pass before the first failure, and that failure."""
        todo = [x for x in levels if x not in results]
        results.update(zip(todo, evaluate(todo)))
        for x in levels:
            if not passed(results[x]):
                return lo, x
            lo = x
        return lo, None

    lo: float | None = None
    hi: float | None = None
    for i in range(0, len(ladder), jobs):
        lo, hi = scan(ladder[i:i + jobs], lo)
        if hi is not None:
            break
    if lo is not None and hi is not None:
        for _ in range(steps):
            inner = [lo + (hi - lo) * k / (jobs + 1) for k in range(1, jobs + 1)]
            lo, fail = scan(inner, lo)
            hi = hi if fail is None else fail
    if 1.0 not in results:
        scan([1.0], None)
    return SearchResult(results, lo, hi)


class Progress:
    """A one-line textual progress bar on ``stream``; the total is an estimate that grows if passed."""

    def __init__(self, total: int, label: str, stream: TextIO = sys.stderr, width: int = 30) -> None:
        self.total, self.done, self.label, self.stream, self.width = total, 0, label, stream, width
        self.t0 = time.perf_counter()

    def step(self, note: str) -> None:
        self.done += 1
        self.total = max(self.total, self.done)
        self._draw(note)

    def close(self) -> None:
        self.total = self.done
        self._draw("done")
        self.stream.write("\n")
        self.stream.flush()

    def _draw(self, note: str) -> None:
        filled = round(self.width * self.done / self.total) if self.total else self.width
        bar = "#" * filled + "-" * (self.width - filled)
        elapsed = time.perf_counter() - self.t0
        self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total} {elapsed:5.0f} s  {note:<40.40s}")
        self.stream.flush()


@dataclass(frozen=True)
class FlightSpec:
    """What every case of a sweep shares; a case adds its ``--noise`` items."""

    trajectory: str = "race"
    mode: int = 3
    delay: float = 0.4
    seed: int = 0
    preset: str | None = None
    config: tuple[Path, ...] = ()
    noise: tuple[str, ...] = ()
    # The estimator's IMU noise is configured from each case's simulated IMU, as the thesis
    # retuned its filter per scenario and an integrator configures a new sensor.
    datasheet: bool = True

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> FlightSpec:
        return cls(args.trajectory, args.mode, args.delay, args.seed, args.preset, tuple(args.config), tuple(args.noise),
                   not args.untuned)


CASE_KEYS = ("tracking_position_rmse_m", "tracking_position3d_rmse_m", "estimation_position_rmse_m",
             "estimation_attitude_rmse_deg", "completed", "crashed", "wall_s")


def fly_case(spec: FlightSpec, overrides: tuple[str, ...]) -> dict:
    """One closed-loop ``companion fly --state ekf --controller mpc`` flight (runs in a worker).

    A run that never takes off (the estimator does not reach the mission's heading σ
    within ``max_start_s`` at extreme noise) is a failed case, ``error`` saying why, not the end of the sweep."""
    args = argparse.Namespace(
        trajectory=spec.trajectory, mode=spec.mode, delay=spec.delay, seed=spec.seed, preset=spec.preset,
        config=list(spec.config), noise=list(spec.noise) + list(overrides), world=[], no_compensation=False,
        plot=None, state="ekf", controller="mpc", compare=False, datasheet=spec.datasheet, fault=[],
    )
    try:
        result, _ = run_fly(args)
    except RuntimeError as e:
        return {**{k: None for k in CASE_KEYS}, "completed": False, "crashed": False, "error": str(e)}
    return {**{k: result.get(k) for k in CASE_KEYS}, "error": None}


def parallel_evaluator(pool: ProcessPoolExecutor, spec: FlightSpec, plan: Plan, settings: ExperimentSettings,
                       progress: Progress) -> Evaluate:
    def evaluate(levels: Sequence[float]) -> list[dict]:
        futures = {pool.submit(fly_case, spec, plan.overrides(x, settings)): i for i, x in enumerate(levels)}
        out: list[dict] = [{}] * len(levels)
        for f in as_completed(futures):
            i = futures[f]
            out[i] = f.result()
            rmse = out[i]["tracking_position_rmse_m"]
            progress.step(f"λ={levels[i]:.3f} " + ("failed" if rmse is None else f"{rmse:.3f} m"))
        return out
    return evaluate


def _estimator_view(spec: FlightSpec, plan: Plan, level: float) -> dict:
    """What the filter assumes at ``level``: GNSS and attitude σ it uses, and its IMU noise
    densities over the simulator's (1 = told the truth, below 1 = overconfident)."""
    settings = load_settings(list(spec.config), list(spec.noise))
    sim = load_settings(list(spec.config), list(spec.noise) + list(plan.overrides(level, settings))).sim
    est = settings.estimator if spec.preset is None else dataclasses.replace(settings.estimator, preset=spec.preset)
    noise = imu_noise_from_sensor(est.noise_params, sim.imu) if spec.datasheet else est.noise_params
    reported = sim.gnss.reported_sigma_scale * np.asarray(sim.gnss.noise, dtype=float)
    fix = GnssFix(0.0, np.zeros(3), reported, FixQuality(sim.gnss.fix_quality))
    density = lambda sigma: sigma / math.sqrt(sim.imu.rate_hz)
    return {
        "estimator_preset": est.preset,
        "estimator_gnss_sigma_m": float(np.max(fusion.gnss.sigma(fix, noise))),
        "estimator_attitude_sigma_deg": math.degrees(sim.attitude.noise * noise.attitude_inflation),
        "estimator_gyro_noise_ratio": noise.gyro_noise / density(sim.imu.gyro_noise),
        "estimator_accel_noise_ratio": noise.accel_noise / density(sim.imu.accel_noise),
    }


def summarize(spec: FlightSpec, plan: Plan, found: SearchResult) -> dict:
    """The flat JSON object: per channel ``original_*``, ``max_*`` (passed), ``thesis_max_*``;
    RMSE at the maximum passed and at the thesis' maximum; every case as parallel lists."""
    out: dict = {"scenario": plan.scenario, "trajectory": spec.trajectory, "mode": spec.mode, "delay_s": spec.delay,
                 "seed": spec.seed, "tracking_limit_m": TRACKING_LIMIT_M, "max_level": found.max_level,
                 "first_fail_level": found.first_fail, "level_cap": plan.cap,
                 "capped": found.max_level is not None and found.first_fail is None}
    for ch in plan.channels:
        k = ch.display_scale
        out[f"original_{ch.name}"] = plan.original[ch.name] * k
        out[f"max_{ch.name}"] = None if found.max_level is None else plan.sigma(ch, found.max_level) * k
        out[f"thesis_max_{ch.name}"] = (ch.table8 if ch.thesis is None else ch.thesis) * k
    at_max = found.results.get(found.max_level, {})
    at_thesis = found.results[1.0]
    out["tracking_position_rmse_m_at_max"] = at_max.get("tracking_position_rmse_m")
    out["tracking_position_rmse_m_at_thesis_max"] = at_thesis["tracking_position_rmse_m"]
    out["estimation_position_rmse_m_at_thesis_max"] = at_thesis["estimation_position_rmse_m"]
    out["completed_at_thesis_max"] = at_thesis["completed"]
    out["crashed_at_thesis_max"] = at_thesis["crashed"]
    out["passed_at_thesis_max"] = passed(at_thesis)
    out["thesis_tracking_position_rmse_m"] = THESIS_TRACKING_M[plan.scenario]
    out.update({f"{k}_at_thesis_max": v for k, v in _estimator_view(spec, plan, 1.0).items()})
    levels = sorted(found.results)
    out["case_level"] = levels
    for ch in plan.channels:
        if ch.ramped:
            out[f"case_{ch.name}"] = [plan.sigma(ch, x) * ch.display_scale for x in levels]
    for key in ("tracking_position_rmse_m", "completed", "crashed", "error"):
        out[f"case_{key}"] = [found.results[x].get(key) for x in levels]
    out["case_passed"] = [passed(found.results[x]) for x in levels]
    out["cases"] = len(levels)
    return out


def _value(v: float | None, unit: str) -> str:
    return "—" if v is None else f"{v:.4g} {unit}".rstrip()


def sweep_table(summary: dict, plan: Plan) -> str:
    """Thesis Tables 27-30 with the measured maximum and its RMSE, then the cases flown."""
    s = summary
    limit_note = " (config range limit: not exceeded)" if s["capped"] else ""
    lines = [f"Scenario {s['scenario']}: maximum noise levels, {s['trajectory']} mode {s['mode']}, "
             f"delay {s['delay_s']} s, tracking limit {s['tracking_limit_m']} m{limit_note}",
             f"{'Data':24s}{'Original σ':>14s}{'Maximum σ passed':>18s}{'Thesis maximum σ':>18s}"]
    for ch in plan.channels:
        mark = " (raised)" if ch.ramped else " (set)" if ch.thesis is not None else ""
        lines.append(f"{ch.label + mark:24s}{_value(s[f'original_{ch.name}'], ch.unit):>14s}"
                     f"{_value(s[f'max_{ch.name}'], ch.unit):>18s}{_value(s[f'thesis_max_{ch.name}'], ch.unit):>18s}")
    rmse = lambda v: "—" if v is None else f"{v:.3f} m"
    lines += [
        "",
        f"{'tracking RMSE at maximum passed':40s}{rmse(s['tracking_position_rmse_m_at_max'])}",
        f"{'tracking RMSE at thesis maximum':40s}{rmse(s['tracking_position_rmse_m_at_thesis_max'])}"
        f"  (thesis {s['thesis_tracking_position_rmse_m']} m)",
        f"{'estimator at thesis maximum':40s}preset {s['estimator_preset_at_thesis_max']}, "
        f"GNSS σ {s['estimator_gnss_sigma_m_at_thesis_max']:.3g} m, "
        f"attitude σ {s['estimator_attitude_sigma_deg_at_thesis_max']:.3g}°, "
        f"gyro/accel density ×{s['estimator_gyro_noise_ratio_at_thesis_max']:.3g}"
        f"/×{s['estimator_accel_noise_ratio_at_thesis_max']:.3g} of the simulator's",
        "",
        "cases (λ: 0 = Table 8, 1 = thesis maximum)",
    ]
    ramped = [ch for ch in plan.channels if ch.ramped]
    for i, level in enumerate(s["case_level"]):
        sig = ", ".join(_value(s[f"case_{ch.name}"][i], ch.unit) for ch in ramped)
        verdict = ("pass" if s["case_passed"][i] else "crashed" if s["case_crashed"][i] else
                   s["case_error"][i] or ("incomplete" if not s["case_completed"][i] else "fail"))
        lines.append(f"  λ={level:6.3f}  {sig:28s}{rmse(s['case_tracking_position_rmse_m'][i]):>10s}  {verdict}")
    lines.append(f"{s['cases']} flights, {s['wall_s']:.0f} s wall on {s['jobs']} jobs")
    return "\n".join(lines)


def run_sweep(scenario: int, spec: FlightSpec, steps: int = 2, jobs: int | None = None,
              evaluate: Evaluate | None = None) -> tuple[dict, Plan]:
    """The search of one scenario, flown on ``jobs`` processes unless ``evaluate`` is given."""
    t0 = time.perf_counter()
    jobs = jobs or os.cpu_count() or 1
    settings = load_settings(list(spec.config), list(spec.noise))
    plan = make_plan(scenario, settings)
    ladder = plan.ladder()
    if evaluate is not None:
        found = search(evaluate, ladder, steps, jobs)
    else:
        progress = Progress(len(ladder) + steps * jobs + 1, f"sweep {scenario}")
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            found = search(parallel_evaluator(pool, spec, plan, settings, progress), ladder, steps, jobs)
        progress.close()
    summary = summarize(spec, plan, found)
    summary["jobs"] = jobs
    summary["wall_s"] = time.perf_counter() - t0
    return summary, plan
