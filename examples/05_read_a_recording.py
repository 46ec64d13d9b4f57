"""Read a recording: every tick of a run as a numpy structured array, with its header.

Records three seconds of the simulated push into the wall (``tchi-web run --out push.tchi``),
reads it back with `read_recording` (a file cut short by a crash reads the same way, without its
partial last row), and summarises it from the columns: duration, contact, the largest rendered
force and the tension range; then writes the CSV export.

Run: python examples/05_read_a_recording.py [--folder DIR]
"""

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from tchi_web.devices import COLUMNS, read_recording


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=None, help="where to write the files")
    args = parser.parse_args()
    folder = args.folder or Path(tempfile.mkdtemp())
    path = folder / "push.tchi"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "tchi_web",
            "run",
            "--device",
            "sim?script=push",
            "--scene",
            "wall.toml",
            "--duration",
            "3",
            "--out",
            str(path),
        ],
        check=True,
        capture_output=True,
    )
    recording = read_recording(path)
    d = recording.data
    force = np.linalg.norm(np.column_stack([d["fr_x"], d["fr_y"], d["fr_z"]]), axis=1)
    tensions = np.concatenate([d["t1"], d["t2"], d["t3"]])
    print(
        f"{path.name}: {len(recording)} rows of {len(COLUMNS)} columns, "
        f"scene {recording.meta['scene']}"
    )
    print(
        f"{d['t'][-1]:.3f} s, {d['in_contact'].mean():.0%} in contact, "
        f"largest force {force.max():.2f} N"
    )
    print(f"tensions {tensions.min():.3f}..{tensions.max():.3f} N")
    recording.to_csv(folder / "push.csv")
    print("CSV ->", folder / "push.csv")


if __name__ == "__main__":
    main()
