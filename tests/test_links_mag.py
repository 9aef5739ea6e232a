"""Magnetometer line protocol: encode → decode with an axis mapping, noise, gaps, config."""
from __future__ import annotations

import numpy as np
import pytest

from companion.config import ConfigError, build
from links.mag import MagDecoder, MagDecoderConfig, encode_mag_line
from links.nmea import encode_gnss_epoch, encode_sentence


def test_round_trip_with_axis_mapping_scale_and_latency():
    config = MagDecoderConfig(axes=("-y", "x", "-z"), scale=0.01, latency_s=0.015)
    rng = np.random.default_rng(1)
    sensor = rng.normal(0.0, 40.0, (50, 3))  # µT, sensor axes
    decoder = MagDecoder(config)
    samples = []
    for k, m in enumerate(sensor):
        samples += decoder.decode(0.1 * k, encode_mag_line(m, k))
    assert len(samples) == 50
    for k, (s, m) in enumerate(zip(samples, sensor)):
        assert s.t == pytest.approx(0.1 * k - 0.015)
        np.testing.assert_allclose(s.field, 0.01 * np.array([-m[1], m[0], -m[2]]), atol=1e-8)
    assert decoder.counters["samples"] == 50 and decoder.counters["lost_lines"] == 0


def test_frd_mounting_matrix():
    m = MagDecoderConfig(axes=("x", "-y", "-z")).matrix
    np.testing.assert_array_equal(m, np.diag([1.0, -1.0, -1.0]))


@pytest.mark.parametrize("axes", [("x", "x", "z"), ("x", "y", "w"), ("x", "-x", "y")])
def test_axes_must_be_a_signed_permutation(axes):
    with pytest.raises(ValueError, match="axes"):
        MagDecoderConfig(axes=axes)


def test_config_loads_from_a_toml_table():
    config = build(MagDecoderConfig, {"axes": ["x", "-y", "-z"], "scale": 2.0})
    assert config.axes == ("x", "-y", "-z") and config.scale == 2.0
    with pytest.raises(ConfigError, match="axes"):
        build(MagDecoderConfig, {"axes": ["x", "-y", "up"]})
    with pytest.raises(ConfigError, match="axes"):
        build(MagDecoderConfig, {"axes": ["x", "x", "z"]})


def test_split_reads_noise_and_other_sentences():
    decoder = MagDecoder()
    lines = [encode_mag_line(np.array([k, 2.0 * k, -k]), k) for k in range(6)]
    corrupted = bytearray(lines[2])
    corrupted[10] ^= 0x01
    gnss = encode_gnss_epoch(1.7e9, np.array([0.8, 0.1, 5.0]), 4, 12, np.full(3, 0.01), None)
    stream = lines[0] + b"\xb5\x62garbage" + lines[1] + bytes(corrupted) + gnss + lines[3] + lines[5]
    samples = [s for i in range(0, len(stream), 7) for s in decoder.decode(0.0, stream[i : i + 7])]
    assert [s.field[0] for s in samples] == [0.0, 1.0, 3.0, 5.0]
    c = decoder.counters
    assert c["bad_checksum"] == 1 and c["ignored"] == 4 and c["dropped_bytes"] == 9
    assert c["lost_lines"] == 2  # seq 2 (corrupted) and 4 (never sent)


def test_sequence_wraps_without_counting_a_gap():
    decoder = MagDecoder()
    stream = b"".join(encode_mag_line(np.ones(3), seq) for seq in (65534, 65535, 65536, 65537))
    assert len(decoder.decode(0.0, stream)) == 4
    assert decoder.counters["lost_lines"] == 0


def test_malformed_fields_are_counted():
    decoder = MagDecoder()
    bad = [encode_sentence("PCMAG,1,2,3"), encode_sentence("PCMAG,x,1,2,3"), encode_sentence("PCMAG,1,nan,2,3"),
           encode_sentence("PCMAG,70000,1,2,3"), encode_mag_line(np.array([np.inf, 0.0, 0.0]), 3)]
    assert decoder.decode(0.0, b"".join(bad)) == []
    assert decoder.counters["parse_errors"] == 5
