"""NMEA framing over real receiver captures, GNSS decoding, and the simulator's encoder."""
from __future__ import annotations

import datetime as dt
import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from estimator import FixQuality, LocalFrame
from links.nmea import (
    GnssDecoder, GnssDecoderConfig, NmeaFramer, encode_gnss_epoch, encode_sentence, nmea_checksum, sentence_type,
)

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "nmea"
F9P = "gpsd_ublox-zed-f9p-nmea.log"
F9R = "gpsd_ublox-zed-f9r.log"
TRIMBLE = "gpsd_nmea-rtk.log"
MIXED2 = "pyubx2_pygpsdata-MIXED2.log"


def capture(name: str) -> bytes:
    path = REAL / name
    if not path.exists():
        pytest.skip(f"real capture {path} not available")
    return path.read_bytes()


def frame_all(data: bytes) -> tuple[list[str], dict[str, int]]:
    framer = NmeaFramer()
    return framer.feed(data), framer.counters


def chunks(data: bytes, rng: np.random.Generator, max_size: int) -> list[bytes]:
    cuts = np.cumsum(rng.integers(1, max_size + 1, size=len(data)))
    cuts = cuts[cuts < len(data)]
    return [data[a:b] for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(data)])]


def gpsd_tpv(name: str) -> dict[str, dict]:
    """gpsd's expected TPV records by time (the last, most complete one per time)."""
    path = REAL / f"{name}.chk"
    if not path.exists():
        pytest.skip(f"{path} not available")
    out = {}
    for line in path.read_text().splitlines():
        if line.startswith('{"class":"TPV"') and '"time"' in line:
            rec = json.loads(line)
            out[rec["time"]] = rec
    return out


def iso(utc: float) -> str:
    return dt.datetime.fromtimestamp(utc, dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


# --- checksum and encoding -----------------------------------------------------------

def test_checksum_matches_a_real_receiver_sentence():
    body = "GNGGA,003956.00,4552.65403,S,17030.00668,E,1,12,0.64,14.2,M,1.8,M,,"
    assert nmea_checksum(body) == "56"
    assert encode_sentence(body) == f"${body}*56\r\n".encode()
    assert sentence_type("$GNGGA,1*00") == "GGA" and sentence_type("$PUBX,00,1*00") == "PUBX"


# --- framer over real captures -------------------------------------------------------

def test_f9p_capture_counts():
    sentences, c = frame_all(capture(F9P))
    assert c["sentences"] == 1015 and len(sentences) == 1015
    assert c["bad_checksum"] == 0 and c["too_long"] == 0
    assert Counter(map(sentence_type, sentences)) == {
        "GSV": 696, "GSA": 116, "RMC": 29, "VTG": 29, "GGA": 29, "GLL": 29, "GST": 29, "ZDA": 29, "GBS": 29,
    }
    assert {s[1:3] for s in sentences if sentence_type(s) == "GGA"} == {"GN"}


def test_f9r_sentences_survive_ubx_and_rtcm3_binary():
    data = capture(F9R)
    sentences, c = frame_all(data)
    assert c["sentences"] == 871 and c["bad_checksum"] == 0
    assert Counter(map(sentence_type, sentences)) == {
        "GSV": 541, "GSA": 150, "RMC": 30, "VTG": 30, "GGA": 30, "GST": 30, "ZDA": 30, "GBS": 30,
    }
    # The binary frames are there and were dropped, not mis-framed.
    assert data.count(b"\xb5\x62") >= 277 and c["dropped_bytes"] > 100_000
    assert all(s.split(",")[6] == "5" for s in sentences if sentence_type(s) == "GGA")
    assert all(s.split(",")[12] == "F" for s in sentences if sentence_type(s) == "RMC")
    fixes = GnssDecoder().decode(0.0, data)
    assert len(fixes) == 30 and {f.fix_quality for f in fixes} == {FixQuality.RTK_FLOAT}
    # GST of the first epoch: $GNGST,231408.00,32,0.19,0.12,97,0.049,0.078,0.088
    np.testing.assert_allclose(fixes[0].sigma, [0.078, 0.049, 0.088])


def test_trimble_rtk_transitions_and_talker_change():
    data = capture(TRIMBLE)
    sentences, c = frame_all(data)
    assert c["sentences"] == 244 and c["bad_checksum"] == 0
    gga = [s for s in sentences if sentence_type(s) == "GGA"]
    assert Counter(s.split(",")[6] for s in gga) == {"2": 104, "4": 18}
    assert Counter(s[1:3] for s in gga) == {"GN": 50, "GP": 72}
    fixes = GnssDecoder().decode(0.0, data)
    assert Counter(f.fix_quality for f in fixes) == {FixQuality.DGPS: 104, FixQuality.RTK_FIXED: 18}
    # No GST: σ = HDOP × the nominal σ of the quality (HDOP 0.7 at RTK fixed).
    rtk = [f for f in fixes if f.fix_quality == FixQuality.RTK_FIXED]
    np.testing.assert_allclose(rtk[-1].sigma, [0.7 * 0.015, 0.7 * 0.015, 0.7 * 0.03])
    assert all(f.velocity is not None for f in fixes)


def test_mixed2_standard_and_pubx_sentences():
    sentences, c = frame_all(capture(MIXED2))
    types = Counter(map(sentence_type, sentences))
    assert c["bad_checksum"] == 0
    assert types.pop("PUBX") == 3 and sum(types.values()) == 25
    assert sorted(s.split(",")[1] for s in sentences if s.startswith("$PUBX")) == ["00", "03", "04"]


def next_epoch_gga(utc: str) -> bytes:
    """A GGA of a later epoch: closes the single epoch of MIXED2."""
    return encode_sentence(f"GNGGA,{utc},5327.03976,N,00214.41006,W,1,04,4.39,23.0,M,48.5,M,,")


def test_mixed2_sigma_from_gst_else_pubx00():
    data = capture(MIXED2) + next_epoch_gga("090803.00")
    (fix,) = GnssDecoder().decode(0.0, data)
    # $GNGST,090802.00,29,116,32,160,44,20,31: σlat 44, σlon 20, σalt 31.
    np.testing.assert_allclose(fix.sigma, [20.0, 44.0, 31.0])
    assert fix.satellites == 4 and fix.fix_quality == FixQuality.SINGLE
    np.testing.assert_allclose(fix.lla[2], 23.0 + 48.5)
    without_gst = re.sub(rb"\$GNGST[^\r\n]*\r\n", b"", data)
    (fix,) = GnssDecoder().decode(0.0, without_gst)
    # $PUBX,00: hAcc 49 m, vAcc 31 m.
    np.testing.assert_allclose(fix.sigma, [49.0 / math.sqrt(2.0), 49.0 / math.sqrt(2.0), 31.0])


# --- decoder against gpsd's expected output -------------------------------------------

def test_f9p_fixes_match_gpsd():
    fixes = GnssDecoder().decode(0.0, capture(F9P))
    tpv = gpsd_tpv(F9P)
    assert len(fixes) == 29
    assert all(f.lla[0] < 0.0 for f in fixes)  # Dunedin: south
    matched = 0
    for f in fixes:
        rec = tpv.get(iso(f.utc_time))
        if rec is None or "altHAE" not in rec:
            continue
        matched += 1
        assert math.degrees(f.lla[0]) == pytest.approx(rec["lat"], abs=1e-9)
        assert math.degrees(f.lla[1]) == pytest.approx(rec["lon"], abs=1e-9)
        assert f.lla[2] == pytest.approx(rec["altHAE"], abs=1e-4)
    assert matched >= 25
    # GST 003956.00: σlat 2.3, σlon 3.5, σalt 4.0 (gpsd's GST record agrees).
    np.testing.assert_allclose(fixes[0].sigma, [3.5, 2.3, 4.0])
    assert iso(fixes[0].utc_time) == "2019-04-12T00:39:56.000Z"
    # Course left empty at 0.025 kn: standing still, within the reported speed.
    np.testing.assert_array_equal(fixes[0].velocity, [0.0, 0.0])
    assert fixes[0].velocity_sigma == pytest.approx(0.1)


def test_trimble_fixes_match_gpsd_time_position_and_speed():
    fixes = GnssDecoder().decode(0.0, capture(TRIMBLE))
    tpv = gpsd_tpv(TRIMBLE)
    matched = 0
    for f in fixes:
        rec = tpv.get(iso(f.utc_time))
        if rec is None or "speed" not in rec:
            continue
        matched += 1
        assert math.degrees(f.lla[0]) == pytest.approx(rec["lat"], abs=1e-9)
        assert math.degrees(f.lla[1]) == pytest.approx(rec["lon"], abs=1e-9)
        assert f.lla[2] == pytest.approx(rec["altHAE"], abs=1e-4)
        assert float(np.hypot(*f.velocity)) == pytest.approx(rec["speed"], abs=1e-3)
    assert matched >= 100


# --- robustness -----------------------------------------------------------------------

@pytest.mark.parametrize("name", [F9P, F9R, TRIMBLE, MIXED2])
def test_output_does_not_depend_on_chunking(name):
    data = capture(name)
    whole, counters = frame_all(data)
    decoder = GnssDecoder()
    fixes = decoder.decode(0.0, data)
    rng = np.random.default_rng(7)
    for max_size in (3, 200):
        framer, chunked_decoder = NmeaFramer(), GnssDecoder()
        parts = chunks(data, rng, max_size)
        assert [s for p in parts for s in framer.feed(p)] == whole
        assert framer.counters == counters
        chunked = [f for p in parts for f in chunked_decoder.decode(0.0, p)]
        assert chunked_decoder.counters == decoder.counters
        assert len(chunked) == len(fixes)
        for a, b in zip(chunked, fixes):
            np.testing.assert_array_equal(a.lla, b.lla)
            np.testing.assert_array_equal(a.sigma, b.sigma)


def sentence_spans(data: bytes) -> list[tuple[int, int]]:
    return [(m.start(), m.end()) for m in re.finditer(rb"\$[^$*\r\n]*\*[0-9A-F]{2}", data)]


def test_bit_flips_are_counted_never_passed_or_raised():
    data = capture(F9P)
    spans = sentence_spans(data)
    rng = np.random.default_rng(3)
    # A printable body character with its lowest bit flipped stays printable: bad checksum.
    corrupt = bytearray(data)
    victims = rng.choice(len(spans), size=20, replace=False)
    for v in victims:
        a, b = spans[v]
        candidates = [i for i in range(a + 1, b - 3) if chr(corrupt[i]).isalnum()]
        corrupt[int(rng.choice(candidates))] ^= 0x01
    sentences, c = frame_all(bytes(corrupt))
    assert c["bad_checksum"] == 20 and c["sentences"] == 1015 - 20
    # Any bit of any byte in 200 sentences: those are lost (counted), the rest intact.
    corrupt = bytearray(data)
    victims = rng.choice(len(spans), size=200, replace=False)
    for v in victims:
        a, b = spans[v]
        corrupt[int(rng.integers(a, b - 2))] ^= 1 << int(rng.integers(0, 8))
    sentences, c = frame_all(bytes(corrupt))
    original = {data[a + 1 : b - 3] for a, b in spans}
    assert c["sentences"] == 1015 - 200
    assert all(s[1:-3].encode() in original for s in sentences)
    assert c["bad_checksum"] + c["unterminated"] >= 150
    decoder = GnssDecoder()
    decoder.decode(0.0, bytes(corrupt))
    assert decoder.counters["fixes"] <= 29


def test_over_long_runs_are_dropped_and_counted():
    framer = NmeaFramer(max_length=100)
    good = encode_sentence("GNGGA,1,2")
    out = framer.feed(b"$" + b"A" * 500 + b"*00\r\n" + good)
    assert out == [good.decode().strip()]
    assert framer.counters["too_long"] == 1
    # An endless printable run never grows the buffer beyond the bound.
    for _ in range(100):
        framer.feed(b"$" + b"B" * 999)
    assert len(framer._buf) <= 101


# --- encoder → decoder round trip -----------------------------------------------------

def simulated_epochs(n: int, rng: np.random.Generator):
    utc0 = dt.datetime(2024, 12, 31, 23, 59, 59, tzinfo=dt.timezone.utc).timestamp()  # crosses midnight
    origins = [(-45.8776, 170.5001, 16.0), (41.575, -93.75, 246.7), (78.2, -179.9999, 10.0), (0.0, 0.0, -20.0)]
    for i in range(n):
        lat, lon, h = origins[i % len(origins)]
        lla = np.array([math.radians(lat) + rng.normal(0, 1e-5), math.radians(lon) + rng.normal(0, 1e-5),
                        h + rng.normal(0, 3.0)])
        quality = [1, 2, 4, 5][i % 4]
        sigma = rng.uniform(0.005, 3.0, 3)
        velocity = None if i % 5 == 0 else rng.normal(0, 10.0, 2)
        yield utc0 + 0.1 * i, lla, quality, 10 + i % 20, sigma, velocity


def test_encoder_decoder_round_trip_is_sub_millimetre_and_exact():
    rng = np.random.default_rng(5)
    epochs = list(simulated_epochs(40, rng))
    origin = LocalFrame(0.7, 0.2, 100.0)
    decoder = GnssDecoder(GnssDecoderConfig(origin_lat_deg=math.degrees(0.7), origin_lon_deg=math.degrees(0.2),
                                            origin_height_m=100.0, sigma_floor_m=0.0, latency_s=0.02,
                                            time_source="arrival"))
    fixes = []
    for k, (utc, lla, q, sats, sigma, vel) in enumerate(epochs):
        talker = "GP" if k % 2 else "GN"
        fixes += decoder.decode(float(k), encode_gnss_epoch(utc, lla, q, sats, sigma, vel, talker=talker))
    assert len(fixes) == len(epochs)
    for k, (f, (utc, lla, q, sats, sigma, vel)) in enumerate(zip(fixes, epochs)):
        assert f.t == pytest.approx(k - 0.02)
        assert np.linalg.norm(f.position - origin.to_enu(lla)) < 1e-4
        assert abs(f.lla[0] - lla[0]) < 1e-11 and abs(f.lla[1] - lla[1]) < 1e-11 and abs(f.lla[2] - lla[2]) < 1e-4
        assert f.fix_quality == FixQuality(q) and f.satellites == sats
        np.testing.assert_allclose(f.sigma, sigma, atol=5e-5)
        assert f.utc_time == pytest.approx(utc, abs=0.005)
        if vel is None:
            assert f.velocity is None
        else:
            np.testing.assert_allclose(f.velocity, vel, atol=2e-4)
    assert decoder.counters["late_sentences"] == 0 and decoder.counters["bad_checksum"] == 0


def test_hdop_carries_sigma_without_gst():
    utc, lla, sigma = 1.7e9, np.array([0.8, 0.1, 50.0]), np.array([0.02, 0.02, 0.06])
    no_gst = b"".join(line + b"\n" for line in encode_gnss_epoch(utc, lla, 4, 12, sigma, None).split(b"\n")
                      if b"GST" not in line)
    decoder = GnssDecoder(GnssDecoderConfig(sigma_floor_m=0.0))
    fixes = decoder.decode(0.0, no_gst) + decoder.decode(1.0, encode_gnss_epoch(utc + 1, lla, 4, 12, sigma, None))
    # HDOP = 0.02 / 0.015 = 1.33 → σ = 1.33 × (0.015, 0.015, 0.03).
    np.testing.assert_allclose(fixes[0].sigma, [0.01995, 0.01995, 0.0399])


def test_fix_emitted_as_soon_as_the_learned_epoch_set_is_in():
    lla, sigma = np.array([0.8, 0.1, 50.0]), np.full(3, 0.01)
    decoder = GnssDecoder()
    lines = [encode_gnss_epoch(1000.0 + 0.2 * k, lla, 4, 12, sigma, np.ones(2)).splitlines(keepends=True)
             for k in range(3)]
    emitted_at = []
    for k, epoch in enumerate(lines):
        for line in epoch:
            if decoder.decode(0.0, line):
                emitted_at.append((k, sentence_type(line.decode())))
    # Epoch 0 waits for epoch 1's first sentence; later epochs go out with their GST.
    assert emitted_at == [(1, "GGA"), (1, "GST"), (2, "GST")]
    # GGA-only receiver: out at the GGA itself once the set is learnt (epoch 0 and 1
    # together at the second GGA).
    decoder = GnssDecoder()
    gga = [epoch[0] for epoch in lines]
    assert [len(decoder.decode(0.0, g)) for g in gga] == [0, 2, 1]


def test_invalid_and_low_quality_fixes_are_counted_not_emitted():
    lla, sigma = np.array([0.8, 0.1, 50.0]), np.full(3, 0.5)
    decoder = GnssDecoder(GnssDecoderConfig(min_fix_quality=4))
    stream = b"".join(encode_gnss_epoch(1000.0 + k, lla, q, 12, sigma, None) for k, q in enumerate([0, 1, 4, 0, 5]))
    stream += encode_gnss_epoch(1010.0, lla, 4, 12, sigma, None)
    fixes = decoder.decode(0.0, stream)
    assert [f.fix_quality for f in fixes] == [FixQuality.RTK_FIXED, FixQuality.RTK_FLOAT, FixQuality.RTK_FIXED]
    c = decoder.counters
    assert c["invalid_fixes"] == 2 and c["below_min_quality"] == 1 and c["fixes"] == 3
    # The origin is the first *accepted* fix.
    np.testing.assert_allclose(fixes[0].position, 0.0, atol=1e-9)


def test_parse_errors_are_counted():
    decoder = GnssDecoder()
    bad = [encode_sentence("GNGGA,12x456.00,4552.6,S,17030.0,E,1,12,0.64,14.2,M,1.8,M,,"),
           encode_sentence("GNGGA,123456.00,45x52.6,S,17030.0,E,1,12,0.64,14.2,M,1.8,M,,"),
           encode_sentence("GNGSV,1,1,00"), encode_sentence("GNRMC,999"), encode_sentence("PUBX"),
           encode_sentence("GNGGA,123456.50,4552.6,S"), encode_sentence("GPGGA,123456.70,4552.6,S,17030.0,E,8,12")]
    (fix,) = decoder.decode(0.0, b"".join(bad) + next_epoch_gga("123457.00"))
    assert math.degrees(fix.lla[0]) == pytest.approx(53.45066)  # only the good GGA
    c = decoder.counters
    assert c["sentences"] == 8 and c["ignored"] == 1
    assert c["invalid_fixes"] == 3  # no time, truncated, quality 8 (simulator mode)
    assert c["parse_errors"] == 3  # bad latitude, RMC without a time, PUBX without an id


def test_partial_origin_is_rejected():
    with pytest.raises(ValueError, match="origin"):
        GnssDecoderConfig(origin_lat_deg=45.0)


def test_utc_time_of_fix_removes_arrival_jitter():
    """Epochs arrive 0.4 s after their UTC time plus a varying delay (queues, a reader thread
    waiting for the interpreter): stamped by UTC they land on their true time to < 1 ms,
    stamped by arrival they carry the jitter."""
    rng = np.random.default_rng(3)
    utc0 = dt.datetime(2024, 6, 1, 12, 0, 0, tzinfo=dt.timezone.utc).timestamp()
    clock0 = 1000.0  # the process clock when UTC was utc0
    lla = np.array([0.8, 0.15, 300.0])
    decoders = {src: GnssDecoder(GnssDecoderConfig(latency_s=0.4, time_source=src)) for src in ("utc", "arrival")}
    errors = {src: [] for src in decoders}
    for k in range(100):
        utc = utc0 + 0.2 * k
        arrival = clock0 + 0.2 * k + 0.4 + rng.exponential(0.01)
        data = encode_gnss_epoch(utc, lla, 4, 20, np.full(3, 0.01), np.zeros(2))
        for src, dec in decoders.items():
            for f in dec.decode(arrival, data):
                errors[src].append(f.t - (clock0 + (f.utc_time - utc0)))
    utc_err = np.abs(errors["utc"][10:])  # after the first seconds of the window
    assert utc_err.max() < 1e-3
    assert np.abs(errors["arrival"]).max() > 0.02
