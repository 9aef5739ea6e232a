"""Bad input for the magnetometer line protocol (``$PCMAG``), property-based (issue 6).

Same approach as ``test_fuzz_nmea.py`` (whose garbage generators and framer checks this
reuses): generators take a ``random.Random``, hypothesis draws their structure and seeds,
``tools/fuzz.py`` runs them at 10⁵ scale. A valid line is recovered exactly when the
framer recovers it (see the loss condition there); a line that frames but whose values
cannot be a field (NaN, inf, exponents, huge, malformed, cut short) never becomes a
``MagSample``, and every framed sentence is counted once.
"""
from __future__ import annotations

import random
from collections import Counter

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_fuzz_nmea import (
    CAPTURES, CORRUPTIONS, GARBAGE, PIECES, capture, check_accounting, chunked, corrupt, fast, in_order, piece,
    reference_sentences, sentence_spans,
)

from links.mag import SEQ_MODULO, MagDecoder, MagDecoderConfig, encode_mag_line
from links.nmea import encode_sentence, nmea_checksum

CONFIGS = (MagDecoderConfig(), MagDecoderConfig(axes=("x", "-y", "-z"), scale=1e12, max_field=1e12),
           MagDecoderConfig(axes=("-y", "z", "x"), scale=1e-12, max_field=1e-9))
"""Identity; FRD mounting at the largest scale and bound; the smallest of both."""


# --- generators: random.Random -> bytes ------------------------------------------------

def mag_line(rng: random.Random, seq: int) -> tuple[bytes, np.ndarray]:
    """A valid line and the sensor-axis field it carries (as written: 6 decimals)."""
    field = np.array([rng.gauss(0.0, 1.0) for _ in range(3)]) * 10.0 ** rng.uniform(-3.0, 6.0)
    line = encode_mag_line(field, seq)
    return line, np.array([float(v) for v in line.decode().split("*")[0].split(",")[2:]])


WRONG_VALUES = ("nan", "NaN", "inf", "-inf", "1e5", "1.5e3", "+1.0", " 1.0", "1.", ".5", "1_0.5", "0x1p3",
                "9" * 400 + ".0", "1" + "0" * 20 + ".0", "-", "", "1.0.0", "--1.0", "1,0")
WRONG_SEQS = ("+5", "-1", "65536", "70000", "", "5_0", " 5", "1e3", "nan", "123456", "0x10")


def wrong_mag_line(rng: random.Random) -> bytes:
    """A checksum-valid ``$PCMAG`` line with at least one wrong value or sequence number,
    or the wrong number of fields."""
    fields = [str(rng.randrange(SEQ_MODULO)), *(f"{rng.uniform(-50, 50):.6f}" for _ in range(3))]
    for i in {rng.randrange(4)} | {i for i in range(4) if rng.random() < 0.3}:
        fields[i] = rng.choice(WRONG_SEQS if i == 0 else WRONG_VALUES)
    if rng.random() < 0.15:
        fields = fields[: rng.randrange(4)] if rng.random() < 0.5 else fields + ["1.000000"]
    return encode_sentence(",".join(["PCMAG", *fields]))


MAG_KINDS = ("line",) * 3 + ("wrong_line", "other_nmea") + tuple(GARBAGE)


def mag_piece(kind: str, seed: int, seq: int) -> tuple[bytes, np.ndarray | None]:
    rng = random.Random(seed)
    if kind == "line":
        return mag_line(rng, seq)
    if kind == "wrong_line":
        return wrong_mag_line(rng), None
    if kind == "other_nmea":
        return piece("valid", seed), None
    return GARBAGE[kind](rng), None


def check_sample(sample, config: MagDecoderConfig) -> None:
    assert sample.field.shape == (3,) and np.all(np.isfinite(sample.field)) and np.isfinite(sample.t)
    assert np.all(np.abs(sample.field) <= config.max_field * config.scale * (1 + 1e-12))


def check_counted(decoder: MagDecoder) -> None:
    """Every sentence the framer passed is a sample, a parse error, out of range or ignored."""
    c = decoder.counters
    assert c["sentences"] == c["samples"] + c["parse_errors"] + c["out_of_range"] + c["ignored"]


# --- values that parse but are wrong --------------------------------------------------------

@pytest.mark.parametrize("value", ["1e300", "1" + "0" * 320 + ".0", "20000000.000001", "-" + "9" * 31 + ".5"])
def test_a_huge_value_never_becomes_a_sample(value):
    decoder = MagDecoder(MagDecoderConfig(scale=1e12))
    line = encode_sentence(f"PCMAG,1,0.5,{value},0.1")
    assert decoder.decode(0.0, line) == []
    c = decoder.counters
    assert c["samples"] == 0 and c["out_of_range"] + c["parse_errors"] == 1


def test_the_field_bound_is_in_sensor_units():
    decoder = MagDecoder(MagDecoderConfig(scale=1e-3, max_field=100.0))
    lines = encode_mag_line(np.array([100.0, -100.0, 5.0]), 1) + encode_mag_line(np.array([100.5, 0.0, 0.0]), 2)
    (sample,) = decoder.decode(0.0, lines)
    np.testing.assert_allclose(sample.field, [0.1, -0.1, 0.005])
    assert decoder.counters["out_of_range"] == 1


@pytest.mark.parametrize("fields", ["+5,1.0,2.0,3.0", " 5,1.0,2.0,3.0", "5_0,1.0,2.0,3.0", "5,1e3,2.0,3.0",
                                    "5,1.0,+2.0,3.0", "5,1.0,2.0,nan", "5,1_0.0,2.0,3.0", "5,1.0,2.0,3",
                                    "5,1.0,2.0,.5", "99999,1.0,2.0,3.0"])
def test_numbers_outside_the_line_format_are_parse_errors(fields):
    decoder = MagDecoder()
    assert decoder.decode(0.0, encode_sentence(f"PCMAG,{fields}")) == []
    assert decoder.counters["parse_errors"] == 1


def lucky_cut_line() -> tuple[bytes, bytes]:
    """A valid line and the same line with the ``.`` of its z value flipped into ``*``
    where the checksum of what is left matches the two digits after it (searched over
    values: a ``$PCMAG`` checksum's first hex digit is 4-7, so those digits must be too)."""
    for seq in range(100):
        for z in range(100):
            line = encode_mag_line(np.array([0.25, -0.5, -(0.4 + z / 400.0)]), seq)
            cut = line.rindex(b".")
            if nmea_checksum(line[1:cut].decode()) == line[cut + 1 : cut + 3].decode():
                return line, line[:cut] + b"*" + line[cut + 1 :]
    raise AssertionError("no line gives a lucky cut")


def test_a_line_cut_short_inside_its_last_value_is_refused():
    line, flipped = lucky_cut_line()
    decoder = MagDecoder()
    assert decoder.decode(0.0, flipped) == []  # framed as "$PCMAG,2,0.250000,-0.500000,-0*58"
    assert decoder.counters["sentences"] == 1 and decoder.counters["parse_errors"] == 1
    assert len(decoder.decode(1.0, line)) == 1



def test_a_repeated_line_or_a_sensor_restart_is_a_seq_jump_not_65535_lost_lines():
    decoder = MagDecoder()
    seqs = (10, 11, 11, 12, 13, 0, 1, 3)  # 11 repeated, a restart at 0, 2 lost
    samples = decoder.decode(0.0, b"".join(encode_mag_line(np.ones(3), k) for k in seqs))
    assert len(samples) == len(seqs)
    assert decoder.counters["seq_jumps"] == 2 and decoder.counters["lost_lines"] == 1


# --- properties over generated streams ------------------------------------------------------

MAG_PIECES = st.lists(st.tuples(st.sampled_from(MAG_KINDS), st.integers(0, 2**32 - 1)), max_size=30)


def mag_stats(decoder: MagDecoder) -> Counter:
    c = decoder.counters
    return Counter({k: c[k] for k in ("samples", "parse_errors", "out_of_range", "ignored", "lost_lines", "sentences",
                                      "bad_checksum", "bad_address", "dropped_bytes", "rejected_bytes")})


def stream_case(pieces: list[tuple[str, int]], chunk_seed: int, max_chunk: int, config: MagDecoderConfig,
                seq0: int) -> Counter:
    """Valid lines between wrong lines, other NMEA traffic and garbage of every kind, at
    any chunking: exactly the valid lines within ``max_field`` come out, in order, with the
    field they carry (mapped to body axes), no sequence gap counted, every byte and
    sentence accounted for."""
    seq, stream, expected = seq0, b"", []
    for kind, seed in pieces:
        data, field = mag_piece(kind, seed, seq)
        stream += data
        if field is not None and np.max(np.abs(field)) <= config.max_field:
            expected.append(config.matrix @ field)
            seq = (seq + 1) % SEQ_MODULO  # an out-of-range line is no sample: its seq is reused
    decoder = MagDecoder(config)
    samples = []
    for k, chunk in enumerate(chunked(stream, random.Random(chunk_seed), max(max_chunk, len(stream) // 2000))):
        samples += decoder.decode(float(k), chunk)
    for sample in samples:
        check_sample(sample, config)
    assert len(samples) == len(expected)
    for sample, field in zip(samples, expected):
        np.testing.assert_array_equal(sample.field, field)
    assert decoder.counters["lost_lines"] == 0
    check_counted(decoder)
    check_accounting(stream, reference_sentences(stream), decoder.framer)
    return mag_stats(decoder) + Counter(bytes=len(stream), expected=len(expected), recovered=len(samples))


def no_sample_case(data: bytes, config: MagDecoderConfig) -> Counter:
    """Bytes with no valid line in them make no sample, and every sentence is counted."""
    decoder = MagDecoder(config)
    assert decoder.decode(0.0, data) == []
    check_counted(decoder)
    return mag_stats(decoder) + Counter(bytes=len(data))


def wrong_lines(pieces: list[tuple[str, int]], wrong: list[int]) -> bytes:
    """Garbage pieces (no valid NMEA among them) with wrong ``$PCMAG`` lines between."""
    out = b""
    for kind, s in pieces:
        out += b"" if kind == "valid" else piece(kind, s)
        if wrong:
            out += wrong_mag_line(random.Random(wrong.pop()))
    return out + b"".join(wrong_mag_line(random.Random(s)) for s in wrong)


def capture_case(name: str, seed: int, mode: str, n: int) -> Counter:
    """A real capture with a valid mag line after every other sentence (two devices on one
    port) and ``n`` corruptions: every mag line none landed in comes out, in order; with
    single flips (or none) no other field does; uncorrupted, every other sentence is
    ``ignored`` and no line is lost."""
    rng = random.Random(seed)
    data = capture(name)
    stream, lines, at = b"", [], 0
    for k, (_, b) in enumerate(sentence_spans(data)):
        if k % 2:
            line, field = mag_line(rng, len(lines) % SEQ_MODULO)
            stream += data[at : b + 2] + line
            lines.append((line, field))
            at = b + 2
    stream += data[at:]
    spans = sentence_spans(stream)
    corrupted, touched = corrupt(stream, spans, rng, mode, n) if n else (stream, set())
    decoder = MagDecoder()
    samples = [s for i in range(0, len(corrupted), 512) for s in decoder.decode(float(i), corrupted[i : i + 512])]
    for sample in samples:
        check_sample(sample, decoder.config)
    check_counted(decoder)
    got = [tuple(s.field) for s in samples]
    mag_spans = sorted(k for k, (a, _) in enumerate(spans) if stream[a : a + 6] == b"$PCMAG")
    untouched = [tuple(field) for (_, field), k in zip(lines, mag_spans) if k not in touched]
    recovered = in_order(untouched, got)
    assert recovered == len(untouched)
    if mode == "flip" or n == 0:
        assert set(got) <= {tuple(field) for _, field in lines}
    if n == 0:
        assert len(samples) == len(lines) and decoder.counters["lost_lines"] == 0
        assert decoder.counters["ignored"] == len(spans) - len(lines)
    return mag_stats(decoder) + Counter(bytes=len(corrupted), expected=len(untouched), recovered=recovered)


@fast(250)
@given(pieces=MAG_PIECES, chunk_seed=st.integers(0, 2**32 - 1), max_chunk=st.sampled_from((1, 7, 64, 4096)),
       config=st.sampled_from(CONFIGS), seq0=st.integers(0, SEQ_MODULO - 1))
def test_every_valid_line_and_nothing_else_becomes_a_sample(pieces, chunk_seed, max_chunk, config, seq0):
    stream_case(pieces, chunk_seed, max_chunk, config, seq0)


@fast(80)
@given(data=st.binary(max_size=3000), config=st.sampled_from(CONFIGS))
def test_random_bytes_never_raise_and_never_make_a_sample(data, config):
    no_sample_case(data, config)


@fast(150)
@given(pieces=PIECES, config=st.sampled_from(CONFIGS), wrong=st.lists(st.integers(0, 2**32 - 1), max_size=20))
def test_wrong_lines_in_any_garbage_never_make_a_sample(pieces, config, wrong):
    no_sample_case(wrong_lines(pieces, wrong), config)


# --- real captures: another device's traffic, mag lines spliced in, random corruption -------

@pytest.mark.parametrize("name", CAPTURES)
@fast(10)
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(CORRUPTIONS + ("mixed",)), n=st.integers(0, 60))
def test_mag_lines_among_corrupted_real_traffic_lose_only_the_lines_touched(name, seed, mode, n):
    capture_case(name, seed, mode, n)
