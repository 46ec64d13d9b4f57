"""Start the servo loop and a viser server that shows the TCHI, its forces and the scene live in
the browser.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

from tchi_web.cli.common import (
    device_choice,
    listening,
    recording_arguments,
    retention,
    scene_argument,
    scene_path,
    server_arguments,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    scene_argument(p)
    p.add_argument(
        "--device",
        action="append",
        default=None,
        help="device URI (default: the simulated fingertip; on a scene with the back, "
        "sim?script=palpate, the scripted palpation session); NAME=URI for one of the scene's "
        "devices (repeat it; a bare URI drives every device not named)",
    )
    server_arguments(p)
    recording_arguments(p)


def serve_app(
    args: argparse.Namespace,
    command: str = "serve",
    *,
    panels: Sequence[Any] | None = None,
    device: Any = None,
    **options: Any,
) -> int:
    """Serve the app until SIGTERM or SIGINT (exit 0), a lost device link (exit 3) or a device
    that keeps faulting (exit 4); the
    panels installed packages name (``tchi_web.panels`` entry points) go below ``panels``;
    ``device`` as `device_choice` gives it (default: from ``args``)."""
    from tchi_web.app.panels import DEFAULT_PANELS, extension_panels
    from tchi_web.app.server import TchiApp

    panels = (*(DEFAULT_PANELS if panels is None else panels), *extension_panels())
    if device is None:
        device = device_choice(command, args)

    app, done = listening(
        command,
        args,
        lambda: TchiApp(
            scene_path(args.scene),
            device=device,
            host=args.host,
            port=args.port,
            instructor_token=args.instructor_token,
            mode=args.mode,
            rate_hz=args.rate,
            record=not args.no_record,
            recordings=args.recordings,
            retention=retention(args),
            lighting=args.lighting,
            panels=panels,
            **options,
        ),
    )
    if not done.signalled:
        app.start(cancelled=lambda: done.signalled)
    if done.signalled:  # a signal during start-up
        app.stop()
        print("stopped: cables at t_min", flush=True)
        return 0
    _say_serving(app)

    def at_once() -> None:  # a second signal: the servo process commands t_min on SIGTERM
        pid = app.station.process.pid
        if pid is not None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGTERM)
        os._exit(130)

    done.on_second(at_once)
    return _serve_until_stopped(app, done, command)


def _serve_until_stopped(app: Any, done: Any, command: str) -> int:
    """Serve until a signal (exit 0) or the loop's end: a lost link (exit 3) or a device that
    keeps faulting (exit 4), said in one line and in every page."""
    while not done.wait(0.2):
        loop = app.station.process
        stats = loop.stats
        if stats.link_lost or stats.gave_up:
            message = stats.message
            if not loop.commanded_t_min:  # nobody commands the devices: their watchdogs do
                line = f"{message}; the device's watchdog holds the cables at t_min"
            elif stats.gave_up:
                line = f"{message}; cables commanded to t_min"
            else:
                line = f"device link lost ({message}); cables commanded to t_min"
            print(f"tchi-web {command}: {line}", file=sys.stderr)
            app.stop(farewell=("Device stopped", line))
            return 4 if stats.gave_up else 3
    app.stop()
    print("stopped: cables at t_min", flush=True)
    return 0


def _say_serving(app: Any) -> None:
    """What ``serve`` prints once it serves: where, the token, where it records and keeps."""
    st = app.station
    print(f"tchi-web serving {st.scene.title} at {app.url}", flush=True)
    if app.trainer is not None:
        print(f"training results: {app.trainer.store.url}", flush=True)
    print(f"instructor token: {st.token}", flush=True)
    if st.recording is not None:
        print(f"recording to {st.recording} (--no-record starts without)", flush=True)
    else:
        print(f"not recording; recordings are kept in {st.recordings}", flush=True)
    kept = "every recording" if st.retention is None else st.retention.describe()
    print(f"keeping {kept}, in {st.recordings} (--keep-size, --keep-days)", flush=True)
    if st.pruned:
        n = len(st.pruned)
        print(f"deleted {n} older recording{'' if n == 1 else 's'} beyond that", flush=True)


def run(args: argparse.Namespace) -> int:
    return serve_app(args)
