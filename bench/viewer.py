"""The session viewer on long sessions: open, seek, plot decimation, memory, exports.

    python bench/viewer.py [--minutes 10] [--hour] [--folder DIR]

Makes a ``--minutes`` long 1 kHz session of the scripted palpation with ``tchi-web simulate``
(600,000 rows for 10 minutes; the time it takes is reported), and with ``--hour`` a 60-minute one
(the 10-minute rows six times over, the clock running on: opening and seeking do not depend on
what the rows hold). For each review:

1. Open to the first frame's data: the header, mapping the rows, the scene and the display and
   read-out of the first row (target under 1 s), from disk (the file's pages dropped from the
   cache first; the first open in the process also loads the scene's meshes) and cached; then
   what the page shows next: the events, the three plots decimated and the trail. The baseline
   in the same process reads every row into memory first, as the reader did before it mapped
   the file.
2. Seek: the server's work for one scrub to a random time (the row, the display, the read-out)
   over 1000 seeks, median and 99th percentile (target under 20 ms).
3. Plot decimation: the three Figure 7 plots, min/max per pixel, of the whole review and of a
   10 s range.
4. Memory: RSS growth from before opening to after the first frame's data, against the file's
   size (target under 3x).
5. Exports: CSV and MCAP of the whole review, and the HTML replay of 10 s at 15 frames per s.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tchi_web.app.viewer import Review, export_html, plot_curves, trail
from tchi_web.devices.recording import MAGIC, read_recording
from tchi_web.devices.review import export_mcap


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def first_frame(path: Path) -> Review:
    """What the viewer sends first: the scene and the recording at its first row."""
    review = Review.open(path)
    review.display(0)
    review.readout(0)
    return review


def whole_page(review: Review) -> None:
    """What follows the first frame: the events, the three plots decimated and the trail."""
    review.__dict__.pop("events", None)  # found again, not cached
    len(review.events)
    plot_curves(review, 0.0, review.duration_s)
    trail(review, review.rows(0.0, review.duration_s))


def read_everything(path: Path) -> int:
    """The baseline: every row copied into memory before anything is shown."""
    rec = read_recording(path)
    rows = np.array(rec.data)  # a copy of the whole file
    return int(rows["in_contact"].sum())


def timed(work, repeat: int = 1) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        work()
        best = min(best, time.perf_counter() - t0)
    return best


def drop_cache(path: Path) -> None:
    """Ask the kernel to forget the file's pages (so opening reads from disk where it can)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def report(path: Path, label: str, folder: Path) -> None:
    size = path.stat().st_size
    print(f"\n## {label}: {path.name}, {size / 1e6:.1f} MB")
    drop_cache(path)
    before = rss_bytes()
    t0 = time.perf_counter()
    review = first_frame(path)
    cold_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    whole_page(review)
    cold_rest = time.perf_counter() - t0
    grown = rss_bytes() - before
    warm_first = timed(lambda: first_frame(path), 3)
    warm_rest = timed(lambda: whole_page(review), 3)
    baseline = timed(lambda: (read_everything(path), whole_page(first_frame(path))), 1)
    print(f"rows {len(review.t):,}, {review.duration_s:.0f} s, {len(review.events):,} events")
    print(
        f"open to the first frame's data: {1e3 * cold_first:.0f} ms from disk, "
        f"{1e3 * warm_first:.0f} ms cached (target < 1000 ms)"
    )
    print(
        f"then the events, plots and trail: {1e3 * cold_rest:.0f} ms from disk, "
        f"{1e3 * warm_rest:.0f} ms cached; the whole page {1e3 * (warm_first + warm_rest):.0f} ms"
        f" against {1e3 * baseline:.0f} ms reading every row first "
        f"({baseline / (warm_first + warm_rest):.1f}x)"
    )
    print(f"memory: RSS grew {grown / 1e6:.1f} MB = {grown / size:.2f}x the file (target < 3x)")
    rng = np.random.default_rng(1)
    costs = []
    for t in rng.uniform(0.0, review.duration_s, 1000):
        t0 = time.perf_counter()
        k = review.row_at(float(t))
        review.display(k)
        review.readout(k)
        costs.append(time.perf_counter() - t0)
    ms = 1e3 * np.array(costs)
    print(
        f"seek: median {np.median(ms):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms, "
        f"max {ms.max():.3f} ms (target < 20 ms)"
    )
    whole = timed(lambda: plot_curves(review, 0.0, review.duration_s), 3)
    ten = timed(lambda: plot_curves(review, 100.0, 110.0), 3)
    print(
        f"plot decimation (3 plots x 3 series, 400 px): whole review {1e3 * whole:.1f} ms, "
        f"a 10 s range {1e3 * ten:.2f} ms"
    )
    rec = review.recording
    out = folder / f"{path.stem}.csv"
    t_csv = timed(lambda: rec.to_csv(out))
    print(f"export CSV: {t_csv:.1f} s, {out.stat().st_size / 1e6:.0f} MB")
    out = folder / f"{path.stem}.mcap"
    messages = 0

    def mcap() -> None:
        nonlocal messages
        messages = export_mcap(rec, out)

    t_mcap = timed(mcap)
    print(
        f"export MCAP: {t_mcap:.1f} s, {messages:,} messages, {out.stat().st_size / 1e6:.0f} MB "
        f"({messages / t_mcap / 1e3:.0f} k messages/s)"
    )
    out = folder / f"{path.stem}.html"
    t_html = timed(lambda: export_html(review, out, 100.0, 110.0))
    print(
        f"export HTML replay of 10 s at 15 fps: {t_html:.1f} s, {out.stat().st_size / 1e6:.1f} MB"
    )
    for p in folder.glob(f"{path.stem}.*"):
        if p.suffix != ".tchi":
            p.unlink()


def hour_from(ten: Path, out: Path) -> None:
    """A 60-minute review: the 10-minute rows six times, the clock running on."""
    rec = read_recording(ten)
    raw = ten.read_bytes()
    header = raw[: len(raw) - len(rec) * rec.data.itemsize]
    assert header.startswith(MAGIC)
    span = float(rec.data["t"][-1] - rec.data["t"][0]) + 0.001
    with open(out, "wb") as f:
        f.write(header)
        for k in range(6):
            rows = np.array(rec.data)
            rows["t"] += k * span
            f.write(rows.tobytes())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--hour", action="store_true", help="also a 60-minute session")
    parser.add_argument("--folder", type=Path, default=None)
    args = parser.parse_args()
    folder = args.folder or Path(tempfile.mkdtemp(prefix="tchi-bench-viewer-"))
    folder.mkdir(parents=True, exist_ok=True)
    ten = folder / f"palpation-{args.minutes:g}min.tchi"
    if not ten.exists():
        seconds = 60.0 * args.minutes
        t0 = time.perf_counter()
        command = [
            "simulate",
            "--scene",
            "back.toml",
            "--duration",
            f"{seconds:g}",
            "--out",
            str(ten),
        ]
        subprocess.run(
            [sys.executable, "-m", "tchi_web", *command],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        spent = time.perf_counter() - t0
        print(
            f"tchi-web simulate: {seconds:g} s of review in {spent:.1f} s "
            f"({seconds / spent:.1f}x real time)"
        )
    report(ten, f"{args.minutes:g}-minute session", folder)
    if args.hour:
        hour = folder / "palpation-60min.tchi"
        if not hour.exists():
            hour_from(ten, hour)
        report(hour, "60-minute session", folder)


if __name__ == "__main__":
    main()
