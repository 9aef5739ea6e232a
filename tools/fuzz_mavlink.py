#!/usr/bin/env python3
"""Bad input at scale (issue 6): the MAVLink ingestion (``FcDecoder``, ``FcClock``, signature
checks) and the recording reader, each fed 10⁵ generated inputs by the generators and
checked by the case functions of ``tests/test_fuzz_{mavlink,recording}.py``.

    .venv/bin/python tools/fuzz_mavlink.py                      # 10⁵ cases per target, a table
    .venv/bin/python tools/fuzz_mavlink.py --cases 2000 --targets signing,tlog --json
    .venv/bin/python tools/fuzz_mavlink.py --targets frames --replay 4711   # one case, verbosely

Targets: ``frames`` (valid frames of every id among garbage, and random bytes, at any
chunking), ``values`` (impossible IMU/attitude values and FC clock jumps; the clock map
alone), ``signing`` (a decoder with a key among unsigned, wrongly signed, replayed and
forged frames), ``tlog`` (windows of the real ArduCopter tlog with bit flips, truncation,
duplication, bursts), ``recording`` (corrupted, random and crafted MCAP files through
read_recording, replay, inspect_recording, recording_metadata).

The harness (case seeds ``random.Random(f"{seed}:{target}:{i}")``, SIGALRM hang guard,
exceptions escaped vs. properties violated) is ``tools/fuzz.py``'s.
"""
from __future__ import annotations

import argparse
import random
import signal
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

_HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(_HERE), str(_HERE.parent / "tests")]  # the harness, and the generators with the tests

import fuzz  # noqa: E402
import test_fuzz_mavlink as mav  # noqa: E402
import test_fuzz_recording as rec  # noqa: E402

from companion.recording import read_recording  # noqa: E402
from links import FcDecoder  # noqa: E402

TARGETS = ("frames", "values", "signing", "tlog", "recording")
CHUNKS = (1, 3, 17, 100, 1500)
RECORDING_SECONDS = 0.3
"""Length of the sample recordings corrupted here (the tests use 1 s): 30 of each record."""


def _pieces(rng: random.Random, kinds: tuple[str, ...], n: int) -> list[tuple[str, int]]:
    return [(rng.choice(kinds), rng.getrandbits(32)) for _ in range(rng.randint(0, n))]


def _chunk(rng: random.Random, size: int) -> int:
    return rng.choice(CHUNKS[1:] if size > 2000 else CHUNKS)


def _fc_time(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.6:
        return 100.0 + rng.random() * 0.5
    if r < 0.8:
        return rng.choice((0.0, (2**64 - 1) * 1e-6, 1e-6, 4294967.295))
    return rng.uniform(0.0, 2**64 * 1e-6)


def draw(target: str, rng: random.Random, directory: Path) -> tuple[str, object, tuple]:
    r = rng.random()
    if target == "frames":
        if r < 0.75:
            return "frames and garbage", mav.stream_case, (_pieces(rng, mav.KINDS, 30), rng.getrandbits(32),
                                                           rng.choice(CHUNKS))
        data = rng.randbytes(rng.choice((100, 3000, 20000)))
        return "random bytes", mav.random_bytes_case, (data, rng.getrandbits(32), _chunk(rng, len(data)))
    if target == "values":
        if r < 0.7:
            return "values and time", mav.values_case, (rng.getrandbits(32), rng.randint(1, 60), rng.getrandbits(32),
                                                        rng.choice(CHUNKS[1:]))
        n = rng.randint(1, 200)
        gaps = [0.0025 if rng.random() < 0.5 else rng.uniform(0.0, 5.0) for _ in range(n)]
        return "clock map", mav.clock_case, ([_fc_time(rng) for _ in range(n)], gaps)
    if target == "signing":
        return "signed streams", mav.signing_case, (_pieces(rng, mav.SIGNING_KINDS, 40), rng.getrandbits(32),
                                                    rng.choice(CHUNKS))
    if target == "tlog":
        mode = rng.choice(mav.CORRUPTIONS + ("mixed",))
        return f"tlog {mode}", mav.tlog_case, (rng.getrandbits(32), mode, rng.randint(1, 40),
                                               rng.choice((2000, 8000, 20000)))
    if r < 0.4:
        mode, compression = rng.choice(rec.CORRUPTIONS), rng.choice(rec.COMPRESSIONS)
        return f"corrupted {mode}", rec.corrupted_case, (directory, rng.getrandbits(32), mode, compression)
    if r < 0.6:
        with_magic = rng.random() < 0.5
        return f"random{' after the magic' if with_magic else ''}", rec.random_case, (
            directory, rng.randbytes(rng.randint(0, 2000)), with_magic)
    return "crafted", rec.crafted_case, (directory, rng.getrandbits(32))


def throughput(target: str, directory: Path) -> dict[str, float]:
    """MB/s of the decoder (4096-byte reads) on 4 MB of random bytes and on the worst
    inputs found (a candidate every 6 bytes failing its CRC; a flood of magic bytes), or
    of read_recording over the 1-s sample recordings."""
    if target == "recording":
        out = {}
        for compression in rec.COMPRESSIONS:
            path = directory / f"throughput_{compression}.mcap"
            path.unlink(missing_ok=True)
            rec.write_sample(path, compression, 5.0)
            t0 = time.perf_counter()
            for _ in read_recording(path):
                pass
            out[f"read {compression}"] = path.stat().st_size / (time.perf_counter() - t0) / 1e6
        return out
    if target not in ("frames", "signing"):
        return {}
    rng = random.Random(target)
    inputs = {"random": rng.randbytes(4 << 20),
              "candidates": bytes([0xFE, 33, 0xFE, 0xFE, 0xFE, 76]) * (1 << 17),
              "magic flood": bytes(rng.choices((0xFD, 0xFE), k=1 << 20))}
    out = {}
    for name, data in inputs.items():
        decoder = FcDecoder(signing_key=mav.KEY if target == "signing" else None)
        t0 = time.perf_counter()
        for i in range(0, len(data), 4096):
            decoder.decode(0.0, data[i:i + 4096])
        out[name] = len(data) / (time.perf_counter() - t0) / 1e6
    return out


def run(target: str, cases: int, seed: int, hang_s: float, replay: int | None, directory: Path) -> fuzz.Result:
    result = fuzz.Result(target)
    t0 = time.perf_counter()
    for i in ([replay] if replay is not None else range(cases)):
        kind, fn, args = draw(target, random.Random(f"{seed}:{target}:{i}"), directory)
        fuzz.run_case(result, i, kind, fn, args, hang_s, verbose=replay is not None)
    result.wall_s = time.perf_counter() - t0
    if replay is None:
        result.throughput_mbps = throughput(target, directory)
    return result


def _dropped(target: str, s: Counter) -> str:
    if target == "recording":
        return f"{s['bad']} records (malformed), {s['truncated']} files cut short at damage"
    frames = sum(s[k] for k in ("unknown_id", "unsigned", "bad_signature", "replayed", "too_many_streams"))
    return (f"{fuzz._size(s['bad_bytes'])} garbage, {frames} frames refused, "
            f"{s['invalid_values']} impossible values")


def _recovered(target: str, s: Counter) -> str:
    if target == "recording":
        return f"{s['counted']} / {s['expected']} crafted records read or counted"
    if target == "values":
        return (f"{s['recovered']} / {s['expected']} frames, {s['samples_emitted']} / {s['samples_expected']} "
                f"possible samples")
    notes = [f"{s[k]} {what}" for k, what in (
        ("hidden", "hidden by the loss condition"), ("crc_collisions", "garbage frames with a matching CRC"),
        ("unverified_signatures", "signed frames cut in the signature (no key)"), ("strays", "frames made by the corruption"))
        if s[k]]
    return f"{s['recovered']} / {s['expected']}" + (f" (+ {', '.join(notes)})" if notes else "")


def table(results: list[fuzz.Result]) -> str:
    head = ("target", "cases", "exceptions escaped", "hangs", "properties violated", "max case", "bytes in",
            "dropped (all counted)", "accounted", "valid recovered / expected", "MB/s")
    rows = [head]
    for r in results:
        s = r.stats
        tp = ", ".join(f"{k} {v:.2f}" for k, v in r.throughput_mbps.items()) or "-"
        rows.append((r.target, str(r.cases), str(r.escaped), str(r.hangs), str(r.violated), f"{r.max_case_s:.2f} s",
                     fuzz._size(s["bytes"]), _dropped(r.target, s),
                     ("every byte and frame" if r.target != "recording" else "every message")
                     if r.violated == 0 else "see problems", _recovered(r.target, s), tp))
    widths = [max(len(row[k]) for row in rows) for k in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for r in results:
        lines.append("")
        lines.append(f"{r.target}: {r.wall_s:.0f} s; cases by kind: "
                     + ", ".join(f"{k} {n}" for k, n in sorted(r.kinds.items())))
        lines.append(f"  totals: {dict(sorted(r.stats.items()))}")
        for what, (i, _) in r.problems.items():
            lines.append(f"  PROBLEM {what} -- first at case {i} (replay: tools/fuzz_mavlink.py --targets "
                         f"{r.target} --replay {i})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=100_000, help="cases per target (default 10^5)")
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma-separated: {', '.join(TARGETS)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hang-s", type=float, default=10.0, help="a case running longer is a hang")
    ap.add_argument("--replay", type=int, help="run only this case number, verbosely")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGALRM, fuzz._alarm)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        rec.samples(directory, RECORDING_SECONDS)
        for target in args.targets.split(","):
            if target == "tlog" and not mav.TLOG.exists():
                print(f"tlog: skipped, {mav.TLOG} not available", file=sys.stderr)
                continue
            results.append(run(target, args.cases, args.seed, args.hang_s, args.replay, directory))
    return fuzz.report(results, args.replay is not None, args.json, table)


if __name__ == "__main__":
    sys.exit(main())
