"""calibrate-mag over a recording: the magnetometer lines of a recorded calibration dance
(mounted FRD, hard and soft iron) decode with the recorded axis mapping and fit back to
the distortion, in the body frame the estimator uses."""
import dataclasses
import json
from types import SimpleNamespace

import numpy as np

from companion.experiments import run_calibrate_mag
from companion.recording import Recorder
from companion.service import load_service_settings
from links import Chunk, MagDecoderConfig, encode_mag_line
from sitl import MagConfig, calibration_dance

HARD = np.array([0.3, -0.2, 0.15])
SOFT = np.array([[1.1, 0.05, 0.0], [0.05, 0.9, 0.0], [0.0, 0.0, 1.0]])


def test_calibration_from_a_recorded_dance(tmp_path):
    axes = ("x", "-y", "-z")
    _, table = load_service_settings(overrides=[f'links.mag.decoder.axes={json.dumps(list(axes))}'])
    mag = dataclasses.replace(MagConfig(), hard_iron=HARD, soft_iron=SOFT, noise=0.01)
    samples = calibration_dance(mag, seed=1, duration_s=120.0)
    body_to_sensor = MagDecoderConfig(axes=axes).matrix.T
    path = tmp_path / "dance.mcap"
    with Recorder(path, {"config": table}) as rec:
        for k, s in enumerate(samples):
            line = encode_mag_line(body_to_sensor @ s.field, k)
            rec.chunk(Chunk("mag", 10.0 + s.t, line))
    args = SimpleNamespace(simulate=False, recording=path, min_coverage=0.8)
    result, toml = run_calibrate_mag(args)
    assert result["mag_samples"] == len(samples)
    assert result["mag_coverage"] >= 0.8
    # The fit's calibrated = M (raw - offset) undoes raw = S m + h: offset = h, M S ∝ a rotation-free identity.
    np.testing.assert_allclose(result["mag_offset"], HARD, atol=0.01)
    ms = np.array(result["mag_matrix"]) @ SOFT
    np.testing.assert_allclose(ms / np.cbrt(np.linalg.det(ms)), np.eye(3), atol=0.02)
    assert "[estimator.mag_calibration]" in toml
