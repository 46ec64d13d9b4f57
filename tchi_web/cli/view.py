"""Serve the session viewer: the first recording opens in every browser, the second (if given) is
overlaid for comparison; the recordings folder can be browsed.
"""

from __future__ import annotations

import argparse
import sys

from tchi_web.cli.common import (
    UsageError,
    listening,
    server_arguments,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="*", help="recordings (.tchi): one to view, a second to compare")
    server_arguments(p, 8081, mode=False)
    p.add_argument("--recordings", default=None, help="folder of recordings to browse")
    p.add_argument(
        "--store",
        default=None,
        help="results store URL where an instructor marks a recording as a case's reference "
        "(default: SQLite in the user's data directory)",
    )


def run(args: argparse.Namespace) -> int:
    from tchi_web.app.viewer import RecordingViewer

    if len(args.files) > 2:
        raise UsageError("tchi-web view: give at most two recordings (one and its comparison)")
    viewer, done = listening(
        "view",
        args,
        lambda: RecordingViewer(
            args.files,
            recordings=args.recordings,
            host=args.host,
            port=args.port,
            instructor_token=args.instructor_token,
            lighting=args.lighting,
            store=args.store,
        ),
    )
    for path in viewer.paths:
        warning = viewer.review(path).recording.warning
        if warning:
            print(f"tchi-web view: {warning}", file=sys.stderr)
    print(f"tchi-web viewing {', '.join(args.files) or viewer.folder} at {viewer.url}", flush=True)
    print(f"instructor token: {viewer.token}", flush=True)
    done.wait()
    viewer.stop()
    return 0
