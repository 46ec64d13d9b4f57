"""Start the servo loop and a viser server that shows the TCHI, its forces and the scene live in
the browser.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from tchi_web.cli.common import (
    listening,
    recording_arguments,
    scene_argument,
    scene_path,
    server_arguments,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    scene_argument(p)
    p.add_argument(
        "--device",
        default=None,
        help="device URI (default: the simulated fingertip; on a scene with the back, "
        "sim?script=palpate, the scripted palpation session)",
    )
    server_arguments(p)
    recording_arguments(p)


def serve_app(
    args: argparse.Namespace,
    command: str = "serve",
    *,
    panels: Sequence[Any] | None = None,
    **options: Any,
) -> int:
    """Serve the app until SIGTERM or SIGINT (exit 0) or a lost device link (exit 3); the
    panels installed packages name (``tchi_web.panels`` entry points) go below ``panels``."""
    from tchi_web.app.panels import DEFAULT_PANELS, extension_panels
    from tchi_web.app.server import TchiApp

    panels = (*(DEFAULT_PANELS if panels is None else panels), *extension_panels())

    app, done = listening(
        command,
        args,
        lambda: TchiApp(
            scene_path(args.scene),
            device=args.device,
            host=args.host,
            port=args.port,
            instructor_token=args.instructor_token,
            mode=args.mode,
            record=not args.no_record,
            recordings=args.recordings,
            lighting=args.lighting,
            panels=panels,
            **options,
        ),
    )
    app.start()
    print(f"tchi-web serving {app.station.scene.title} at {app.url}", flush=True)
    if app.trainer is not None:
        print(f"training results: {app.trainer.store.url}", flush=True)
    print(f"instructor token: {app.station.token}", flush=True)
    st = app.station
    if st.recording is not None:
        print(f"recording to {st.recording} (--no-record starts without)", flush=True)
    else:
        print(f"not recording; recordings are kept in {st.recordings}", flush=True)
    while not done.wait(0.2):
        if app.station.loop.stats.link_lost:
            print(
                f"tchi-web {command}: device link lost ({app.station.loop.stats.message}); cables "
                "commanded to t_min",
                file=sys.stderr,
            )
            app.stop()
            return 3
    app.stop()
    print("stopped: cables at t_min", flush=True)
    return 0


def run(args: argparse.Namespace) -> int:
    return serve_app(args)
