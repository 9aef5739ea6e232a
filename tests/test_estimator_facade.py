"""The Estimator façade: alignment, state_at, thread safety, config metadata, benchmark."""
from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import pytest

import estimator
from estimator import AlignmentConfig, Estimator, EstimatorConfig, NoiseParams
from estimator import quaternion as quat
from estimator import synthetic as syn
from estimator.measurements import ImuSample, NavState


@pytest.fixture(scope="module")
def run():
    return syn.generate(syn.SyntheticSpec(duration=4.0, seed=7, lever_arm=(0.05, 0.0, 0.1)))


def _config(run):
    return EstimatorConfig(lever_arm_m=run.spec.lever_arm, mag_declination_rad=run.spec.declination)


def test_alignment_from_rest_data(run):
    est = Estimator(_config(run))
    assert not est.aligned and est.state() is None and est.state_at(0.5) is None
    for _, s in run.events:
        est.add(s)
        if est.aligned:
            break
    s = est.state()
    assert s.t <= 1.0  # aligned during the rest phase
    i = int(round(s.t * 400))
    assert np.linalg.norm(s.p - run.p[i]) < 0.05
    tilt_heading = quat.log(quat.multiply(run.q[i], quat.conjugate(s.q)))
    assert np.degrees(np.linalg.norm(tilt_heading[:2])) < 1.0
    assert abs(tilt_heading[2]) < 3 * math.sqrt(s.covariance[5, 5])
    np.testing.assert_allclose(s.gyro_bias, run.gyro_bias, atol=math.radians(0.4))


def test_state_at_interpolates_and_extrapolates(run):
    est = Estimator(_config(run))
    for _, s in run.events:
        est.add(s)
    now = est.state()
    a, b = est.state_at(now.t - 0.0025), est.state_at(now.t - 0.00125)
    mid_truth = run.p[-1] - run.v[-1] * 0.00125
    assert np.linalg.norm(b.p - mid_truth) < 0.03
    # Half a step propagated from the node before (the newest node also holds a fix).
    assert np.linalg.norm(b.p - (a.p + a.v * 0.00125)) < 1e-4
    ahead = est.state_at(now.t + 0.01)
    np.testing.assert_allclose(ahead.p, now.p + now.v * 0.01, atol=3e-3)  # + a dt²/2 ≤ 2 mm
    assert est.state_at(now.t).t == now.t


def test_thread_safe_concurrent_readers(run):
    reference = Estimator(_config(run))
    for _, s in run.events:
        reference.add(s)
    est = Estimator(_config(run))
    errors, done = [], threading.Event()

    def reader():
        try:
            while not done.is_set():
                s = est.state()
                est.health()
                if s is not None:
                    est.state_at(s.t - 0.01)
        except Exception as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=reader) for _ in range(2)]
    for t in threads:
        t.start()
    for _, s in run.events:
        est.add(s)
    done.set()
    for t in threads:
        t.join()
    assert not errors
    np.testing.assert_array_equal(est.state().p, reference.state().p)


def test_initialize_from_known_state(run):
    est = Estimator(_config(run))
    imu = next(s for _, s in run.events if isinstance(s, ImuSample))
    with pytest.raises(ValueError):
        est.initialize(NavState(0.0, np.zeros(3), np.zeros(3), quat.IDENTITY), imu)
    est.initialize(NavState(0.0, np.zeros(3), np.zeros(3), quat.IDENTITY, covariance=np.eye(15) * 1e-4), imu)
    assert est.aligned and est.state().t == 0.0


@pytest.mark.parametrize("cls", [EstimatorConfig, NoiseParams, AlignmentConfig])
def test_config_fields_declare_ranges_containing_defaults(cls):
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else None
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            lo, hi = f.metadata["range"]
            assert lo <= default <= hi, f.name


def test_unknown_preset_is_named():
    with pytest.raises(ValueError, match="thesis_table10"):
        Estimator(EstimatorConfig(preset="nope"))


def test_benchmark_reports_the_keys():
    r = estimator.benchmark(seconds=3.0, delay=0.4)
    assert set(r) >= {"ekf_realtime_factor", "ekf_us_per_imu", "ekf_us_per_delayed_update"}
    assert r["ekf_realtime_factor"] > 0 and r["ekf_us_per_delayed_update"] > r["ekf_us_per_imu"]


def test_add_dispatches_on_type_and_refuses_anything_else():
    est = Estimator()
    with pytest.raises(TypeError, match="not a measurement"):
        est.add(object())
