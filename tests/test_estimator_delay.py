"""Delay compensation: a delayed, out-of-order stream gives exactly the filter that was fed
in validity order, at a node per IMU sample and with IMU down-sampling; the history is
bounded by time whatever rate the IMU is delivered at, and too-old data are dropped and
counted."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from estimator import AdaptationConfig, Estimator, EstimatorConfig
from estimator import synthetic as syn
from estimator.measurements import GnssFix, ImuSample, MagSample, NavState

SPEC = syn.SyntheticSpec(duration=8.0, gnss_latency=0.4, mag_latency=0.15, gnss_velocity_sigma=0.05, seed=3)
# Online adaptation reacts to the order in which fixes arrive, so the equivalence of delayed
# and in-order fusion is a property of the filter with the noise held fixed.
CONFIG = EstimatorConfig(gnss_latency_s=0.4, mag_latency_s=0.15, attitude_interval_s=0.05,
                         adaptation=AdaptationConfig(enabled=False, measure_imu_noise=False))


@pytest.fixture(scope="module")
def run():
    return syn.generate(SPEC)


def _validity_order(events):
    """The same samples sorted by time of validity (IMU first at equal times, otherwise in
    arrival order) — what a filter without any sensor latency would have seen."""
    keyed = [(s.t, not isinstance(s, ImuSample), i, s) for i, (_, s) in enumerate(events)]
    return [s for *_, s in sorted(keyed, key=lambda k: k[:3])]


def _started(run, t0=0.8, config: EstimatorConfig = CONFIG) -> Estimator:
    """An estimator initialised from the truth at ``t0`` (so both filters under comparison
    start identically; alignment itself sees data in arrival order)."""
    i = int(round(t0 * run.spec.imu_rate))
    imu = next(s for _, s in run.events if isinstance(s, ImuSample) and s.t == run.t[i])
    P0 = np.diag([1e-4] * 3 + [1e-4] * 3 + [1e-2] * 3 + [1e-5] * 3 + [1e-2] * 3)
    est = Estimator(config)
    est.initialize(NavState(run.t[i], run.p[i], run.v[i], run.q[i], covariance=P0), imu)
    return est


@pytest.mark.parametrize("filter_rate", [0.0, 100.0])
def test_delayed_fusion_equals_fusion_in_validity_order(run, filter_rate):
    config = replace(CONFIG, filter_rate_hz=filter_rate)
    delayed, ordered = _started(run, config=config), _started(run, config=config)
    t0 = delayed.state().t
    events = [(a, s) for a, s in run.events if s.t > t0]
    probes = []
    for _, s in events:
        delayed.add(s)
        if isinstance(s, GnssFix):
            probes.append(s.t)
    for s in _validity_order(events):
        ordered.add(s)
    a, b = delayed.state(), ordered.state()
    assert a.t == b.t
    for name in ("p", "v", "q", "gyro_bias", "accel_bias"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-11)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-16)
    # Inside the history too, not just at the newest sample.
    for t in [a.t - 0.3, a.t - 0.123]:
        np.testing.assert_allclose(delayed.state_at(t).p, ordered.state_at(t).p, atol=1e-11)
    ha, hb = delayed.health(), ordered.health()
    for kind in ("gnss", "gnss_velocity", "mag", "attitude"):
        assert ha[kind]["accepted"] == hb[kind]["accepted"] > 0
    # One replay per fix (position and velocity together) over its 0.4 s, not two.
    nodes_per_s = filter_rate or SPEC.imu_rate
    assert 0.25 * nodes_per_s * len(probes) < ha["replayed_steps"] < 0.7 * nodes_per_s * len(probes)
    assert hb["replayed_steps"] < ha["replayed_steps"] / 10


def test_replay_is_lazy_and_runs_once_per_query(run):
    """Measurements arriving between two state queries are fused at once (their outcome is
    known) but the re-propagation to now waits for the query, and runs once for all."""
    est = _started(run)
    t0 = est.state().t
    events = [s for _, s in run.events if s.t > t0]
    for s in events[:1500]:
        est.add(s)
    f = est._filter
    steps = f.replayed_steps
    now = est.state().t
    fix = GnssFix(now - 0.3, run.p[int(round((now - 0.3) * 400))], np.full(3, 0.01), 4, velocity=np.zeros(2) + 3.0,
                  velocity_sigma=0.05)
    late_mag = next(s for s in events[1500:] if type(s).__name__ == "MagSample")
    assert est.add_gnss(fix) in ("accepted", "rejected")
    est.add(replace(late_mag, t=now - 0.1))
    times = [n.t for n in f.nodes]
    at_fix, at_mag = (int(np.searchsorted(times, t, side="right")) - 1 for t in (fix.t, now - 0.1))
    # Only up to the magnetometer's node (and the fix's own node when the fix split an
    # interval between two periodic nodes: a new node, propagated once).
    assert f.replayed_steps - steps - (at_mag - at_fix) in (0, 1) and at_mag - at_fix > 10
    est.state_at(now)
    assert f.replayed_steps - steps - (len(times) - 1 - at_fix) in (0, 1)  # then once to now: each node once
    steps = f.replayed_steps
    est.state_at(now)
    assert f.replayed_steps == steps


def test_zero_delay_is_the_plain_filter(run):
    spec = replace(SPEC, gnss_latency=0.0, mag_latency=0.0)
    est = Estimator(EstimatorConfig())
    for _, s in syn.generate(spec).events:
        est.add(s)
    assert est.health()["replayed_steps"] == 0
    assert est.health()["gnss"]["accepted"] > 30


def test_history_is_bounded_by_time_and_old_data_dropped(run):
    est = Estimator(CONFIG)
    for _, s in run.events:
        est.add(s)
    h = est.health()
    f = est._filter
    assert CONFIG.history_horizon_s == pytest.approx(0.5)
    span = f.nodes[-1].t - f.nodes[0].t
    assert 0.5 <= span < 0.5 + 1.5 / 400 and h["history_nodes"] <= h["history_capacity"]
    now = est.state().t
    old = GnssFix(now - 0.6, np.zeros(3), np.full(3, 0.01), run.events[-1][1].fix_quality
                  if isinstance(run.events[-1][1], GnssFix) else 4)
    before = h["gnss"]["dropped"]
    assert est.add_gnss(old) == "dropped"
    assert est.health()["gnss"]["dropped"] == before + 1
    assert est.state_at(now - 0.6) is None
    assert est.state_at(now - 0.45) is not None
    assert est.add_gnss(replace(old, t=float("nan"))) == "invalid"  # counted, the state untouched
    assert est.health()["gnss"]["invalid"] == h["gnss"]["invalid"] + 1 and np.all(np.isfinite(est.state().p))


@pytest.mark.parametrize("delivered", [1000.0, 248.0])
@pytest.mark.parametrize("filter_rate", [0.0, 100.0])
def test_history_holds_the_delay_at_any_delivered_rate(delivered, filter_rate):
    """An FC delivering 1000 Hz (or PX4 SITL 248 Hz) to an estimator configured for 400:
    every 0.4 s late fix still lands in the history (a node count sized at the configured
    rate dropped 27 of 29 at 1000 Hz)."""
    spec = syn.SyntheticSpec(duration=7.0, imu_rate=delivered, gnss_latency=0.4, gnss_velocity_sigma=0.05, seed=5)
    config = EstimatorConfig(gnss_latency_s=0.4, imu_rate_hz=400.0, filter_rate_hz=filter_rate)
    est = Estimator(config)
    summary = syn.evaluate(est, syn.generate(spec), record_every=max(1, int(delivered // 100))).summary(3.0)
    h = est.health()
    # Only the fixes valid before the alignment instant (0.4 s at 5 Hz: two) miss it.
    assert h["gnss"]["dropped"] <= 2 and h["gnss"]["accepted"] >= 25
    assert h["gnss_velocity"]["accepted"] >= 20
    assert h["history_nodes"] <= 0.5 * (filter_rate or delivered) + 30
    assert summary["position_rmse_m"] < 0.03


def test_down_sampled_filter_matches_the_full_rate_one(run):
    """IMU down-sampling to 100 Hz filter nodes: the same estimate as a node per 400 Hz
    sample to within 2 mm, 0.02 deg and 5 mm/s along the whole run (the increments are
    integrated at the sample rate; only the covariance and the biases are stepped at
    100 Hz), and as accurate against the truth."""
    full, down = _started(run, config=replace(CONFIG, filter_rate_hz=0.0)), _started(run, config=replace(CONFIG, filter_rate_hz=100.0))
    t0 = full.state().t
    diffs = []
    for _, s in run.events:
        if s.t <= t0:
            continue
        full.add(s)
        down.add(s)
        if isinstance(s, ImuSample) and round(s.t * 400) % 40 == 0:
            a, b = full.state_at(s.t), down.state_at(s.t)
            dq = abs(float(np.dot(a.q, b.q)))
            diffs.append((np.linalg.norm(a.p - b.p), 2 * np.degrees(np.arccos(min(dq, 1.0))),
                          np.linalg.norm(a.v - b.v)))
    d = np.max(diffs, axis=0)
    assert d[0] < 0.002 and d[1] < 0.02 and d[2] < 0.005, d
    assert len(down._filter.nodes) < 0.4 * len(full._filter.nodes)
    truth = {float(t): i for i, t in enumerate(run.t)}
    i = truth[full.state().t]
    for est in (full, down):
        assert np.linalg.norm(est.state().p - run.p[i]) < 0.03


def test_compensation_beats_ignoring_the_delay():
    spec = syn.SyntheticSpec(duration=12.0, gnss_latency=0.4, seed=4)
    run = syn.generate(spec)
    good = syn.evaluate(Estimator(EstimatorConfig(gnss_latency_s=0.4)), run).summary(3.0)
    # Uncompensated: fixes stamped with their arrival time, as a naive link would.
    naive_run = syn.SyntheticRun(run.spec, run.t, run.p, run.v, run.q, run.gyro_bias, run.accel_bias,
                                 [(a, replace(s, t=a) if isinstance(s, GnssFix) else s) for a, s in run.events])
    naive = syn.evaluate(Estimator(EstimatorConfig()), naive_run).summary(3.0)
    assert good["position_rmse_m"] < 0.022
    assert good["attitude_rmse_deg"] < 0.6
    assert naive["position_rmse_m"] > 10 * good["position_rmse_m"]


def test_queries_do_not_change_the_estimate(run):
    """The same stream with and without a state query after every sample: the same estimate
    (queries only read; what they cache is dropped when a measurement makes a node, here
    unusable magnetometer samples a sample back, between two 100 Hz nodes)."""
    queried, quiet = _started(run), _started(run)
    t0 = queried.state().t
    imu = [s for _, s in run.events if isinstance(s, ImuSample) and s.t > t0][:800]
    for i, s in enumerate(imu):
        queried.add(s)
        quiet.add(s)
        queried.state()
        queried.state_at(s.t + 0.003)
        if i % 3 == 2:
            bad = MagSample(imu[i - 1].t, np.zeros(3))
            assert queried.add(bad) == quiet.add(bad) == "invalid"
            a, b = queried.state(), quiet.state()
            np.testing.assert_array_equal(a.p, b.p)
            np.testing.assert_array_equal(a.covariance, b.covariance)
