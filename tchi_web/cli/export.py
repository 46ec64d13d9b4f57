"""Write a recording's rows between --from and --to (s from its start) as CSV, as MCAP (one topic
per stream, JSON schemas: Foxglove opens it), or as a self-contained HTML file replaying the 3D
scene with no server.
"""

from __future__ import annotations

import argparse
import math
import sys

from tchi_web.cli.common import (
    UsageError,
    number,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the recording (.tchi)")
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--csv", default=None, help="write CSV here")
    out.add_argument("--mcap", default=None, help="write MCAP here")
    out.add_argument("--html", default=None, help="write the HTML replay here")
    p.add_argument("--from", dest="t_from", type=number, default=None, help="start, s")
    p.add_argument("--to", dest="t_to", type=number, default=None, help="end, s")
    p.add_argument("--fps", type=number, default=15.0, help="HTML replay frames per s (15)")


def run(args: argparse.Namespace) -> int:
    from tchi_web.app.viewer import ExportFormat, Review, export_recording
    from tchi_web.devices.recording import read_recording

    if not (math.isfinite(args.fps) and 1 <= args.fps <= 60):
        raise UsageError(f"tchi-web export: --fps must be 1..60, got {args.fps:g}")
    recording = read_recording(args.file)
    if recording.warning:
        print(f"tchi-web export: {recording.warning}", file=sys.stderr)
    if len(recording) == 0:
        raise UsageError(f"tchi-web export: {args.file}: the recording has no rows")
    duration = recording.duration_s
    a = 0.0 if args.t_from is None else args.t_from
    b = duration if args.t_to is None else args.t_to
    if not (0.0 <= a <= duration):
        raise UsageError(f"tchi-web export: --from must be 0..{duration:.3f} s, got {a:g}")
    if b < a:
        raise UsageError(f"tchi-web export: --to ({b:g} s) must not be before --from ({a:g} s)")
    kind: ExportFormat = "csv" if args.csv else "mcap" if args.mcap else "html"
    out = args.csv or args.mcap or args.html
    n = export_recording(Review.open(args.file), out, kind, a, b, fps=args.fps)
    what = {"csv": "rows", "mcap": "messages", "html": "frames"}[kind]
    print(f"{n} {what} ({a:.3f}-{min(b, duration):.3f} s) -> {out}")
    return 0
