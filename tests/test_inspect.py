"""companion inspect: NMEA captures and MAVLink tlogs, real and generated; format dispatch."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v10 import ardupilotmega as mav1

from companion import inspect as insp
from companion.inspect import MCAP_MAGIC, detect_format, format_inspect, inspect_path
from links.nmea import encode_gnss_epoch

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
DESIGN_KEYS = {"format", "nmea_sentences", "nmea_bad_checksum", "nmea_types", "gga_fix_quality",
               "mavlink_messages", "mavlink_bad_data"}


def real(relative: str) -> Path:
    path = REAL / relative
    if not path.exists():
        pytest.skip(f"real capture {path} not available")
    return path


def test_f9p_nmea_log():
    s = inspect_path(real("nmea/gpsd_ublox-zed-f9p-nmea.log"))
    assert DESIGN_KEYS <= s.keys()
    assert s["format"] == "nmea" and s["nmea_sentences"] == 1015 and s["nmea_bad_checksum"] == 0
    assert s["nmea_types"] == {"GSV": 696, "GSA": 116, "RMC": 29, "VTG": 29, "GGA": 29, "GLL": 29, "GST": 29,
                               "ZDA": 29, "GBS": 29}
    assert s["gga_fix_quality"] == {"1": 29}
    assert s["gga_rate_hz"] == pytest.approx(1.0) and s["gga_max_gap_s"] == pytest.approx(1.0)
    assert s["gga_duration_s"] == pytest.approx(28.0)
    assert s["gnss_fixes"] == 29 and s["mavlink_messages"] == {} and s["mavlink_bad_data"] == 0
    json.dumps(s)
    table = format_inspect(s)
    assert "GGA" in table and "1015 valid" in table


def test_trimble_log_fix_quality_and_gap():
    s = inspect_path(real("nmea/gpsd_nmea-rtk.log"))
    assert s["gga_fix_quality"] == {"2": 104, "4": 18}
    assert s["gnss_fix_quality"] == {"2": 104, "4": 18}
    assert s["gga_max_gap_s"] > 600.0  # the capture holds two 10 Hz segments


def test_f9r_mixed_binary_stream():
    s = inspect_path(real("nmea/gpsd_ublox-zed-f9r.log"))
    assert s["format"] == "nmea" and s["nmea_sentences"] == 871 and s["gga_fix_quality"] == {"5": 30}
    assert s["nmea_dropped_bytes"] > 100_000


def test_dronekit_tlog():
    s = inspect_path(real("mavlink/dronekit_flight_replay_flight.tlog"))
    assert DESIGN_KEYS <= s.keys() and s["format"] == "tlog"
    m = s["mavlink_messages"]
    assert m["HEARTBEAT"] == 2421 and m["GPS_RAW_INT"] == 2858 and m["ATTITUDE"] == 2829
    assert m["RAW_IMU"] == 2856 and m["SCALED_IMU2"] == 2852 and m["RADIO_STATUS"] == 1370
    assert "BAD_DATA" not in m and s["mavlink_bad_data"] == 1314
    assert sum(m.values()) == 76791 - 1314
    assert s["mavlink_heartbeats_by_system"] == {"1": 1047, "255": 1374}
    assert s["gps_fix_type"] == {"1": 148, "3": 2710}
    assert s["mavlink_protocol"] == {"1": 76791 - 1314}
    assert s["mavlink_duration_s"] == pytest.approx(1377.0, abs=1.0)
    assert s["nmea_sentences"] == 0
    json.dumps(s)
    assert "HEARTBEAT" in format_inspect(s)


def test_generated_nmea_capture(tmp_path):
    lla, sigma = np.array([0.8, 0.1, 50.0]), np.full(3, 0.01)
    data = b"".join(encode_gnss_epoch(1.7e9 + 0.1 * k, lla, 4, 20, sigma, np.zeros(2)) for k in range(50))
    path = tmp_path / "gnss.nmea"
    cut = data.index(b"\n", 100) + 1  # an RTCM3-like frame between two sentences
    path.write_bytes(data[:cut] + b"\xd3\x00\x13" + bytes(19) + b"\x00\x00\x00" + data[cut:])
    s = inspect_path(path)
    assert s["nmea_sentences"] == 200 and s["nmea_types"] == {"GGA": 50, "RMC": 50, "VTG": 50, "GST": 50}
    assert s["gga_fix_quality"] == {"4": 50} and s["gga_rate_hz"] == pytest.approx(10.0)
    assert s["nmea_dropped_bytes"] == 25 and s["gnss_fixes"] == 50


def test_generated_tlog_with_noise(tmp_path):
    link = mav1.MAVLink(None, srcSystem=1, srcComponent=1)
    records = []
    for k in range(30):
        msg = mav1.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3) if k % 3 == 0 else mav1.MAVLink_gps_raw_int_message(
            k, 3 if k > 10 else 1, 0, 0, 0, 100, 100, 0, 0, 8)
        records.append(struct.pack(">Q", int((1.7e9 + 0.5 * k) * 1e6)) + msg.pack(link))
    records.insert(5, struct.pack(">Q", int(1.7e9 * 1e6)) + b"radio noise")
    path = tmp_path / "flight.tlog"
    path.write_bytes(b"".join(records))
    s = inspect_path(path)
    assert s["mavlink_messages"] == {"GPS_RAW_INT": 20, "HEARTBEAT": 10}
    assert s["mavlink_bad_data"] > 0
    assert s["gps_fix_type"] == {"1": 7, "3": 13}
    assert s["mavlink_heartbeats_by_system"] == {"1": 10}


def test_detection_and_dispatch(tmp_path, monkeypatch):
    assert detect_format(MCAP_MAGIC + b"\x01") == "mcap"
    assert detect_format(b"\x00\x01\x02 nothing") == "unknown"
    mcap = tmp_path / "run.mcap"
    mcap.write_bytes(MCAP_MAGIC + bytes(64))
    monkeypatch.delitem(insp.INSPECTORS, "mcap")
    with pytest.raises(ValueError, match="no inspector for mcap"):
        inspect_path(mcap)
    monkeypatch.setitem(insp.INSPECTORS, "mcap", lambda p: {"format": "mcap", "chunks": 3})
    monkeypatch.delitem(insp.FORMATTERS, "mcap")  # a format without a table is listed key by key
    assert inspect_path(mcap) == {"format": "mcap", "chunks": 3}
    assert "chunks: 3" in format_inspect(inspect_path(mcap))
    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(range(256)))
    with pytest.raises(ValueError, match="not an NMEA capture"):
        inspect_path(junk)


def test_last_epoch_of_a_capture_is_flushed():
    """MIXED2 holds one epoch; the decoder emits an epoch when the next begins, so at the
    end of the file the last one is flushed (it was lost: 1 GGA, 0 fixes)."""
    s = inspect_path(real("nmea/pyubx2_pygpsdata-MIXED2.log"))
    assert s["nmea_types"]["GGA"] == 1 and s["gnss_fixes"] == 1


def test_fix_qualities_are_labelled():
    table = format_inspect(inspect_path(real("nmea/gpsd_nmea-rtk.log")))
    assert "4 RTK fixed" in table and "2 DGPS" in table


def test_recording_shows_an_event_timeline_with_reasons_and_damage(tmp_path):
    from companion.recording import Recorder, RecorderConfig
    from links.base import Chunk

    clock = iter(np.arange(0.0, 100.0, 0.5)).__next__
    path = tmp_path / "flight.mcap"
    lla = np.array([np.radians(47.4), np.radians(8.5), 500.0])
    epochs = [encode_gnss_epoch(1.7e9 + 0.2 * k, lla, 4 if k < 6 else 5, 20, np.full(3, 0.02), np.zeros(2))
              for k in range(10)]
    with Recorder(path, {"config": {}}, clock=clock, config=RecorderConfig(fsync=False)) as rec:
        for k, epoch in enumerate(epochs):
            rec.chunk(Chunk("gnss", 10.0 + 0.2 * k, epoch, ()))
        rec.event(10.0, "aligned", {"reason": "heading sigma 1.2 deg"})
        rec.event(12.5, "failsafe", {"reason": "GNSS stale", "action": "hold"})
    s = inspect_path(path)
    assert s["gnss_fixes"] == 10 and s["gnss_fix_quality"] == {"4": 6, "5": 4}
    assert [e["kind"] for e in s["timeline"]] == ["aligned", "failsafe"]
    assert s["corrupt_chunks"] == 0 and s["complete"]
    table = format_inspect(s)
    lines = [line for line in table.splitlines() if "failsafe" in line]
    assert lines and "GNSS stale" in lines[0] and "action=hold" in lines[0] and "2.50 s" in lines[0]
    assert "0 corrupt chunk(s)" in table and "4 RTK fixed" in table and "5 RTK float" in table
