"""Whole-filter behaviour on synthetic flights: accuracy, the 180° roll / 90° pitch case,
consistency (NEES/NIS), gating of a glitch, recovery from a lasting offset, GNSS outage."""
from __future__ import annotations

import math

import numpy as np
import pytest

from estimator import PRESETS, Estimator, EstimatorConfig
from estimator import synthetic as syn


@pytest.fixture(scope="module")
def race():
    """Race-like quadrotor flight (≈ 12 m/s, ≈ 20 m/s², race mode 1 scale) without delay."""
    run = syn.generate(syn.SyntheticSpec(duration=15.0, amplitude=(6.0, 4.0, 1.0), seed=0))
    est = Estimator(EstimatorConfig())
    return est, syn.evaluate(est, run)


def test_race_accuracy_without_delay(race):
    _, err = race
    s = err.summary(after=3.0)
    assert s["position_rmse_m"] <= 0.010
    assert s["attitude_rmse_deg"] <= 0.5
    assert s["roll_pitch_yaw_rmse_deg"][2] <= 0.8


def test_consistency_nees_and_nis(race):
    est, err = race
    k = err.t >= 3.0
    assert 9 / 2 < np.mean(err.nees[k]) < 9 * 2  # 9-dof [δp, δθ, δv]
    # Per block: errors mostly inside their 3-σ.
    assert np.mean(np.abs(err.position[k]) < 3 * err.sigma[k, 0:3]) > 0.97
    assert np.mean(np.abs(err.attitude[k]) < 3 * err.sigma[k, 3:6]) > 0.97
    h = est.health()
    assert 0.6 < h["gnss"]["nis_mean_per_dof"] < 1.6
    assert h["gnss"]["rejected"] == 0 and h["mag"]["rejected"] <= 1


def test_180_roll_and_pitch_through_90_without_cross_coupling():
    """The thesis' trajectory-2 failure: rotations about one axis leaked into the others.
    Here a 180° roll and pitch through ±100°, in place and in flight, keep the heading and
    tilt errors (world-frame, no Euler singularity involved) at the sensor level: in place
    heading comes from the magnetometer alone and stays inside its own σ bound."""
    for amplitude, heading_rms in (((0.0, 0.0, 0.0), 3.5), ((3.0, 2.0, 0.5), 0.5)):
        spec = syn.SyntheticSpec(duration=14.0, attitude="acrobatic", amplitude=amplitude, seed=1)
        run = syn.generate(spec)
        err = syn.evaluate(Estimator(EstimatorConfig()), run)
        k = err.t >= 3.0
        euler = np.degrees(syn.quat.to_euler(run.q))
        assert np.ptp(euler[:, 0]) > 300 and np.max(np.abs(euler[:, 1])) > 89.5  # the case happened
        heading, tilt = err.attitude[k, 2], np.degrees(err.attitude[k, :2])
        assert np.degrees(np.sqrt(np.mean(heading ** 2))) < heading_rms
        assert np.all(np.abs(heading) < 4 * err.sigma[k, 5])
        assert np.sqrt(np.mean(tilt ** 2)) < 0.4 and np.max(np.abs(tilt)) < 1.0
        assert np.sqrt(np.mean(err.position[k] ** 2)) < 0.015


def test_gnss_glitch_is_rejected_and_counted():
    spec = syn.SyntheticSpec(duration=10.0, seed=2, gnss_glitches=((7.0, (5.0, 0.0, 0.0)),))
    est = Estimator(EstimatorConfig())
    err = syn.evaluate(est, syn.generate(spec))
    h = est.health()["gnss"]
    assert h["rejected"] == 1 and h["recovered"] == 0
    near = (err.t > 6.9) & (err.t < 8.0)
    assert np.max(np.abs(err.position[near])) < 0.03


def test_recovery_after_sustained_offset():
    """A 3 m datum jump that stays: rejected at first, then taken after the recovery rule."""
    spec = syn.SyntheticSpec(duration=14.0, seed=3, gnss_offset_after=(7.0, (3.0, 0.0, 0.0)))
    est = Estimator(EstimatorConfig(recovery_rejections=10, recovery_time_s=2.0))
    err = syn.evaluate(est, syn.generate(spec))
    h = est.health()["gnss"]
    assert h["recovered"] >= 1 and 5 <= h["rejected"] <= 40
    late = err.t > 11.0
    offset_err = err.position[late] + np.array([3.0, 0.0, 0.0])  # estimate follows the new datum
    assert np.max(np.abs(offset_err)) < 0.05


def test_gnss_outage_grows_covariance_stays_bounded_and_recovers():
    spec = syn.SyntheticSpec(duration=16.0, seed=4, amplitude=(6.0, 4.0, 1.0), gnss_outage=(8.0, 10.0))
    est = Estimator(EstimatorConfig())
    err = syn.evaluate(est, syn.generate(spec))
    sig = np.linalg.norm(err.sigma[:, 0:3], axis=1)
    before = sig[np.searchsorted(err.t, 7.9)]
    during = sig[np.searchsorted(err.t, 9.9)]
    assert during > 5 * before
    out = (err.t > 8.0) & (err.t < 10.2)
    e = np.linalg.norm(err.position[out], axis=1)
    assert np.max(e) < 1.0 and np.all(e < 4 * sig[out] + 0.01)
    after = err.t > 12.0
    assert np.sqrt(np.mean(err.position[after] ** 2)) < 0.015
    assert np.linalg.norm(err.sigma[-1, 0:3]) < 2 * before


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_run(name):
    run = syn.generate(syn.SyntheticSpec(duration=5.0, seed=5))
    s = syn.evaluate(Estimator(EstimatorConfig(preset=name)), run).summary(3.0)
    assert math.isfinite(s["position_rmse_m"]) and s["position_rmse_m"] < 0.2
