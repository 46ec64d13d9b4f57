"""What the commands share: the one-line usage error, the argument parser that raises it, the
arguments several commands take, and how a server is started and stopped."""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import time
from collections.abc import Callable, Sequence
from typing import Any, NoReturn, TypeVar

from tchi_web.core import TchiError

T = TypeVar("T")


class UsageError(TchiError):
    """Bad command-line input: reported as one line on stderr, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not argparse's usage block
        raise UsageError(f"{self.prog}: {message}")


def number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return value


def scene_argument(p: argparse.ArgumentParser, what: str = "") -> None:
    p.add_argument(
        "--scene",
        default=None,
        help=f"scene file {what + ' ' if what else ''}(default: the bundled back, back.toml; "
        "a bundled scene's name alone also works)",
    )


def mode_argument(p: argparse.ArgumentParser) -> None:
    from tchi_web.devices.recording import MODES

    p.add_argument(
        "--mode", choices=MODES, default="force", help="servo control mode (default force)"
    )


SIZE_UNITS = {"b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12}


def size_bytes(text: str) -> int | None:
    """A size such as "500MB", "5GB" or "2.5 GB" in bytes (SI prefixes); "none" is None."""
    if text.strip().lower() == "none":
        return None
    match = re.fullmatch(r"\s*([0-9.]+)\s*([kmgt]?b)\s*", text.lower())
    value = float(match[1]) * SIZE_UNITS[match[2]] if match and match[1].count(".") < 2 else 0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"not a size: {text!r} (say 500MB, 5GB or none)")
    return int(value)


def days_s(text: str) -> float | None:
    """A number of days in seconds; "none" is None."""
    if text.strip().lower() == "none":
        return None
    value = number(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"not a positive number of days: {text!r}")
    return value * 86400.0


def recording_arguments(p: argparse.ArgumentParser) -> None:
    from tchi_web.devices.recording import DEFAULT_RETENTION

    p.add_argument(
        "--recordings",
        default=None,
        help="folder of the session recordings (default: recordings in the data folder, "
        "$TCHI_WEB_DATA or ~/.local/share/tchi-web)",
    )
    p.add_argument(
        "--no-record",
        action="store_true",
        help="do not record the session from the start (the instructor can start it)",
    )
    p.add_argument(
        "--keep-size",
        type=size_bytes,
        default=DEFAULT_RETENTION.max_bytes,
        metavar="SIZE",
        help="keep the newest recordings up to this size in all, deleting older ones (default "
        "5GB; none keeps every size); a recording that alone grows past it stops",
    )
    p.add_argument(
        "--keep-days",
        type=days_s,
        default=DEFAULT_RETENTION.max_age_s,
        metavar="DAYS",
        help="delete recordings older than this (default 30; none keeps them)",
        dest="keep_age_s",
    )


def retention(args: argparse.Namespace):
    """The `Retention` of ``--keep-size`` and ``--keep-days``."""
    from tchi_web.devices.recording import Retention

    return Retention(max_bytes=args.keep_size, max_age_s=args.keep_age_s)


def server_arguments(p: argparse.ArgumentParser, port: int = 8080, *, mode: bool = True) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=port, help=f"port (default {port})")
    p.add_argument(
        "--instructor-token",
        default=None,
        help="token that unlocks the instructor role (default: random, printed)",
    )
    p.add_argument(
        "--lighting",
        choices=("image", "plain"),
        default="image",
        help="how the 3D view is lit (default image; plain for computers without a GPU, whose "
        "browsers draw with software WebGL)",
    )
    if mode:
        mode_argument(p)
        p.add_argument(
            "--rate",
            type=float,
            default=1000.0,
            help="the servo loop's rate, Hz (default 1000; stiff contact wants more)",
        )


class StopSignal:
    """SIGTERM and SIGINT, handled without a lock: a handler that took one
    (``threading.Event.set``) could wait forever for the lock its own thread holds inside
    ``Event.wait``, and the command would never stop.

    The first signal sets `signalled` and calls ``first`` (which must only assign flags, such as
    `ServoLoop.halt`); the main thread sees it within `POLL_S` (`wait`). A second signal calls
    ``second``: by default it raises ``KeyboardInterrupt`` in the main thread, at once.

    While `loading` (the command imports and checks its arguments, and has opened and created
    nothing yet) the first signal ends the process at once, exit 0: an exception raised there
    could be swallowed by a library's import (some catch ``BaseException`` around optional
    imports), and there is nothing to stop. `take` ends that time.
    """

    POLL_S = 0.05
    """`wait` looks at the flag this often, s: a signal stops a server within it."""

    def __init__(
        self,
        first: Callable[[], None] | None = None,
        *,
        second: Callable[[], None] | None = None,
    ) -> None:
        self.signalled = False
        self.loading = False
        self._first, self._second = first, second

        def handler(signum: int, frame: Any) -> None:
            if not self.signalled:
                self.signalled = True
                if self._first is not None:
                    self._first()
                if self.loading:
                    os.write(1, b"stopped before it started\n")
                    os._exit(0)
                return
            if self._second is not None:
                self._second()
            raise KeyboardInterrupt

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, handler)

    def take(self) -> None:
        """The command starts things now (a server, a device, a process): from here a signal
        only sets flags."""
        self.loading = False

    def arm(self, first: Callable[[], None]) -> None:
        """What the first signal does from now on; done at once if it came already (during
        the imports and checks before the command could act on it)."""
        self._first = first
        if self.signalled:
            first()

    def release(self) -> None:
        """Give SIGTERM and SIGINT back to Python's defaults, for a command that does not poll
        `signalled`; a signal that came already interrupts it now (``KeyboardInterrupt``)."""
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        if self.signalled:
            raise KeyboardInterrupt

    def on_second(self, second: Callable[[], None]) -> None:
        """What a second signal does (before ``KeyboardInterrupt``)."""
        self._second = second

    def wait(self, timeout: float | None = None) -> bool:
        """Until a signal came or ``timeout`` (s) passed; whether a signal came."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.signalled:
            left = (
                self.POLL_S if deadline is None else min(self.POLL_S, deadline - time.monotonic())
            )
            if left <= 0:
                break
            time.sleep(left)
        return self.signalled


def check_port(command: str, args: argparse.Namespace) -> None:
    """A bad --port (and a servo server's --rate) is a usage error."""
    if not 0 < args.port < 65536:
        raise UsageError(f"tchi-web {command}: --port must be 1-65535, got {args.port}")
    rate = getattr(args, "rate", None)
    if rate is not None:
        from tchi_web.devices.servo import RATE_RANGE_HZ

        low, high = RATE_RANGE_HZ
        if not (math.isfinite(rate) and low <= rate <= high):
            raise UsageError(
                f"tchi-web {command}: --rate must be {low:g}..{high:g} Hz, got {rate:g}"
            )


_INSTALLED: list[StopSignal] = []


def stop_signal(first: Callable[[], None] | None = None, *, loading: bool = False) -> StopSignal:
    """The process's one `StopSignal`, installed on first use, ``first`` armed.

    `tchi_web.cli.main` installs it ``loading`` before a long-running command imports
    anything: a signal then is never lost and ends the command at once, exit 0."""
    if not _INSTALLED:
        _INSTALLED.append(StopSignal())
        _INSTALLED[0].loading = loading
    stop = _INSTALLED[0]
    if first is not None:
        stop.arm(first)
    return stop


def listening(command: str, args: argparse.Namespace, make: Callable[[], Any]) -> tuple:
    """The server ``make`` builds on ``args.host``/``args.port``, and a `StopSignal`; a bad
    port or an address in use is one line (exit 2)."""
    check_port(command, args)
    stop = stop_signal()  # before the server is built: a signal from now on stops it cleanly
    stop.take()
    try:
        server = make()
    except OSError as exc:
        where = f"{args.host}:{args.port}"
        raise UsageError(f"tchi-web {command}: cannot serve on {where} ({exc})") from None
    return server, stop


def scene_path(value: str | None):
    from tchi_web.haptics.scene import SCENES

    return SCENES / "back.toml" if value is None else value


def per_device(
    command: str,
    option: str,
    values: list[str] | None,
    names: Sequence[str],
    default: T,
    parse: Callable[[str], T],
) -> dict[str, T]:
    """Each of a scene's devices' value of a repeatable option (``--device``, ``--target``):
    ``NAME=VALUE`` for one device (NAME as the scene's ``[[devices]]`` names it), a bare VALUE
    for every device not named, and ``default`` for the rest; each value given is ``parse``d
    (a `TchiError` naming the problem), nothing is opened.

    Raises:
        UsageError: a NAME the scene does not have, a device given twice, or a value that does
            not parse (naming the option and the device).
    """
    from tchi_web.devices.recording import device_labels

    named: dict[str, str] = {}
    bare: str | None = None
    for value in values or []:
        name, sep, rest = value.partition("=")
        if sep and name in names:
            if name in named:
                raise UsageError(f"tchi-web {command}: {option} gives {name!r} twice")
            named[name] = rest
        elif sep and not any(c in name for c in ":/?,"):
            raise UsageError(
                f"tchi-web {command}: {option} {value!r}: the scene has no device {name!r} "
                f"(its devices: {', '.join(names)})"
            )
        elif bare is not None:
            raise UsageError(
                f"tchi-web {command}: {option} given twice without a name; use NAME=VALUE "
                f"for each of {', '.join(names)}"
            )
        else:
            bare = value
    out: dict[str, T] = {}
    for name, label in zip(names, device_labels(names), strict=True):
        given = named.get(name, bare)
        try:
            out[name] = default if given is None else parse(given)
        except TchiError as exc:
            where = f" ({label})" if label else ""
            raise UsageError(f"tchi-web {command}: {option}{where}: {exc}") from None
    return out


def device_uris(command: str, values: list[str] | None, scene, default: str) -> dict[str, str]:
    """Each of the scene's devices' URI from ``--device`` values (`per_device`), each checked
    against the registry (nothing is opened); ``default`` for a device not given."""
    from tchi_web.devices.registry import parse_device_uri

    def check(uri: str) -> str:
        parse_device_uri(uri)
        return uri

    return per_device(command, "--device", values, scene.device_names, default, check)


def device_choice(command: str, args: argparse.Namespace, default: str | None = None):
    """``serve``'s and ``train``'s ``--device`` values (`device_uris`) as the app takes them:
    None (each device's default), or the scene's device name -> URI.

    Raises:
        UsageError: as `device_uris`; SceneError: a scene that does not load.
    """
    from tchi_web.haptics.scene import load_scene

    if args.device is None and default is None:
        return None
    scene = load_scene(scene_path(args.scene))
    fallback = default or ("sim?script=palpate" if scene.anatomy is not None else "sim")
    return device_uris(command, args.device, scene, fallback)
