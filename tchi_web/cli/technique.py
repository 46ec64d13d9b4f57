"""Measure the palpation technique of a recording (press forces, pressing speed, dwell at each
segment-side, the search order; with two fingers the left-right force difference per level),
and with --reference compare it with an expert's recording: coverage of the expert's pressed
points, force-profile error after dynamic time warping, peak force ratio, order agreement.
"""

from __future__ import annotations

import argparse
import json
import sys

from tchi_web.cli.common import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the student's recording (.tchi)")
    p.add_argument("--reference", default=None, help="the expert's recording (.tchi)")
    p.add_argument(
        "--finger", default=None, help="the finger (device name) to measure (default: every one)"
    )
    p.add_argument("--json", action="store_true", help="print the figures as JSON")


def _traces(path: str, finger: str | None):
    from tchi_web.devices.recording import read_recording
    from tchi_web.training.technique import Trace

    recording = read_recording(path)
    if recording.warning:
        print(f"tchi-web technique: {recording.warning}", file=sys.stderr)
    if len(recording) < 2:
        raise UsageError(f"tchi-web technique: {path}: the recording has fewer than 2 rows")
    names = [d["name"] for d in recording.devices]
    if finger is not None and finger not in names:
        raise UsageError(
            f"tchi-web technique: --finger {finger!r} is not a device of {path} "
            f"(its devices: {', '.join(names)})"
        )
    chosen = [finger] if finger is not None else names
    return recording, [Trace.from_rows(recording.finger(n).data, n) for n in chosen]


def run(args: argparse.Namespace) -> int:
    from tchi_web.devices.recording import recorded_scene
    from tchi_web.training.exam import UNITS, unit_name
    from tchi_web.training.technique import compare_fingers, technique

    recording, traces = _traces(args.file, args.finger)
    scene, _ = recorded_scene(recording.meta)
    if scene.anatomy is None:
        raise UsageError(f"tchi-web technique: {args.file}: its scene has no back to palpate")
    sites = {unit_name(u): scene.anatomy.segment_point(*u)[0] for u in UNITS}
    mine = technique(traces, sites)
    out: dict = {"file": args.file, "fingers": [t.name for t in traces], **_technique_row(mine)}
    if args.reference is not None:
        _, theirs = _traces(args.reference, args.finger)
        if len(theirs) != len(traces):
            raise UsageError(
                f"tchi-web technique: {args.reference} has {len(theirs)} finger(s), "
                f"{args.file} {len(traces)}: give --finger"
            )
        out["reference"] = args.reference
        out.update(compare_fingers(traces, theirs, sites))
    if args.json:
        print(json.dumps(out))
        return 0
    print(_text(out))
    return 0


def _technique_row(t) -> dict:
    row = t.figures()
    row["force_median_n"] = row.pop("force_p50_n")
    return row


def _number(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _text(out: dict) -> str:
    from tchi_web.training.technique import comparison_text

    lines = [
        f"{out['file']}: {out['contact_s']:.1f} s in contact, press force 10th/median/90th "
        f"percentile {_number(out['force_p10_n'], '.2f')}/{_number(out['force_median_n'], '.2f')}"
        f"/{_number(out['force_p90_n'], '.2f')} N, peak {out['peak_force_n']:.2f} N",
        f"pressing speed (mean going in) {_number(out['press_speed_m_s'], '.3f')} m/s; near a "
        f"segment-side {_number(out['near_sites_share'], '.0%')} of the time in contact; "
        f"{len(out['order'])} segment-sides pressed",
    ]
    for level, v in out["left_right_difference_n"].items():
        lines.append(f"left - right mean force at {level}: {v:+.2f} N")
    if "reference" in out:
        lines.append(f"{out['reference']}: {comparison_text(out)}")
    return "\n".join(lines)
