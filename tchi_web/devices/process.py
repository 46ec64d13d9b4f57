"""The servo loop in a process of its own, for hosts that also serve web pages.

A thread shares Python's GIL with everything else in its process; a web server encoding scene
updates for many browsers then delays the haptic loop by milliseconds. `LoopProcess` runs the
device and `ServoLoop` in a spawned child process, which first imports the modules that
registered device schemes or object types in the parent (extensions). The child publishes
every tick into shared memory: one row of `STATE_DTYPE` (the recording's `COLUMNS` plus the
loop's own figures) behind a `Seqlock`, and the tick start times in a `PeriodRing`. The parent
sends typed commands (`SetTarget`, `SetLimits`, ...) through a queue the child polls every
`COMMAND_POLL_TICKS` ticks. The child also writes the recording (`Record`), so that a session
is recorded tick by tick whatever the parent is busy with. The child never runs unwatched
(`_ParentWatch`): when its parent dies (SIGKILL, a crash, the OOM killer) Linux sends it SIGTERM
(``PR_SET_PDEATHSIG``), and it also checks its parent's pid every `COMMAND_POLL_TICKS` ticks;
either way the loop commands t_min, closes the device and the process exits. `LoopProcess`
offers the parts of `ServoLoop` the app uses:
``state``, ``stats``, ``target``, ``period``, ``recent_periods``, ``set_target``,
``release_hand``, ``send``, ``start`` and ``stop``.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import multiprocessing as mp
import os
import queue
import signal
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.sharedctypes import Synchronized
from pathlib import Path
from typing import Any

import numpy as np

from tchi_web.core import Geometry, HardwareSpec, Strategy, TensionLimits, VecLike
from tchi_web.devices.protocol import DeviceInfo
from tchi_web.devices.realtime import RING_TICKS, PeriodRing, priority_granted
from tchi_web.devices.recording import (
    COLUMNS,
    LAYERS,
    MODES,
    Mode,
    Recorder,
    RecordingError,
    TickState,
    tick_values,
)
from tchi_web.devices.registry import DeviceError, open_device, parse_device_uri
from tchi_web.devices.registry import extension_modules as device_extensions
from tchi_web.devices.servo import LoopStats, ServoGroup, ServoLoop, held_off_message
from tchi_web.haptics.objects import extension_modules as object_extensions
from tchi_web.haptics.render import Region
from tchi_web.haptics.scene import (
    TOUCH_RADIUS_M,
    ContactMetrics,
    ContactTotals,
    HapticStep,
    contact_totals,
)

__all__ = [
    "STATE_DTYPE",
    "Effective",
    "LoopCommand",
    "LoopFinger",
    "LoopProcess",
    "PlaceFinger",
    "Record",
    "ReleaseHand",
    "ResetMetrics",
    "Seqlock",
    "SetGeometry",
    "SetLimits",
    "SetRegions",
    "SetStrategy",
    "SetTarget",
    "Stop",
]

SITES = 12
"""The shared row keeps the dwell time of this many points: the back's candidate sites."""
COMMAND_POLL_TICKS = 20
"""The child takes queued commands every this many ticks (20 ms at 1 kHz)."""
READ_PATIENCE_S = 0.002
"""A reader retries a row the writer is busy with for up to this long (s), then keeps the last
consistent row it read."""

STATE_DTYPE = np.dtype(
    [(c.name, c.dtype) for c in COLUMNS]
    + [
        ("gain", "<f8"),
        ("safe", "u1"),
        ("ticks", "<u8"),
        ("missed", "<u8"),
        ("stale", "<u8"),
        ("link_lost", "u1"),
        ("fifo", "u1"),
        ("recoveries", "<u8"),
        ("held_off_s", "<f8"),
        ("running", "u1"),
        ("path_m", "<f8"),
        ("peak_n", "<f8"),
        ("impulse_ns", "<f8"),
        ("contact_s", "<f8"),
        ("touched_s", "<f8", (SITES,)),
    ]
)
"""The shared row: a tick's `COLUMNS`, its ramp gain and safe flag, the loop's counters, and
the finger's `ContactMetrics` since the last `ResetMetrics` (path m, peak N, impulse N·s,
contact s, and the time near each of the back's candidate sites, s)."""


class Seqlock:
    """One row of a numpy structured type in shared memory, one writer, many readers.

    The writer makes the sequence odd, writes, and makes it even again; a reader copies the row
    and keeps the copy only if the sequence was even and unchanged around it. A reader never
    returns a row the writer was in the middle of: while the writer is busy (or stopped half
    way) it retries for ``READ_PATIENCE_S``, then returns the last consistent row it read
    (None if it never read one).
    """

    def __init__(self, dtype: np.dtype, ctx: Any = None):
        ctx = ctx or mp.get_context("spawn")
        self.dtype = dtype
        self.buffer = ctx.RawArray("B", dtype.itemsize)
        self.sequence: Synchronized = ctx.RawValue("Q", 0)
        self._last: np.void | None = None

    def __getstate__(self) -> dict:
        return {"dtype": self.dtype, "buffer": self.buffer, "sequence": self.sequence}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state, _last=None)

    @property
    def _row(self) -> np.ndarray:
        return np.frombuffer(self.buffer, dtype=self.dtype)

    def write(self, values: tuple) -> None:
        """Publish one row (a tuple in the dtype's field order)."""
        row = self._row
        self.sequence.value += 1  # odd: writing
        row[0] = values
        self.sequence.value += 1  # even: done

    def read(self) -> np.void | None:
        """The newest consistent row (a copy), or None before the first write."""
        deadline = time.monotonic() + READ_PATIENCE_S
        row = self._row
        while True:
            before = self.sequence.value
            if before % 2 == 0:
                if before == 0:
                    return None
                copy = row[0].copy()
                if self.sequence.value == before:
                    self._last = copy
                    return copy
            if time.monotonic() > deadline:
                return self._last
            time.sleep(0)


@dataclass(frozen=True)
class Effective:
    """The settings the device is driven with: the servo process's, published once it opened
    the device and adopted its record (DEVICE_INFO), and again after every edit. The app, the
    CLI and the recording headers read these, never a copy of the scene file.

    Attributes:
        geometry, hardware, limits: as the loop uses them (m, N).
        info: the device's DEVICE_INFO record (None for a v1.0, simulated or replayed device).
        adopted: the fields taken from the device's record at start.
        note: why the last edit was not taken as it was ("" when it was).
    """

    geometry: Geometry
    hardware: HardwareSpec
    limits: TensionLimits
    info: DeviceInfo | None = None
    adopted: tuple[str, ...] = ()
    note: str = ""

    @classmethod
    def of(cls, loop: ServoLoop, note: str = "") -> Effective:
        device = loop.device
        return cls(
            loop.scene.geometry,
            loop.scene.hardware,
            loop.scene.limits,
            getattr(device, "info", None),
            tuple(getattr(device, "adopted", ())),
            note,
        )


# ------------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class LoopCommand(ABC):
    """A command from the app to the servo loop in the child process."""

    changes_settings = False
    """The child publishes the new `Effective` settings after the command."""
    whole = False
    """The command is the whole loop's (every device's), not one device's: it is applied to
    the `ServoGroup` when there are several."""

    @abstractmethod
    def apply(self, loop: ServoLoop) -> str | None:
        """Carry the command out on the loop (in the child, between ticks); a command that
        changes settings returns why the device kept something else ("" if nothing)."""


@dataclass(frozen=True)
class Stop(LoopCommand):
    """End the run (the loop's last command is t_min)."""

    whole = True

    def apply(self, loop: ServoLoop) -> None:
        loop.stop_event.set()


@dataclass(frozen=True)
class SetTarget(LoopCommand):
    """Move the position target and a simulated user's hand, m."""

    position: tuple[float, float, float]

    def apply(self, loop: ServoLoop) -> None:
        loop.set_target(self.position)


@dataclass(frozen=True)
class ReleaseHand(LoopCommand):
    """Give a simulated user's hand back to its script."""

    def apply(self, loop: ServoLoop) -> None:
        loop.release_hand()


@dataclass(frozen=True)
class SetGeometry(LoopCommand):
    """New base lengths."""

    geometry: Geometry
    changes_settings = True

    def apply(self, loop: ServoLoop) -> str:
        loop.set_geometry(self.geometry)
        return ""


@dataclass(frozen=True)
class SetLimits(LoopCommand):
    """New tension limits (N) and hardware."""

    limits: TensionLimits
    hardware: HardwareSpec
    changes_settings = True

    def apply(self, loop: ServoLoop) -> str:
        return loop.set_limits(self.limits, self.hardware)


@dataclass(frozen=True)
class SetStrategy(LoopCommand):
    """How an infeasible force is mapped."""

    strategy: Strategy

    def apply(self, loop: ServoLoop) -> None:
        loop.set_strategy(self.strategy)


@dataclass(frozen=True)
class SetRegions(LoopCommand):
    """New compliance regions (applied once the finger is off the skin)."""

    regions: tuple[Region, ...]

    def apply(self, loop: ServoLoop) -> None:
        loop.set_regions(self.regions)


@dataclass(frozen=True)
class PlaceFinger(LoopCommand):
    """Put a simulated finger at a point, at rest, m."""

    position: tuple[float, float, float]

    def apply(self, loop: ServoLoop) -> None:
        loop.place_finger(self.position)


@dataclass(frozen=True)
class ResetMetrics(LoopCommand):
    """Start the finger's `ContactMetrics` again (a training trial starts)."""

    def apply(self, loop: ServoLoop) -> None:
        for observer in loop.observers:
            if isinstance(observer, _Metrics):
                observer.metrics.reset()


@dataclass(frozen=True)
class Record(LoopCommand):
    """Record every tick from now on to ``path`` (a ``.tchi``, its header holding ``meta``),
    ending the recording under way; ``path`` None ends it."""

    path: str | None
    meta: dict | None = None
    whole = True

    def apply(self, loop: ServoLoop) -> None:
        if loop.recorder is not None:
            try:
                loop.recorder.close()
                loop.recorder = None
            except OSError as exc:  # its last rows could not be written: say so
                loop.drop_recorder(exc)
        if self.path is not None:
            loop.stats.record_error = ""
            objects = [o.name for o in loop.scene.objects]
            try:
                loop.recorder = Recorder(self.path, objects=objects, meta=self.meta)
            except (OSError, RecordingError) as exc:  # the loop runs on regardless; say why
                loop.recorder = None
                loop.stats.record_error = str(exc)


# ---------------------------------------------------------------------------------- child


class _Metrics:
    """The servo process's observer that feeds every tick to a `ContactMetrics`."""

    def __init__(self, metrics: ContactMetrics):
        self.metrics = metrics

    def __call__(self, tick: TickState) -> None:
        self.metrics.observe(tick.step.t, tick.step)


PR_SET_PDEATHSIG = 1
"""Linux's prctl option: the signal a process gets when its parent dies."""


def die_with_parent() -> bool:
    """Ask Linux to send this process SIGTERM when its parent dies (``PR_SET_PDEATHSIG``);
    whether it could (not on other systems: the parent's pid is also watched, `_ParentWatch`)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class _ParentWatch:
    """The servo process's guard against running unwatched: SIGTERM (also sent by Linux when
    the parent dies, `die_with_parent`) halts the loop, a parent whose pid changed (the child
    was re-parented: the parent is gone) halts it too, and SIGINT is left to the parent (a
    Ctrl-C in a terminal reaches the whole process group; the parent sends `Stop`)."""

    def __init__(self, parent_pid: int):
        self.parent_pid = parent_pid
        self.loop: ServoLoop | ServoGroup | None = None
        self.signalled = False
        self.orphaned = False
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, self._terminate)
        if hasattr(signal, "SIGXFSZ"):  # a file size limit fails the recording, not the loop
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        die_with_parent()

    def _terminate(self, signum: int, frame: Any) -> None:
        self.signalled = True  # only flags: a lock taken here could deadlock
        if self.loop is None:  # still starting: nothing is commanded yet, so go at once
            raise SystemExit(0)
        self.loop.halt()

    def check(self, loop: ServoLoop | ServoGroup) -> None:
        """Every `COMMAND_POLL_TICKS` ticks: halt the loop if the parent is gone."""
        if self.signalled or os.getppid() != self.parent_pid:
            self.orphaned = self.orphaned or os.getppid() != self.parent_pid
            loop.halt()


def _child(
    parent_pid: int,
    modules: list[str],
    scene_path: str,
    uris: dict[str, str],
    mode: Mode,
    rate_hz: float,
    states: list[Seqlock],
    periods: Any,
    commands: Any,
    replies: Any,
) -> None:
    from tchi_web.haptics.scene import load_scene

    watch = _ParentWatch(parent_pid)
    if os.getppid() != parent_pid:  # the parent died before the guard was set
        return
    try:
        for module in modules:  # extensions registered in the parent: register them here too
            importlib.import_module(module)
        scene = load_scene(scene_path)
        several = len(scene.devices) > 1
        views = [scene.for_device(name) for name in uris] if several else [scene]
        ring = PeriodRing(np.frombuffer(periods, dtype=np.float64))
        loops = []
        for view, uri in zip(views, uris.values(), strict=True):
            device = open_device(uri, view, rate_hz=rate_hz)
            device.open()  # fail here, before "ready", if the device does not answer
            loops.append(ServoLoop(device, view, mode=mode, rate_hz=rate_hz, periods=ring))
        sites = scene.anatomy.sites if scene.anatomy is not None else {}
        names = list(sites)[:SITES]
        points = np.array([sites[n]["skin"] for n in names], dtype=float).reshape(-1, 3)
        metrics = []
        for loop in loops:
            metrics.append(ContactMetrics(points, names, TOUCH_RADIUS_M))
            loop.observers.append(_Metrics(metrics[-1]))
        runner: ServoLoop | ServoGroup = (
            ServoGroup(loops, clearance_m=scene.clearance_m) if several else loops[0]
        )
        watch.loop = runner
        if watch.signalled:
            runner.halt()
        touched = np.zeros(SITES)
    except Exception as exc:  # any failure to start is reported to the parent, which raises
        replies.put(("error", f"{type(exc).__name__}: {exc}"))
        return
    objects = ["", *(o.name for o in scene.objects)]

    def row(k: int, tick: TickState, running: bool) -> tuple:
        loop, m = loops[k], metrics[k]
        st = loop.stats
        touched[: len(m.touched)] = m.touched
        clearance = runner.clearance[k] if isinstance(runner, ServoGroup) else math.nan
        return (
            *tick_values(tick, objects, k, clearance),
            tick.gain,
            tick.safe,
            st.ticks,
            st.missed,
            st.stale,
            st.link_lost,
            priority_granted(st.priority),
            st.recoveries,
            st.held_off_s,
            running,
            m.path_m,
            m.peak_n,
            m.impulse_ns,
            m.contact_s,
            touched,
        )

    reported = [""]  # the recording's failure last told to the parent

    def publish(owner: ServoLoop | ServoGroup) -> None:
        if owner.stats.ticks % COMMAND_POLL_TICKS == 0:
            watch.check(owner)
            if owner.stats.record_error != reported[0]:
                reported[0] = owner.stats.record_error
                replies.put(("record", reported[0]))
            try:
                while True:
                    k, command = commands.get_nowait()
                    note = command.apply(owner if command.whole else loops[k])
                    if command.changes_settings:
                        replies.put(("settings", (k, Effective.of(loops[k], note or ""))))
            except queue.Empty:
                pass
        for k, loop in enumerate(loops):
            if loop.state is not None:
                states[k].write(row(k, loop.state, True))

    runner.after_tick = publish  # type: ignore[assignment]
    replies.put(("ready", [Effective.of(loop) for loop in loops]))
    runner.run()  # its last command is t_min, and it closes (disables) every device
    if runner.recorder is not None:
        with contextlib.suppress(OSError):  # the loop's last flush is done: nothing is lost
            runner.recorder.close()
    for k, loop in enumerate(loops):
        if loop.state is not None:
            states[k].write(row(k, loop.state, False))
    if watch.orphaned or os.getppid() != parent_pid:  # nobody reads the replies: go at once
        os._exit(0)
    ended = next((loop.stats.message for loop in loops if loop.stats.message), "")
    if several and ended:
        failed = next(n for n, loop in zip(uris, loops, strict=True) if loop.stats.message)
        ended = f"{failed}: {ended}"
    replies.put(("done", ended))


class LoopProcess:
    """`ServoLoop` in a spawned process (see the module docstring); with several devices, one
    `ServoGroup` of them in that process, each device's tick published in its own row.

    The process's own ``state``, ``stats``, ``metrics``, ``send``... are its first device's;
    `finger` gives the same for any device.

    Args:
        scene_path: the scene file the child loads (the parent draws its own copy).
        device: device URI, or each device's (the scene's device name -> URI, in the scene's
            order); the child opens them.
        mode, rate_hz: as for `ServoLoop`.
        start: the (first) fingertip's start, world, m (the target until one is set).
        objects: the scene's object names, in order (to name the touched object).
    """

    def __init__(
        self,
        scene_path: str | Path,
        device: str | Mapping[str, str],
        *,
        mode: Mode = "force",
        rate_hz: float = 1000.0,
        start: VecLike = (0.0, 0.3, 0.0),
        objects: Sequence[str] = (),
    ):
        uris = {"tchi": device} if isinstance(device, str) else dict(device)
        for uri in uris.values():
            parse_device_uri(uri)  # a bad URI is an error now, not in the child
        ctx = mp.get_context("spawn")
        self.names = list(uris)
        self.period = 1.0 / rate_hz
        self.target = (float(start[0]), float(start[1]), float(start[2]))
        self._objects = ["", *objects]
        self._states = [Seqlock(STATE_DTYPE, ctx) for _ in uris]
        self._periods = ctx.RawArray("d", RING_TICKS + 1)
        self._ring = PeriodRing(np.frombuffer(self._periods, dtype=np.float64))
        self._commands = ctx.Queue()
        self._replies = ctx.Queue()
        self._process = ctx.Process(
            target=_child,
            name="tchi-servo",
            daemon=True,
            args=(
                os.getpid(),
                sorted({*device_extensions(), *object_extensions()}),
                str(scene_path),
                uris,
                mode,
                rate_hz,
                self._states,
                self._periods,
                self._commands,
                self._replies,
            ),
        )
        self._message = ""
        self.record_error = ""
        """Why the servo process's recording stopped ("" while it records), after `refresh`."""
        self.effectives: list[Effective | None] = [None] * len(uris)
        """Each device's effective settings (`Effective`), once started; `refresh` reads the
        newer ones the servo process published after an edit."""
        self._fingers = [LoopFinger(self, k) for k in range(len(uris))]

    @property
    def effective(self) -> Effective | None:
        """The first device's effective settings."""
        return self.effectives[0]

    def finger(self, k: int) -> LoopFinger:
        """Device number ``k``'s part of the loop, with this class's interface."""
        return self._fingers[k]

    def start(
        self, timeout_s: float = 30.0, *, cancelled: Callable[[], bool] | None = None
    ) -> None:
        """Start the child; raises `DeviceError` if it cannot open a device. ``cancelled``
        (say, a signal came) is asked every 50 ms meanwhile: if True, the child is stopped and
        `start` returns with `effective` None."""
        self._process.start()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                kind, message = self._replies.get(timeout=0.05)
                break
            except queue.Empty:
                if cancelled is not None and cancelled():
                    self._process.terminate()  # it exits at once, or halts the loop (t_min)
                    self._process.join(5)
                    return
                if time.monotonic() > deadline or not self._process.is_alive():
                    self._process.kill()
                    raise DeviceError("the servo process did not start") from None
        if kind == "error":
            self._process.join(5)
            raise DeviceError(message.split(": ", 1)[-1])
        self.effectives = list(message)

    def refresh(self) -> Effective | None:
        """Take what the servo process published since (new `Effective` settings, why it
        ended); returns the first device's newest settings."""
        try:
            while True:
                kind, message = self._replies.get_nowait()
                if kind == "settings":
                    k, effective = message
                    self.effectives[k] = effective
                elif kind == "record":
                    self.record_error = message
                elif kind == "done" and message:
                    self._message = message
        except queue.Empty:
            pass
        return self.effectives[0]

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (its last command is t_min) and wait for the child."""
        if self._process.is_alive():
            self._commands.put((0, Stop()))
            self._process.join(timeout)
        if self._process.is_alive():
            self._process.kill()

    def send(self, command: LoopCommand, device: int = 0) -> None:
        """Queue a command for device number ``device`` (or the whole loop, `LoopCommand.whole`),
        applied within `COMMAND_POLL_TICKS` ticks."""
        self._commands.put((device, command))

    def set_target(self, position: VecLike) -> None:
        self._fingers[0].set_target(position)
        self.target = self._fingers[0].target

    def release_hand(self) -> None:
        self.send(ReleaseHand())

    @property
    def state(self) -> TickState | None:
        return self._state(0)

    def _state(self, k: int) -> TickState | None:
        r = self._states[k].read()
        if r is None:
            return None

        def vec(a: str, b: str, c: str) -> tuple[float, float, float]:
            return (float(r[a]), float(r[b]), float(r[c]))

        code = int(r["object"])
        step = HapticStep(
            t=float(r["t"]),
            position=vec("x", "y", "z"),
            proxy=vec("proxy_x", "proxy_y", "proxy_z"),
            desired=vec("fd_x", "fd_y", "fd_z"),
            rendered=vec("fr_x", "fr_y", "fr_z"),
            tensions=vec("t1", "t2", "t3"),
            feasible=bool(r["feasible"]),
            in_contact=bool(r["in_contact"]),
            depth=float(r["depth"]),
            object=self._objects[code] if code < len(self._objects) else "",
            layer=LAYERS[int(r["layer"])],
        )
        return TickState(
            step=step,
            lengths=vec("L1", "L2", "L3"),
            mode=MODES[int(r["mode"])],
            gain=float(r["gain"]),
            safe=bool(r["safe"]),
            faults=int(r["faults"]),
            seq=int(r["seq"]),
        )

    @property
    def clearance_m(self) -> float:
        """The first device's least distance to another device's cables at its last tick, m
        (NaN with one device or before the first tick)."""
        return self._clearance(0)

    def _clearance(self, k: int) -> float:
        r = self._states[k].read()
        return math.nan if r is None else float(r["clearance"])

    @property
    def stats(self) -> LoopStats:
        return self._stats(0)

    def _stats(self, k: int) -> LoopStats:
        r = self._states[k].read()
        dead = self._process.pid is not None and not self._process.is_alive()
        lost = dead or any(
            row is not None and bool(row["link_lost"])
            for row in (lock.read() for lock in self._states)
        )
        if lost and not self._message:
            self.refresh()
            self._message = self._message or self._ended()
        if r is None:
            return LoopStats(link_lost=lost, message=self._message if lost else "")
        faults = int(r["faults"])
        held_off_s = float(r["held_off_s"])
        held_off = ""
        if held_off_s > 0:
            code = int(r["object"])
            desired = math.hypot(float(r["fd_x"]), float(r["fd_y"]), float(r["fd_z"]))
            held_off = held_off_message(
                float(r["depth"]),
                self._objects[code] if code < len(self._objects) else "",
                desired,
                int(r["recoveries"]) == 0 and not faults,
            )
        return LoopStats(
            ticks=int(r["ticks"]),
            missed=int(r["missed"]),
            stale=int(r["stale"]),
            link_lost=lost,
            faults=[f"device fault 0x{faults:x}"] if faults else [],
            message=self._message if lost else "",
            priority="SCHED_FIFO" if r["fifo"] else "normal",
            recoveries=int(r["recoveries"]),
            held_off_s=held_off_s,
            held_off=held_off,
        )

    def _ended(self) -> str:
        """Why the servo process is gone, for a user."""
        code = self._process.exitcode
        if code is None:
            return "the servo process ended"
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            return f"the servo process was killed ({name})"
        return f"the servo process ended (exit status {code})"

    @property
    def alive(self) -> bool:
        """Whether the servo process runs (False before `start` and after it ended)."""
        return self._process.is_alive()

    @property
    def commanded_t_min(self) -> bool:
        """Whether the loop is running or ended as it should (its last command t_min): False
        when the servo process was killed or crashed."""
        return self._process.is_alive() or self._process.exitcode == 0

    def metrics(self, names: Sequence[str]) -> ContactTotals | None:
        return self._metrics(0, names)

    def _metrics(self, k: int, names: Sequence[str]) -> ContactTotals | None:
        """What finger ``k`` did since the last `ResetMetrics`, from every tick of the loop;
        ``names``: the scene's candidate sites, in order (None before the first tick)."""
        r = self._states[k].read()
        if r is None:
            return None
        return contact_totals(
            r["path_m"], r["peak_n"], r["impulse_ns"], r["contact_s"], list(names), r["touched_s"]
        )

    @property
    def pid(self) -> int | None:
        """The servo process's id (None before it starts)."""
        return self._process.pid

    def recent_periods(self, seconds: float) -> np.ndarray:
        """Periods between the child's tick starts of the last ``seconds``, s."""
        return self._ring.recent_periods(seconds, self.period)


class LoopFinger:
    """One device of a `LoopProcess`, with the process's interface (``state``, ``stats``,
    ``target``, ``send``, ``metrics``...) for that device; `start` and `stop` are the
    process's own, done by the first device's owner (these do nothing)."""

    def __init__(self, process: LoopProcess, k: int):
        self.process, self.k = process, k
        self.name = process.names[k]
        self.period = process.period
        self.target = process.target

    @property
    def effective(self) -> Effective | None:
        return self.process.effectives[self.k]

    @property
    def record_error(self) -> str:
        return self.process.record_error

    def start(self, timeout_s: float = 30.0, *, cancelled: Callable[[], bool] | None = None):
        """The process is started by its first device's owner."""

    def stop(self, timeout: float = 5.0) -> None:
        """The process is stopped by its first device's owner."""

    def refresh(self) -> Effective | None:
        self.process.refresh()
        return self.effective

    def send(self, command: LoopCommand) -> None:
        self.process.send(command, self.k)

    def set_target(self, position: VecLike) -> None:
        self.target = (float(position[0]), float(position[1]), float(position[2]))
        self.send(SetTarget(self.target))

    def release_hand(self) -> None:
        self.send(ReleaseHand())

    @property
    def state(self) -> TickState | None:
        return self.process._state(self.k)

    @property
    def stats(self) -> LoopStats:
        return self.process._stats(self.k)

    @property
    def clearance_m(self) -> float:
        return self.process._clearance(self.k)

    def metrics(self, names: Sequence[str]) -> ContactTotals | None:
        return self.process._metrics(self.k, names)

    @property
    def alive(self) -> bool:
        return self.process.alive

    @property
    def commanded_t_min(self) -> bool:
        return self.process.commanded_t_min

    @property
    def pid(self) -> int | None:
        return self.process.pid

    def recent_periods(self, seconds: float) -> np.ndarray:
        return self.process.recent_periods(seconds)
