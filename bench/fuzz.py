"""Long fuzzing runs of every parser that takes outside input (the suite's fuzzers are bounded).

The targets are those of ``tests/test_fuzz.py``:

- frames: `decode` of random and mutated frames, and the same bytes through the serial
  `StreamDecoder` in random pieces;
- scene files: mutated text and edited trees written back as TOML;
- trajectory CSVs;
- recordings, cut and mutated, read and written out as CSV;
- damaged training-store files.

Each target runs until it has done ``--frames`` or ``--files`` cases. A finding is an input that
raises anything but the documented error; one is written to ``out/fuzz/`` and reported. For each
target it prints the cases, the cases per second and the findings, and for the stream decoder
the largest buffer it held. Last it prints the process's RSS before and after (flat memory: no
growth beyond the first cases).

Run: python bench/fuzz.py [--frames 1000000] [--files 10000] [--seed 1]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import resource
import sys
import tempfile
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fuzzing import FRAME_SEEDS, SCENE_SEEDS, mutate, scene_variant, toml_text

from tchi_web.devices.protocol import (
    CRC,
    HEADER,
    MAX_PAYLOAD,
    Command,
    DeviceInfo,
    FrameError,
    LinkStats,
    Sample,
    SequenceTracker,
    StreamDecoder,
    decode,
)
from tchi_web.devices.recording import Recorder, RecordingError, TickState, read_recording
from tchi_web.haptics.scene import HapticStep, SceneError, load_scene
from tchi_web.haptics.trajectory import TrajectoryError, read_trajectory
from tchi_web.training.store import StoreError, open_store

ROOT = Path(__file__).resolve().parents[1]
FINDINGS = ROOT / "out" / "fuzz"


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Target:
    def __init__(self, name: str):
        self.name, self.cases, self.findings, self.start = name, 0, 0, time.perf_counter()

    def finding(self, data: bytes, exc: BaseException) -> None:
        self.findings += 1
        FINDINGS.mkdir(parents=True, exist_ok=True)
        path = FINDINGS / f"{self.name.replace(' ', '-')}-{self.findings}.bin"
        path.write_bytes(data)
        if self.findings <= 3:
            print(f"  FINDING in {self.name}: {type(exc).__name__}: {exc} (input: {path})")
            traceback.print_exception(exc, limit=-3)

    def report(self, extra: str = "") -> None:
        seconds = time.perf_counter() - self.start
        print(
            f"{self.name}: {self.cases:,} cases in {seconds:.1f} s ({self.cases / seconds:,.0f}"
            f"/s), {self.findings} findings{extra}"
        )


def frames(n: int, rng: random.Random) -> None:
    target = Target("frames")
    stream = StreamDecoder()
    tracker = SequenceTracker(stats=LinkStats())
    biggest = 0
    limit = HEADER.size + MAX_PAYLOAD + CRC.size
    while target.cases < n:
        pick = rng.random()
        if pick < 0.6:
            data = mutate(rng.choice(FRAME_SEEDS), rng)
        elif pick < 0.8:
            data = rng.randbytes(rng.randint(0, 300))
        else:
            data = rng.choice(FRAME_SEEDS)
        try:
            frame = decode(data)
            tracker.accept(frame.seq)
            for unpack in (Sample.unpack, Command.unpack, DeviceInfo.unpack):
                with contextlib.suppress(FrameError):
                    unpack(frame.payload)
        except FrameError:
            pass
        except Exception as exc:  # a finding: anything but the documented error
            target.finding(data, exc)
        try:
            for cut in range(0, len(data), 17):
                stream.feed(data[cut : cut + 17])
            biggest = max(biggest, len(stream._buffer))
            if biggest > limit:
                raise AssertionError(f"the stream decoder holds {biggest} bytes")
        except Exception as exc:
            target.finding(data, exc)
        target.cases += 1
    target.report(f"; the stream decoder's buffer peaked at {biggest} bytes (one frame: {limit})")


def scenes(n: int, rng: random.Random, folder: Path) -> None:
    target = Target("scene files")
    path = folder / "fuzz.toml"
    while target.cases < n:
        seed = rng.choice(SCENE_SEEDS)
        if rng.random() < 0.5:
            text = mutate(seed.encode(), rng).decode("utf-8", "replace")
        else:
            text = toml_text(scene_variant(seed, rng))
        path.write_text(text)
        try:
            load_scene(path)
        except SceneError:
            pass
        except Exception as exc:
            target.finding(text.encode(), exc)
        target.cases += 1
    target.report()


def trajectories(n: int, rng: random.Random, folder: Path) -> None:
    target = Target("trajectory CSVs")
    path = folder / "fuzz.csv"
    good = "t,x,y,z\n" + "".join(f"{k * 1e-3},-0.3,0.3,-0.3\n" for k in range(20))
    while target.cases < n:
        data = mutate(good.encode(), rng) if rng.random() < 0.8 else rng.randbytes(200)
        path.write_bytes(data)
        try:
            read_trajectory(path)
        except TrajectoryError:
            pass
        except Exception as exc:
            target.finding(data, exc)
        target.cases += 1
    target.report()


def recordings(n: int, rng: random.Random, folder: Path) -> None:
    target = Target("recordings")
    seed_path = folder / "seed.tchi"
    rec = Recorder(seed_path, objects=["wall"])
    for k in range(50):
        at, zero = (0.0, 0.3, 0.0), (0.0, 0.0, 0.0)
        step = HapticStep(t=k * 1e-3, position=at, proxy=at, desired=zero, rendered=zero,
                          tensions=(0.22,) * 3, feasible=True, in_contact=False)  # fmt: skip
        rec.append(TickState(step=step, lengths=(0.4, 0.6, 1.0), mode="force", gain=1.0))
    rec.close()
    seed = seed_path.read_bytes()
    path = folder / "fuzz.tchi"
    while target.cases < n:
        data = mutate(seed, rng) if rng.random() < 0.7 else seed[: rng.randint(0, len(seed))]
        path.write_bytes(data)
        try:
            read_recording(path).to_csv(folder / "out.csv")
        except RecordingError:
            pass
        except Exception as exc:
            target.finding(data, exc)
        target.cases += 1
    target.report()


def stores(n: int, rng: random.Random, folder: Path) -> None:
    target = Target("store files")
    seed_path = folder / "seed.sqlite"
    open_store(f"sqlite:///{seed_path}").engine.dispose()
    seed = seed_path.read_bytes()
    while target.cases < n:
        case = Path(tempfile.mkdtemp(dir=folder)) / "fuzz.sqlite"
        data = mutate(seed, rng) if rng.random() < 0.7 else seed[: rng.randint(0, len(seed))]
        case.write_bytes(data)
        try:
            open_store(f"sqlite:///{case}").engine.dispose()
        except StoreError:
            pass
        except Exception as exc:
            target.finding(data, exc)
        for p in case.parent.iterdir():
            p.unlink()
        case.parent.rmdir()
        target.cases += 1
    target.report()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000, help="frame cases (1000000)")
    parser.add_argument(
        "--files", type=int, default=10_000, help="cases per file parser (10000; stores 1/10)"
    )
    parser.add_argument("--seed", type=int, default=1, help="random seed (1)")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    before = rss_mb()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        frames(args.frames, rng)
        scenes(args.files, rng, folder)
        trajectories(args.files, rng, folder)
        recordings(args.files, rng, folder)
        stores(max(1, args.files // 10), rng, folder)
    print(
        f"all: {time.perf_counter() - start:.0f} s; RSS {before:.0f} MB before, {rss_mb():.0f} MB"
        f" after (pid {os.getpid()})"
    )


if __name__ == "__main__":
    main()
