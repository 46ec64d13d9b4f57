"""Review a recorded session from Python, without the browser: events, curves, MCAP.

Makes 12 s of the scripted palpation of the back offline (``tchi-web simulate --out``), then
reviews it with `tchi_web.devices.review` as the session viewer does: counts its events by kind,
prints the first stretch where the desired force could not be rendered, decimates the tensions
to 200 buckets (min and max per bucket, no peak lost) and writes the session as MCAP, which
Foxglove opens.

Run: python examples/06_review_a_session.py [--folder DIR]
"""

import argparse
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from tchi_web.devices import envelope, export_mcap, find_events, read_recording


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=None, help="where to write the files")
    args = parser.parse_args()
    folder = args.folder or Path(tempfile.mkdtemp())
    path = folder / "palpation.tchi"
    command = ["simulate", "--scene", "back.toml", "--duration", "12", "--out", str(path)]
    subprocess.run([sys.executable, "-m", "tchi_web", *command], check=True, capture_output=True)
    recording = read_recording(path)  # mapped from the file, not read into memory
    events = find_events(recording)
    counts = Counter(e.kind for e in events)
    print(
        f"{len(recording)} rows, {recording.duration_s:.1f} s: "
        + ", ".join(f"{n} {kind}" for kind, n in counts.items())
    )
    first = next(e for e in events if e.kind == "infeasible")
    print(f"first infeasible stretch at {first.t:.3f} s (row {first.row}): {first.text}")
    d = recording.data
    tensions = np.column_stack([d["t1"], d["t2"], d["t3"]])
    t, env = envelope(d["t"], tensions, 200)
    print(
        f"tensions decimated to {len(t)} points per cable; range {env.min():.3f}.."
        f"{env.max():.3f} N, as in all {len(d)} rows: {tensions.min():.3f}..{tensions.max():.3f} N"
    )
    messages = export_mcap(recording, folder / "palpation.mcap", events=events)
    print(f"{messages} MCAP messages -> {folder / 'palpation.mcap'}")


if __name__ == "__main__":
    main()
