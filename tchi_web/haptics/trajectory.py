"""Fingertip trajectories (CSV ``t,x,y,z`` in s and m) and the rows `simulate` writes."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from tchi_web.haptics.scene import HapticStep

__all__ = ["SIMULATE_COLUMNS", "read_trajectory", "step_row"]

SIMULATE_COLUMNS = (
    "t", "x", "y", "z", "proxy_x", "proxy_y", "proxy_z",
    "fd_x", "fd_y", "fd_z", "fr_x", "fr_y", "fr_z", "t1", "t2", "t3",
    "feasible", "in_contact", "depth", "object", "layer",
)  # fmt: skip
"""Columns of a rendered step: time (s), fingertip and proxy (m), desired and rendered force
(N), tensions (N), flags (0/1), penetration depth (m), touched object and layer."""


def read_trajectory(path: str | Path) -> list[tuple[int, float, tuple[float, float, float]]]:
    """Read a trajectory CSV: header ``t,x,y,z``, then rows of finite numbers, time increasing.

    Returns ``(line number, t, (x, y, z))`` per row.

    Raises:
        ValueError: naming the file and the line of the first problem.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such trajectory file")
    samples = []
    with path.open(newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != ["t", "x", "y", "z"]:
            raise ValueError(f"{path}: line 1: the header must be t,x,y,z, got {header}")
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != 4:
                raise ValueError(f"{path}: line {line}: expected 4 values, got {len(row)}")
            try:
                t, x, y, z = (float(c) for c in row)
            except ValueError:
                raise ValueError(f"{path}: line {line}: not a number in {row}") from None
            if not all(math.isfinite(v) for v in (t, x, y, z)):
                raise ValueError(f"{path}: line {line}: values must be finite, got {row}")
            if samples and t <= samples[-1][1]:
                raise ValueError(
                    f"{path}: line {line}: time {t} s does not increase (previous "
                    f"{samples[-1][1]} s)"
                )
            samples.append((line, t, (x, y, z)))
    if not samples:
        raise ValueError(f"{path}: no samples after the header")
    return samples


def step_row(step: HapticStep) -> list:
    """One output row of `SIMULATE_COLUMNS` for a step."""
    return [
        step.t, *step.position, *step.proxy, *step.desired, *step.rendered, *step.tensions,
        int(step.feasible), int(step.in_contact), step.depth, step.object, step.layer,
    ]  # fmt: skip
