"""Delay compensation: a delayed, out-of-order stream gives exactly the filter that was fed
in validity order; the history is bounded and too-old data are dropped and counted."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from estimator import Estimator, EstimatorConfig
from estimator import synthetic as syn
from estimator.measurements import GnssFix, ImuSample, NavState

SPEC = syn.SyntheticSpec(duration=8.0, gnss_latency=0.4, mag_latency=0.15, gnss_velocity_sigma=0.05, seed=3)
CONFIG = EstimatorConfig(gnss_latency_s=0.4, mag_latency_s=0.15, attitude_interval_s=0.05)


@pytest.fixture(scope="module")
def run():
    return syn.generate(SPEC)


def _validity_order(events):
    """The same samples sorted by time of validity (IMU first at equal times, otherwise in
    arrival order) — what a filter without any sensor latency would have seen."""
    keyed = [(s.t, not isinstance(s, ImuSample), i, s) for i, (_, s) in enumerate(events)]
    return [s for *_, s in sorted(keyed, key=lambda k: k[:3])]


def _started(run, t0=0.8) -> Estimator:
    """An estimator initialised from the truth at ``t0`` (so both filters under comparison
    start identically; alignment itself sees data in arrival order)."""
    i = int(round(t0 * run.spec.imu_rate))
    imu = next(s for _, s in run.events if isinstance(s, ImuSample) and s.t == run.t[i])
    P0 = np.diag([1e-4] * 3 + [1e-4] * 3 + [1e-2] * 3 + [1e-5] * 3 + [1e-2] * 3)
    est = Estimator(CONFIG)
    est.initialize(NavState(run.t[i], run.p[i], run.v[i], run.q[i], covariance=P0), imu)
    return est


def test_delayed_fusion_equals_fusion_in_validity_order(run):
    delayed, ordered = _started(run), _started(run)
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
    assert ha["replayed_steps"] > 100 * len(probes) and hb["replayed_steps"] < ha["replayed_steps"] / 10


def test_zero_delay_is_the_plain_filter(run):
    spec = replace(SPEC, gnss_latency=0.0, mag_latency=0.0)
    est = Estimator(EstimatorConfig())
    for _, s in syn.generate(spec).events:
        est.add(s)
    assert est.health()["replayed_steps"] == 0
    assert est.health()["gnss"]["accepted"] > 30


def test_history_is_bounded_and_old_data_dropped(run):
    est = Estimator(CONFIG)
    assert CONFIG.history_capacity == int(np.ceil((0.4 + 0.1) * 400)) + 1
    for _, s in run.events:
        est.add(s)
    h = est.health()
    assert h["history_nodes"] == h["history_capacity"] == CONFIG.history_capacity
    now = est.state().t
    old = GnssFix(now - 0.6, np.zeros(3), np.full(3, 0.01), run.events[-1][1].fix_quality
                  if isinstance(run.events[-1][1], GnssFix) else 4)
    before = h["gnss"]["dropped"]
    assert est.add_gnss(old) == "dropped"
    assert est.health()["gnss"]["dropped"] == before + 1
    assert est.state_at(now - 0.6) is None
    assert est.state_at(now - 0.45) is not None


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
