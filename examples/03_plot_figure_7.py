"""The paper's Figure 7 from a run: positions, Cartesian forces and cable tensions against time.

Runs ``tchi-web run`` on the virtual wall (the simulated user moves +y into the wall under force
control, as in the paper's experiment) for 3 s with ``--out fig7.csv``, then plots the three
panels with matplotlib into ``fig7.png``.

Run: python examples/03_plot_figure_7.py [--out fig7.png]
"""

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("fig7.png"), help="the figure (PNG)")
    args = parser.parse_args()
    data = Path(tempfile.mkdtemp()) / "fig7.csv"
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
            str(data),
        ],
        check=True,
    )
    rows = list(csv.DictReader(data.open()))
    t_ms = [1e3 * float(r["t"]) for r in rows]
    fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    panels = (
        ("7a. Fingertip positions (m)", ("x", "y", "z")),
        ("7b. Cartesian forces (N)", ("fr_x", "fr_y", "fr_z")),
        ("7c. Cable tensions (N)", ("t1", "t2", "t3")),
    )
    for ax, (title, keys) in zip(axes, panels, strict=True):
        for key in keys:
            ax.plot(t_ms, [float(r[key]) for r in rows], label=key)
        ax.set_title(title)
        ax.legend(loc="best")
    axes[-1].set_xlabel("time (ms)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    lowest = min(min(float(r[k]) for r in rows) for k in ("t1", "t2", "t3"))
    print(f"{len(rows)} ticks -> {args.out}; lowest tension {lowest:.3f} N")


if __name__ == "__main__":
    main()
