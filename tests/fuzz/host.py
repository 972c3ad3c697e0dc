"""Fuzz targets for the host's parsers: every file a user can hand the CLI.

    python -m tests.fuzz.host TARGET N SEED

A parser may refuse input only with its documented error (``RecordingError``, which names
the file and line); anything else it raises is a finding. Memory must stay flat over the
run (the process's peak RSS), and one input may not make the parser allocate more than
ALLOC_PER_BYTE times its size (sampled with tracemalloc on one input in SAMPLE_EVERY).
"""

from __future__ import annotations

import random
import resource
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

from host import datasets as ds
from host import eventlog, session
from tests.fuzz import mutate

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "myo-readings"
ALLOC_PER_BYTE = 2000  # a parsed row holds numpy arrays, lists and strings: far below this
ALLOC_FLOOR = 4 << 20  # what any parse may allocate, whatever the size (numpy, regexes)
SAMPLE_EVERY = 997
CHECKPOINTS = 10


class Finding(Exception):
    pass


def _gesture_seed() -> bytes:
    """The first rows of a real myo-readings gesture file (the format's own quirks)."""
    lines = (DATA / "12345-1" / "2.txt").read_text().splitlines()
    return ("\n".join(lines[:40]) + "\n").encode()


def _roam_seed() -> bytes:
    header = ",gt,time_elapsed,current_time,current_task," + ",".join(
        f"emg{i}" for i in range(8))
    rows = [header]
    for i in range(30):
        gt = (0, 1, 0, 2)[i // 8 % 4]
        emg = ",".join(str(30 + (i * 7 + c * 13) % 90) for c in range(8))
        rows.append(f"{i},{gt},{2.0 + 0.02 * i!r},{20230328142052470 + 20 * i},None,{emg}")
    return ("\n".join(rows) + "\n").encode()


def _session_seed(tmp: Path) -> bytes:
    g = tmp / "12345-1"
    g.mkdir()
    (g / "2.txt").write_bytes(_gesture_seed())
    s = session.load_any(g / "2.txt")
    return session.dumps(s).encode()


def _eventlog_seed() -> bytes:
    return (b"3:1200.250 I BOOT reset power-on, config ok\n"
            b"3:1300.000 W FAULT LOADCELL_SILENT no conversion for 60 ms\n"
            b"3:99999.999 E FAULT ENCODER moved 3 mm against the command\n"
            b"4:0.5 I CLEAR LOADCELL_SILENT\n")


class Parser:
    """One file format: the parser is handed the mutated bytes as a file."""

    def __init__(self, name: str, seed: Callable[[Path], bytes], parse: Callable[[Path], object],
                 suffix: str, tmp: Path) -> None:
        self.name = name
        self.parse = parse
        self.corpus = [seed(tmp)]
        self.path = tmp / f"input{suffix}"
        self.counts = {"parsed": 0, "refused": 0}

    def step(self, data: bytes) -> bool:
        self.path.write_bytes(data)
        lines = data.count(b"\n") + 1
        try:
            self.parse(self.path)
        except ds.RecordingError as e:
            if e.path != self.path or not 1 <= e.line <= lines + 1:  # +1: "after the end"
                raise Finding(f"RecordingError at {e.path}:{e.line} for a file of "
                              f"{lines} lines") from None
            self.counts["refused"] += 1
            return False
        self.counts["parsed"] += 1
        if len(self.corpus) < 64 and data not in self.corpus:
            self.corpus.append(data)  # parsed: a seed for later generations of mutations
        return True


def _eventlog_parse(path: Path) -> None:
    for line in path.read_bytes().decode("utf-8", "replace").splitlines():
        eventlog.parse(line)


class HostPackage(Parser):
    """A package folder (compact backend) into `orthosis evaluate`'s loader: refusals are
    `Refused` (exit 4); a package that loads must score a row."""

    def __init__(self, tmp: Path) -> None:
        from tests.fuzz import seeds

        src = seeds.make(tmp / "seeds") / "package"
        self.name = "host_package"
        self.dir = tmp / "package"
        self.dir.mkdir()
        self.manifest = (src / "manifest.json").read_bytes()
        self.forest = (src / "forest.bin").read_bytes()
        self.corpus = [self.manifest, self.forest]
        self.counts = {"parsed": 0, "refused": 0}

    def step(self, data: bytes) -> bool:
        from host import evaluate as ev

        forest = mutate.chance(500)  # this input is the forest file, else the manifest
        (self.dir / "manifest.json").write_bytes(self.manifest if forest else data)
        (self.dir / "forest.bin").write_bytes(data if forest else self.forest)
        try:
            pkg = ev.load_package(self.dir)
        except ev.Refused:
            self.counts["refused"] += 1
            return False
        p = pkg.score([1, 2, 3, 4, 5, 6, 7, 8])
        if not 0.0 <= p[1] <= 1.0:
            raise Finding(f"a loaded package scored {p}")
        self.counts["parsed"] += 1
        return True


def targets(tmp: Path, name: str = "") -> dict[str, Parser]:
    # load_any detects the format from the content: each seed steers it to one parser,
    # and mutations that change the detection are parsed by the other, as a user's would
    if name == "host_package":
        return {name: HostPackage(tmp)}
    return {
        "session": Parser("session", _session_seed, session.load_any, ".session.csv", tmp),
        "roam": Parser("roam", lambda t: _roam_seed(), session.load_any, ".csv", tmp),
        "gesture": Parser("gesture", lambda t: _gesture_seed(), session.load_any, ".txt",
                          tmp),
        "eventlog": Parser("eventlog", lambda t: _eventlog_seed(), _eventlog_parse, ".log",
                           tmp),
    }


TARGETS = ("session", "roam", "gesture", "eventlog", "host_package")


def _input(p: Parser) -> bytes:
    if mutate.chance(20):
        return mutate.noise(mutate.below(400))
    seed = mutate.pick(p.corpus)
    # one mutation half the time: deep enough into a line-based format to parse
    return mutate.mutate(seed, p.corpus, len(seed) * 2, 1 if mutate.chance(500) else 6)


def run(name: str, n: int, seed: int) -> tuple[int, str]:
    random.seed(seed)
    shm = Path("/dev/shm")  # opening a file on this machine's overlay /tmp costs ~0.7 ms
    with tempfile.TemporaryDirectory(dir=shm if shm.is_dir() else None) as d:
        tmp = Path(d)
        p = targets(tmp, name)[name]
        rss: list[int] = []
        worst = 0.0
        every = max(1, n // CHECKPOINTS)
        t0 = time.perf_counter()
        data = b""
        for i in range(n):
            data = _input(p)
            sample = i % SAMPLE_EVERY == 0
            try:
                if sample:
                    tracemalloc.start()
                try:
                    p.step(data)
                finally:
                    if sample:
                        peak = tracemalloc.get_traced_memory()[1]
                        tracemalloc.stop()
                if sample:
                    bound = ALLOC_FLOOR + ALLOC_PER_BYTE * len(data)
                    worst = max(worst, peak / max(len(data), 1))
                    if peak > bound:
                        raise Finding(f"{peak} bytes allocated for a {len(data)}-byte file")
            except Exception as e:
                kind = "" if isinstance(e, Finding) else f"uncaught {type(e).__name__}: "
                return 1, (f"FAIL {name} seed={seed} i={i} {kind}{e} {data[:600].hex()}")
            if i % every == every - 1:
                rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
        us = (time.perf_counter() - t0) / max(n, 1) * 1e6
    counts = " ".join(f"{k}={v}" for k, v in sorted(p.counts.items()))
    growth = rss[-1] - rss[0] if rss else 0
    line = (f"FUZZ {name} n={n} seed={seed} us={us:.1f} rss_kb={rss[0] if rss else 0}"
            f"..{rss[-1] if rss else 0} alloc_per_byte<={worst:.0f} {counts}")
    if growth > 16384:  # KB: the peak grew by 16 MB over the run
        return 1, f"FAIL {name} seed={seed} memory grew {growth} KB over the run\n{line}"
    return 0, line


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] not in TARGETS:
        print(f"usage: python -m tests.fuzz.host {{{','.join(TARGETS)}}} N SEED")
        sys.exit(2)
    rc, out = run(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
    print(out)
    sys.exit(rc)
