"""Noise that fits the sensor: the IMU's white noise measured from its stream, the process
noise matched to the GNSS NIS, divergence seen in the NIS; and the aid-source status that
failsafes read (EKF2-style: innovation, variance, test ratio, fused, time of last fusion)."""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from estimator import (AdaptationConfig, ErrorBlock, Estimator, EstimatorConfig, FixQuality, GnssFix, ImuSample,
                       NavState, NoiseParams, error_covariance)
from estimator import quaternion as quat
from estimator import synthetic as syn
from estimator.adaptation import ImuNoiseMonitor, NoiseAdapter
from estimator.ekf import BA, BG, P_, TH, V

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("rate, gyro_sigma, accel_sigma", [(400.0, 0.0175, 0.1), (120.0, 0.07, 2.0)])
def test_monitor_measures_white_noise_under_motion(rate, gyro_sigma, accel_sigma):
    """Per-sample σ from second differences, on top of a manoeuvre (a 2 Hz, 5 m/s² swing):
    the density σ/√rate comes out within 10 %."""
    rng = np.random.default_rng(1)
    mon = ImuNoiseMonitor(time_constant=2.0)
    for k in range(int(10 * rate)):
        t = k / rate
        motion = np.array([0.5 * math.sin(2 * math.pi * 2 * t)] * 3 + [5.0 * math.sin(2 * math.pi * 2 * t)] * 3)
        noise = np.r_[rng.normal(0, gyro_sigma, 3), rng.normal(0, accel_sigma, 3)]
        mon.add(t, tuple((motion + noise).tolist()))
    g, a = mon.densities()
    assert g == pytest.approx(gyro_sigma / math.sqrt(rate), rel=0.1)
    assert a == pytest.approx(accel_sigma / math.sqrt(rate), rel=0.1)


def test_adapter_matches_the_nis_and_flags_divergence():
    """Each over-gate innovation raises the process noise by the clipped step only (a glitch
    is not a reason for more), a run of them is divergence; too-small ones lower it to the
    bound."""
    thr = 21.1  # chi2(3) at 0.9999
    glitchy = NoiseAdapter(AdaptationConfig())
    for nis in (1000.0, 3.0, 3.0, 1000.0, 3.0, 3.0):
        glitchy.update(nis, 3, thr)
    assert glitchy.scale == pytest.approx(math.exp(2 * 0.1 * (thr / 3 - 1)), rel=1e-9) and not glitchy.diverged
    up = NoiseAdapter(AdaptationConfig())
    for _ in range(10):
        up.update(1000.0, 3, thr)
    assert up.scale == pytest.approx(math.exp(10 * 0.1 * (thr / 3 - 1)), rel=1e-9) and up.diverged
    down = NoiseAdapter(AdaptationConfig())
    for _ in range(200):
        down.update(0.3, 3, thr)
    assert down.scale == pytest.approx(AdaptationConfig().min_scale) and not down.diverged
    off = NoiseAdapter(AdaptationConfig(enabled=False))
    off.update(1000.0, 3, thr)
    assert off.scale == 1.0


def test_a_noisier_imu_than_configured_does_not_diverge():
    """The synthetic flight with an IMU 20x noisier (accel) and 10x (gyro) than the default
    densities, as a vibrating airframe: the filter measures it, stays consistent and
    rejects no good fix."""
    spec = syn.SyntheticSpec(duration=10.0, seed=2, accel_sigma=2.0, gyro_sigma=math.radians(10.0))
    run = syn.generate(spec)
    est = Estimator(EstimatorConfig(mag_declination_rad=spec.declination))
    errs = []
    for _, s in run.events:
        est.add(s)
        if isinstance(s, GnssFix) and est.aligned and s.t > 4.0:
            i = int(round(s.t * spec.imu_rate))
            errs.append(np.linalg.norm(est.state_at(s.t).p - run.p[i]))
    h = est.health()
    assert h["gnss"]["rejected"] == 0 and h["gnss"]["recovered"] == 0 and not h["diverged"]
    assert h["adaptation"]["accel_noise"] == pytest.approx(2.0 / 20.0, rel=0.2)
    assert 0.3 < h["gnss"]["nis_mean_per_dof"] < 2.0
    assert max(errs) < 0.05


def _aligned(spec=None):
    spec = spec or syn.SyntheticSpec(duration=4.0, seed=3)
    run = syn.generate(spec)
    est = Estimator(EstimatorConfig(mag_declination_rad=spec.declination))
    return run, est


def test_aid_sources_report_fusion_and_rejection():
    run, est = _aligned(syn.SyntheticSpec(duration=4.0, seed=3, gnss_glitches=((3.0, (3.0, 0.0, 0.0)),)))
    seen = {}
    for _, s in run.events:
        est.add(s)
        if isinstance(s, GnssFix) and est.aligned:
            seen[s.t] = est.health()["aid_sources"]["gnss_pos"]
    glitch = seen[min(seen, key=lambda t: abs(t - 3.0))]
    assert not glitch["fused"] and glitch["test_ratio"] > 1.0 and glitch["result"] == "rejected"
    assert glitch["time_last_fuse"] < glitch["time_last_measurement"]
    last_t = max(seen)
    last = seen[last_t]
    assert last["fused"] and last["time_last_fuse"] == last_t and 0.0 <= last["test_ratio"] < 1.0
    assert len(last["innovation"]) == 3 and all(v > 0 for v in last["innovation_variance"])
    assert set(est.health()["aid_sources"]) == {"gnss_pos", "gnss_vel", "mag_heading", "fc_tilt"}


def test_fix_ahead_of_the_imu_is_held_until_it_catches_up():
    run, est = _aligned()
    imus = [s for _, s in run.events if isinstance(s, ImuSample)]
    for _, s in run.events:
        if s.t > 3.0:
            break
        est.add(s)
    newest = est.state().t
    accepted = est.health()["gnss"]["accepted"]
    i = int(round(newest * run.spec.imu_rate))
    t_fix = newest + 0.3 / run.spec.imu_rate
    fix = GnssFix(t_fix, run.p[i] + run.v[i] * (t_fix - newest), np.full(3, 0.01), FixQuality.RTK_FIXED)
    assert est.add_gnss(fix) == "held"
    assert est.health()["gnss"]["accepted"] == accepted and est.health()["gnss_held"] == 1
    # Asked for a state past the newest sample, the held fix is in the answer already.
    assert est.state_at(t_fix).covariance[0, 0] < est.state().covariance[0, 0]
    est.add_imu(next(s for s in imus if s.t > t_fix))
    assert est.health()["gnss"]["accepted"] == accepted + 1 and est.health()["gnss_held"] == 0


def test_covariance_blocks_are_named():
    P = error_covariance(position=0.01, attitude=0.02, velocity=0.1, gyro_bias=1e-3, accel_bias=0.05)
    assert (ErrorBlock.POSITION, ErrorBlock.ATTITUDE, ErrorBlock.VELOCITY, ErrorBlock.GYRO_BIAS,
            ErrorBlock.ACCEL_BIAS) == (P_, TH, V, BG, BA)
    assert P[ErrorBlock.VELOCITY, ErrorBlock.VELOCITY][0, 0] == pytest.approx(0.01)
    est = Estimator()
    imu = ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, 9.80665]))
    with pytest.raises(ValueError, match="15"):
        est.initialize(NavState(0.0, np.zeros(3), np.zeros(3), quat.IDENTITY, covariance=np.eye(9)), imu)
    est.initialize(NavState(0.0, np.zeros(3), np.zeros(3), quat.IDENTITY, covariance=P), imu)
    np.testing.assert_allclose(est.state().covariance, P)


def test_one_default_declination():
    toml = tomllib.loads((ROOT / "config" / "estimator.toml").read_text())["estimator"]
    assert EstimatorConfig().mag_declination_rad == pytest.approx(toml["mag_declination_rad"], abs=1e-15)


def test_noise_defaults_cover_a_flying_imu():
    """Bias walks of a consumer MEMS IMU in flight, not of a datasheet at rest."""
    n = NoiseParams()
    assert n.gyro_bias_walk >= 1e-3 and n.accel_bias_walk >= 3e-3
