#!/usr/bin/env python3
"""Bad input at scale (issue 6): the NMEA framer and GNSS decoder, the magnetometer line
protocol and the configuration loader, each fed 10⁵ generated inputs by the generators and
checked by the case functions of ``tests/test_fuzz_{nmea,mag,config}.py``.

    .venv/bin/python tools/fuzz.py                          # 10⁵ cases per target, a table
    .venv/bin/python tools/fuzz.py --cases 2000 --targets mag --json
    .venv/bin/python tools/fuzz.py --targets nmea --replay 4711   # one case, traceback shown

Case ``i`` of a target is drawn from ``random.Random(f"{seed}:{target}:{i}")``, so every
problem reported can be replayed alone. A case that raises anything but ``AssertionError``
counts as an exception escaped, an ``AssertionError`` as a property violated, a case
running longer than ``--hang-s`` as a hang (SIGALRM). The table also gives the bytes fed,
those dropped (outside any sentence) and rejected (complete runs refused: bad checksum or
address), whether the framer accounted for every byte, the valid records recovered against
those expected, and each decoder's throughput on random bytes and on the worst input found
for it (a flood of ``$``).
"""
from __future__ import annotations

import argparse
import json
import random
import signal
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the generators live with the tests

import test_fuzz_config as cfg  # noqa: E402
import test_fuzz_mag as mag  # noqa: E402
import test_fuzz_nmea as nmea  # noqa: E402

from links.mag import SEQ_MODULO, MagDecoder  # noqa: E402
from links.nmea import GnssDecoder, NmeaFramer  # noqa: E402

HAVE_CAPTURES = all((nmea.REAL / name).exists() for name in nmea.CAPTURES)
MODES = nmea.CORRUPTIONS + ("mixed",)


def _pieces(rng: random.Random, kinds: tuple[str, ...], n: int) -> list[tuple[str, int]]:
    return [(rng.choice(kinds), rng.getrandbits(32)) for _ in range(rng.randint(0, n))]


def draw_nmea(rng: random.Random) -> tuple[str, object, tuple]:
    r = rng.random()
    if HAVE_CAPTURES and r < 0.04:
        name, mode = rng.choice(nmea.CAPTURES), rng.choice(MODES)
        if r < 0.02:
            return f"capture {mode}", nmea.capture_case, (name, rng.getrandbits(32), mode, rng.randint(1, 60))
        return (f"capture decoder {mode}", nmea.capture_decoder_case,
                (rng.choice(nmea.CAPTURES[:3]), rng.getrandbits(32), mode, rng.randint(1, 60), rng.choice((100, 4096))))
    if r < 0.5:
        return "stream", nmea.framer_case, (_pieces(rng, nmea.KINDS, 24), rng.getrandbits(32),
                                            rng.choice((1, 5, 64, 4096)))
    if r < 0.8:
        return "epochs", nmea.decoder_case, (rng.getrandbits(32), rng.randint(1, 30), rng.choice((0.0, 0.05, 0.3, 1.0)),
                                             _pieces(rng, nmea.KINDS, 24), rng.choice(nmea.CONFIGS),
                                             rng.choice((1, 17, 4096)))
    size = rng.choice((100, 4000, 65536))
    return "random bytes", nmea.random_bytes_case, (rng.randbytes(size), rng.getrandbits(32),
                                                    rng.choice((7, 300)) if size > 4000 else rng.choice((1, 7, 300)))


def draw_mag(rng: random.Random) -> tuple[str, object, tuple]:
    r = rng.random()
    config = rng.choice(mag.CONFIGS)
    if HAVE_CAPTURES and r < 0.03:
        mode = rng.choice(MODES)
        return f"capture {mode}", mag.capture_case, (rng.choice(nmea.CAPTURES), rng.getrandbits(32), mode,
                                                     rng.randint(0, 60))
    if r < 0.65:
        return "stream", mag.stream_case, (_pieces(rng, mag.MAG_KINDS, 30), rng.getrandbits(32),
                                           rng.choice((1, 7, 64, 4096)), config, rng.randrange(SEQ_MODULO))
    if r < 0.85:
        wrong = [rng.getrandbits(32) for _ in range(rng.randint(0, 20))]
        return "wrong lines", mag.no_sample_case, (mag.wrong_lines(_pieces(rng, nmea.KINDS, 24), wrong), config)
    return "random bytes", mag.no_sample_case, (rng.randbytes(rng.choice((100, 4000, 65536))), config)


def draw_config(rng: random.Random, path: Path, full: bool) -> tuple[str, object, tuple]:
    r = rng.random()
    if r < 0.55:
        path.write_bytes(cfg.random_document(rng))
        return ("file (load_settings)" if full else "file (its build step)"), cfg.load_outcome, (path, full)
    if r < 0.9:
        cls = rng.choice(cfg.TARGETS)
        return f"table {cls.__name__}", cfg.build_outcome, (cls, cfg.python_table(rng, cls))
    text = "".join(rng.choices("abc.=_ 0123456789[]{}\"'#\n,-+einaf\\", k=rng.randint(0, 80)))
    return "override", cfg.override_outcome, (text,)


class Hang(Exception):
    """Raised by SIGALRM in a case that runs too long."""


def _alarm(signum, frame):
    raise Hang()


@dataclass
class Result:
    target: str
    cases: int = 0
    escaped: int = 0
    violated: int = 0
    hangs: int = 0
    max_case_s: float = 0.0
    wall_s: float = 0.0
    stats: Counter = field(default_factory=Counter)
    kinds: Counter = field(default_factory=Counter)
    problems: dict[str, tuple[int, str]] = field(default_factory=dict)  # first case of each problem
    throughput_mbps: dict[str, float] = field(default_factory=dict)


def run_case(result: Result, i: int, kind: str, fn, args, hang_s: float, verbose: bool) -> None:
    result.cases += 1
    result.kinds[kind] += 1
    signal.setitimer(signal.ITIMER_REAL, hang_s)
    t0 = time.perf_counter()
    try:
        out = fn(*args)
    except Hang:
        result.hangs += 1
        _problem(result, i, f"hang ({kind})", "")
        return
    except AssertionError as e:
        result.violated += 1
        _problem(result, i, f"property violated ({kind}): {str(e).splitlines()[0][:100] if str(e) else ''}",
                 traceback.format_exc())
        return
    except Exception as e:
        result.escaped += 1
        _problem(result, i, f"{type(e).__name__} escaped ({kind}): {str(e)[:100]}", traceback.format_exc())
        return
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        result.max_case_s = max(result.max_case_s, time.perf_counter() - t0)
    result.stats += Counter({out: 1}) if isinstance(out, str) else out
    if verbose:
        print(kind, dict(out) if isinstance(out, Counter) else out)


def _problem(result: Result, i: int, what: str, tb: str) -> None:
    if what not in result.problems:
        result.problems[what] = (i, tb)


def throughput(target: str) -> dict[str, float]:
    """MB/s of the target's decoder (4096-byte reads) on 4 MB of random bytes and on
    1 MB of ``$`` (the worst case: one framer step per byte)."""
    if target == "config":
        return {}
    make = {"nmea": GnssDecoder, "mag": MagDecoder}[target]
    rng = random.Random(target)
    out = {}
    for name, data in (("random", rng.randbytes(4 << 20)), ("dollar flood", b"$" * (1 << 20))):
        decoder = make()
        t0 = time.perf_counter()
        for i in range(0, len(data), 4096):
            decoder.decode(0.0, data[i : i + 4096])
        out[name] = len(data) / (time.perf_counter() - t0) / 1e6
    framer = NmeaFramer()
    data = rng.randbytes(4 << 20)
    t0 = time.perf_counter()
    for i in range(0, len(data), 4096):
        framer.feed(data[i : i + 4096])
    out["framer random"] = len(data) / (time.perf_counter() - t0) / 1e6
    return out


def run(target: str, cases: int, seed: int, hang_s: float, replay: int | None, full_every: int) -> Result:
    result = Result(target)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "extra.toml"
        for i in ([replay] if replay is not None else range(cases)):
            rng = random.Random(f"{seed}:{target}:{i}")
            if target == "nmea":
                kind, fn, args = draw_nmea(rng)
            elif target == "mag":
                kind, fn, args = draw_mag(rng)
            else:
                kind, fn, args = draw_config(rng, path, full=i % full_every == 0)
            run_case(result, i, kind, fn, args, hang_s, verbose=replay is not None)
    result.wall_s = time.perf_counter() - t0
    if replay is None:
        result.throughput_mbps = throughput(target)
    return result


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return ""


def table(results: list[Result]) -> str:
    head = ("target", "cases", "exceptions escaped", "hangs", "properties violated", "max case",
            "bytes in", "dropped + rejected", "accounted", "valid recovered / expected", "MB/s random (worst)")
    rows = [head]
    for r in results:
        s = r.stats
        if r.target == "config":
            data = ("-", "-", "-", f"{s['ok']} loaded, {s['error']} key/table named, {s['not_toml']} not TOML")
        else:
            data = (_size(s["bytes"]), f"{_size(s['dropped_bytes'])} + {_size(s['rejected_bytes'])}",
                    "every byte" if r.violated == 0 else "see problems", f"{s['recovered']} / {s['expected']}")
        tp = r.throughput_mbps
        speed = f"{tp['random']:.0f} ({tp['dollar flood']:.2f})" if tp else "-"
        rows.append((r.target, str(r.cases), str(r.escaped), str(r.hangs), str(r.violated), f"{r.max_case_s:.2f} s",
                     *data, speed))
    widths = [max(len(row[k]) for row in rows) for k in range(len(head))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for r in results:
        lines.append("")
        lines.append(f"{r.target}: {r.wall_s:.0f} s; cases by kind: " + ", ".join(f"{k} {n}" for k, n in
                                                                               sorted(r.kinds.items())))
        counters = {k: v for k, v in sorted(r.stats.items()) if k not in ("bytes", "expected", "recovered")}
        lines.append(f"  totals: {counters}")
        if r.throughput_mbps:
            lines.append("  throughput MB/s: " + ", ".join(f"{k} {v:.2f}" for k, v in r.throughput_mbps.items()))
        for what, (i, _) in r.problems.items():
            lines.append(f"  PROBLEM {what} -- first at case {i} (replay: tools/fuzz.py --targets {r.target} "
                         f"--replay {i})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=100_000, help="cases per target (default 10^5)")
    ap.add_argument("--targets", default="nmea,mag,config", help="comma-separated: nmea, mag, config")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hang-s", type=float, default=10.0, help="a case running longer is a hang")
    ap.add_argument("--full-every", type=int, default=10,
                    help="every Nth config file goes through the whole load_settings (4 ms); the others through "
                         "the build of the file alone, the step of load_settings that validates it")
    ap.add_argument("--replay", type=int, help="run only this case number, verbosely")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGALRM, _alarm)
    results = [run(target, args.cases, args.seed, args.hang_s, args.replay, args.full_every)
               for target in args.targets.split(",")]
    return report(results, args.replay is not None, args.json, table)


def report(results: list, verbose: bool, as_json: bool, render) -> int:
    """Print the results (with the problems' tracebacks when ``verbose``) as ``render``'s
    table or as JSON; the exit code: 0 only if nothing escaped, hung or broke a property."""
    if verbose:
        for result in results:
            for what, (_, tb) in result.problems.items():
                print(what, tb, sep="\n")
    if as_json:
        print(json.dumps([{
            "target": r.target, "cases": r.cases, "exceptions_escaped": r.escaped, "hangs": r.hangs,
            "properties_violated": r.violated, "max_case_s": r.max_case_s, "wall_s": r.wall_s,
            "stats": dict(r.stats), "kinds": dict(r.kinds), "throughput_mbps": r.throughput_mbps,
            "problems": {what: i for what, (i, _) in r.problems.items()},
        } for r in results], indent=1))
    else:
        print(render(results))
    return 0 if all(r.escaped == r.violated == r.hangs == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
