"""Magnetometer calibration from the simulated dance: coverage, fit, CLI and its TOML."""
import json

import numpy as np

from companion.cli import main
from companion.experiments import load_settings
from estimator import MagCalibration, fit_ellipsoid
from estimator import quaternion as quat
from estimator.magcal import coverage
from sitl import MagConfig, calibration_dance, heading_errors
from sitl.scenarios import dance_attitudes

DISTORTED = MagConfig(hard_iron=(0.3, -0.2, 0.15), soft_iron=((1.15, 0.08, 0.0), (0.08, 0.9, 0.05), (0.0, 0.05, 1.05)))
NOISE = ["--noise", "mag.hard_iron=[0.3,-0.2,0.15]", "--noise", "mag.soft_iron=[[1.15,0.08,0.0],[0.08,0.9,0.05],[0.0,0.05,1.05]]"]


def test_dance_turns_the_field_through_the_whole_sphere():
    t = np.linspace(0.0, 60.0, 2000)
    body = quat.rotate_inverse(dance_attitudes(t), np.broadcast_to(MagConfig().earth_field, (len(t), 3)))
    assert coverage(body / np.linalg.norm(body, axis=1, keepdims=True)) == 1.0
    assert np.min(body, axis=0).max() < -0.9 and np.max(body, axis=0).min() > 0.9  # every axis both ways


def test_fit_on_the_dance_removes_the_heading_error():
    samples = calibration_dance(DISTORTED, seed=2, duration_s=120.0)
    cal = fit_ellipsoid(np.array([s.field for s in samples]), min_coverage=0.9)
    np.testing.assert_allclose(cal.offset, DISTORTED.hard_iron, atol=0.03)
    raw_rms = np.degrees(np.sqrt(np.mean(heading_errors(DISTORTED, MagCalibration()) ** 2)))
    cal_rms = np.degrees(np.sqrt(np.mean(heading_errors(DISTORTED, cal) ** 2)))
    assert raw_rms > 20.0 and cal_rms < 2.0


def test_cli_writes_a_calibration_the_config_loads(tmp_path, capsys):
    out = tmp_path / "mag.toml"
    assert main(["calibrate-mag", "--simulate", "--duration", "60", "--json", "--out", str(out), *NOISE]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["mag_heading_rmse_deg_calibrated"] < 0.2 * result["mag_heading_rmse_deg_uncalibrated"]
    cal = load_settings([out]).estimator.mag_calibration
    assert cal.fitted
    np.testing.assert_allclose(cal.offset, result["mag_offset"], rtol=1e-6)
    np.testing.assert_allclose(cal.matrix, result["mag_matrix"], rtol=1e-6)


def test_cli_without_input_is_refused(capsys):
    assert main(["calibrate-mag"]) == 2
    assert "--simulate" in capsys.readouterr().err
