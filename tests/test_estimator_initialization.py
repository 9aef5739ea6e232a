"""In-motion initialisation: no call, no rest; the heading from GNSS + IMU; rest refused
while GNSS says the vehicle moves; what alignment waits for is in health()."""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from estimator import Estimator, EstimatorConfig, FixQuality, GnssFix, ImuSample
from estimator import quaternion as quat
from estimator import synthetic as syn
from estimator.ekf import GRAVITY

SPEC = syn.SyntheticSpec(duration=12.0, seed=5)


@pytest.fixture(scope="module")
def run():
    return syn.generate(SPEC)


def _config(run, **kw):
    return EstimatorConfig(mag_declination_rad=run.spec.declination, **kw)


def _feed_from(run, est, t_start, until=math.inf):
    """Feed the stream from ``t_start`` (in flight); returns the first fix time fed and the
    arrival time at which the estimator was aligned."""
    first_fix, last_fix, aligned_at = None, None, None
    for arrival, s in run.events:
        if s.t < t_start or arrival > until:
            continue
        est.add(s)
        if isinstance(s, GnssFix):
            first_fix = s.t if first_fix is None else first_fix
            last_fix = s.t
        if aligned_at is None and est.aligned:
            aligned_at = arrival
    return first_fix, last_fix, aligned_at


def _truth_at(run, t):
    i = int(np.argmin(np.abs(run.t - t)))
    return run.p[i], run.v[i], run.q[i]


@pytest.mark.parametrize("latency, velocity", [(0.0, False), (0.4, False), (0.0, True)])
def test_starts_in_flight_without_a_call(run, latency, velocity):
    """Fed from t = 4 s (2 m/s and more, turning): initialised within 3 s of the first fix
    with the heading within 3 deg, by the motion fit (with the receiver's velocity where
    the fixes carry one), and then tracking."""
    r = run if not (latency or velocity) else syn.generate(syn.SyntheticSpec(
        duration=12.0, seed=5, gnss_latency=latency, gnss_velocity_sigma=0.05 if velocity else None))
    est = Estimator(_config(r, gnss_latency_s=latency))
    first_fix, last_fix, aligned_at = _feed_from(r, est, 4.0, until=4.0 + 3.0 + latency)
    assert aligned_at is not None and aligned_at - first_fix <= 3.0 + latency
    h = est.health()
    assert h["alignment"]["mode"] == "motion" and h["alignment"]["waiting_for"] is None
    s = est.state_at(last_fix)  # where the newest fix constrains it (not 0.4 s ahead)
    p, v, q = _truth_at(r, s.t)
    assert abs(quat.log(quat.multiply(q, quat.conjugate(s.q)))[2]) < math.radians(3.0)
    assert np.linalg.norm(s.v - v) < 0.2 and np.linalg.norm(s.p - p) < 0.05
    # The covariance is honest about the start: the heading error is within 3 sigma.
    assert abs(quat.log(quat.multiply(q, quat.conjugate(s.q)))[2]) < 3 * s.heading_sigma + 1e-3
    for arrival, m in r.events:  # and the filter goes on from there without rejecting fixes
        if arrival > 4.0 + 3.0 + latency:
            est.add(m)
    s = est.state()
    p, _, _ = _truth_at(r, s.t)
    assert np.linalg.norm(s.p - p) < 0.03
    assert est.health()["gnss"]["rejected"] == 0 and not est.health()["diverged"]


def _still_imu(t):
    return ImuSample(t, np.zeros(3), np.array([0.0, 0.0, GRAVITY]))


def test_rest_refused_while_gnss_moves_and_health_says_why(caplog):
    """A perfectly still-looking IMU (constant velocity, level, no turn) while the fixes
    move at 3 m/s: rest alignment would start with v = 0 and is refused; the motion fit
    cannot see the heading without acceleration and waits, saying so."""
    caplog.set_level(logging.INFO, logger="estimator")
    est = Estimator(EstimatorConfig(use_mag=False))
    for k in range(1, 1200):
        t = k / 400.0
        est.add_imu(_still_imu(t))
        if k % 80 == 0:
            est.add_gnss(GnssFix(t, np.array([3.0 * t, 0.0, 1.0]), np.full(3, 0.01), FixQuality.RTK_FIXED))
    assert not est.aligned
    waiting = est.health()["alignment"]["waiting_for"]
    assert "rest refused" in waiting and "heading not observable" in waiting
    # The log says it too, on each change of reason, not on each of the 14 fixes.
    logged = [r.getMessage() for r in caplog.records if r.name == "estimator"]
    assert any("rest refused" in m and "heading not observable" in m for m in logged) and len(logged) <= 6


def test_rest_alignment_still_works_when_gnss_is_still():
    est = Estimator(EstimatorConfig(use_mag=False))
    for k in range(1, 600):
        t = k / 400.0
        est.add_imu(_still_imu(t))
        if k % 80 == 0:
            est.add_gnss(GnssFix(t, np.array([0.0, 0.0, 1.0]), np.full(3, 0.01), FixQuality.RTK_FIXED))
    assert est.aligned and est.health()["alignment"]["mode"] == "rest"
