"""The servo loop in a process of its own, the owner of every device's settings.

A thread shares Python's GIL with everything else in its process; a web server encoding scene
updates for many browsers then delays the haptic loop by milliseconds. `LoopProcess` runs the
devices and their `ServoGroup` in a spawned child process, which first imports the modules that
registered device schemes or object types in the parent (extensions).

What goes between the two:

- **every tick** (at most `PUBLISH_HZ` times a second), the child publishes each device's row
  into shared memory (`STATE_DTYPE`: the recording's `COLUMNS` plus the device's figures and
  the trial's `ContactMetrics`) and the loop's (`LOOP_DTYPE`), each behind a `Seqlock`, and
  the tick start times (every tick) into a
  `PeriodRing`;
- **commands** go the other way through a queue the child takes every `COMMAND_POLL_TICKS`
  ticks: the whole loop's (`LoopCommand`: `Stop`, `Record`, `SetRegions`, `ResetMetrics`) and
  one device's (`DeviceCommand`: `SetTarget`, `SetGeometry`, `SetLimits`...);
- **answers** come back on a second queue, read by a thread of the parent as they arrive: a
  device's settings are the child's, and an edit (`SetGeometry`, `SetLimits`, `SetStrategy`)
  is a request the child answers with what the device took (`Effective`, why it differs in
  ``note``), never a value the parent decides.

The child writes the recording (`Record`), its header from the devices as it drives them,
so that a session is recorded tick by tick whatever the parent is busy with. It never runs
unwatched (`_ParentWatch`): when its parent dies (SIGKILL, a crash, the OOM killer) Linux sends
it SIGTERM (``PR_SET_PDEATHSIG``), and it also checks its parent's pid every
`COMMAND_POLL_TICKS` ticks; either way the loop commands t_min, closes every device and the
process exits.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing.sharedctypes import Synchronized
from pathlib import Path
from typing import Any

import numpy as np

from tchi_web.core import Geometry, HardwareSpec, Strategy, TensionLimits, VecLike
from tchi_web.devices.guidance import Guide
from tchi_web.devices.protocol import DeviceInfo
from tchi_web.devices.realtime import RING_TICKS, PeriodRing, priority_granted
from tchi_web.devices.recording import (
    COLUMNS,
    Mode,
    Recorder,
    RecordingError,
    TickState,
    add_note,
    scene_meta,
    tick_of,
    tick_values,
)
from tchi_web.devices.registry import DeviceError, open_device, parse_device_uri
from tchi_web.devices.registry import extension_modules as device_extensions
from tchi_web.devices.servo import (
    DeviceStats,
    LoopStats,
    ServoGroup,
    ServoLoop,
    fault_names,
    held_off_message,
)
from tchi_web.haptics.findings import Finding
from tchi_web.haptics.objects import extension_modules as object_extensions
from tchi_web.haptics.render import Region
from tchi_web.haptics.scene import (
    FORCE_BINS,
    TOUCH_RADIUS_M,
    ContactMetrics,
    ContactTotals,
    DeviceSlot,
    contact_totals,
)

__all__ = [
    "LOOP_DTYPE",
    "STATE_DTYPE",
    "DeviceCommand",
    "DeviceLink",
    "Effective",
    "LoopCommand",
    "LoopProcess",
    "PlaceFinger",
    "Record",
    "ReleaseHand",
    "ResetMetrics",
    "Seqlock",
    "SetFindings",
    "SetGeometry",
    "SetGuide",
    "SetLimits",
    "SetRegions",
    "SetStrategy",
    "SetTarget",
    "Stop",
    "TrackPoints",
]

POINTS = 64
"""The shared row keeps the figures of this many points (`ContactMetrics`): the back's 12
candidate sites, or an exam's segments and sides (18 x 3)."""
COMMAND_POLL_TICKS = 20
"""The child takes queued commands every this many ticks (20 ms at 1 kHz)."""
PUBLISH_HZ = 1000.0
"""The child publishes the rows at most this often (every tick up to 1 kHz, every fourth at
4 kHz): the parent reads them 40 times a second, and at 4 kHz writing them every tick took
enough of each period to starve two emulators beside it on two cores."""
READ_PATIENCE_S = 0.002
"""A reader retries a row the writer is busy with for up to this long (s), then keeps the last
consistent row it read."""
ANSWER_POLL_S = 0.02
"""The parent's reader of the child's answers wakes at least this often (s) to see whether
it should stop."""

STATE_DTYPE = np.dtype(
    [(c.name, c.dtype) for c in COLUMNS]
    + [
        ("gain", "<f8"),
        ("safe", "u1"),
        ("stale", "<u8"),
        ("faults_seen", "<u2"),
        ("recoveries", "<u8"),
        ("bridged", "<u8"),
        ("held_off_s", "<f8"),
        ("link_lost", "u1"),
        ("gave_up", "u1"),
        ("path_m", "<f8"),
        ("peak_n", "<f8"),
        ("impulse_ns", "<f8"),
        ("contact_s", "<f8"),
        ("touched_s", "<f8", (POINTS,)),
        ("pressed_s", "<f8", (POINTS,)),
        ("first_s", "<f8", (POINTS,)),
        ("peak_near_n", "<f8", (POINTS,)),
        ("over", "<u4", (POINTS,)),
        ("force_hist", "<u4", (FORCE_BINS,)),
        ("impulse_near_ns", "<f8", (POINTS,)),
        ("near_s", "<f8"),
        ("pressed_in_m", "<f8"),
        ("pressing_in_s", "<f8"),
        ("guided", "u1"),
        ("ghost", "<f8", (3,)),
        ("guide_clock_s", "<f8"),
        ("guide_asked_ns", "<f8"),
        ("guide_rendered_ns", "<f8"),
    ]
)
"""A device's shared row: its tick's `COLUMNS`, its ramp gain and safe flag, its `DeviceStats`
(``faults_seen``: every fault bit of the run so far; the tick's ``faults`` are the fault now),
and the finger's `ContactMetrics` since the last `ResetMetrics` (path m, peak N, impulse N·s,
contact s, the force histogram, and per point tracked (`TrackPoints`: the back's candidate
sites by default) its dwell, press and first-press times (s), peak force (N) and presses over
its threshold), and the guidance towards an expert's path (`SetGuide`: whether there is
one, the ghost m, its clock s, the pull's impulse asked and rendered N·s)."""
LOOP_DTYPE = np.dtype(
    [("t", "<f8"), ("ticks", "<u8"), ("missed", "<u8"), ("fifo", "u1"), ("running", "u1")]
)
"""The loop's shared row: its last tick's time (s, the rows' clock), its ticks and missed
deadlines, whether it got real-time priority, whether it runs."""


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
    """A device's settings as the servo process drives it: its answer to the start (what it
    adopted from the device's record, DEVICE_INFO) and to every edit. The app, the CLI and the
    recording's header show these, never a copy the parent decided.

    Attributes:
        slot: the device's settings (geometry m, hardware, limits N, strategy, placement).
        info: the device's DEVICE_INFO record (None for a v1.0, simulated or replayed device).
        adopted: the fields taken from the device's record at start.
        note: why the device took something other than the edit asked ("" when it took it).
        request: the number of the edit this answers (`DeviceLink.send`; 0: the start).
    """

    slot: DeviceSlot
    info: DeviceInfo | None = None
    adopted: tuple[str, ...] = ()
    note: str = ""
    request: int = 0

    @classmethod
    def of(cls, loop: ServoLoop, note: str = "", request: int = 0) -> Effective:
        device = loop.device
        return cls(loop.scene.devices[0], device.info, tuple(device.adopted), note, request)


# ------------------------------------------------------------------------------- commands


class LoopCommand(ABC):
    """A command from the app to the whole servo loop (every device), in the child process."""

    @abstractmethod
    def apply(self, group: ServoGroup) -> None:
        """Carry the command out on the loop (in the child, between ticks)."""


class DeviceCommand(ABC):
    """A command from the app to one device's part of the loop, in the child process."""

    edits = False
    """An edit of the device's settings: the child answers it with the device's `Effective`."""

    @abstractmethod
    def apply(self, loop: ServoLoop) -> str | None:
        """Carry the command out on the device's loop (in the child, between ticks); an edit
        returns why the device took something else ("" if it took it)."""


@dataclass(frozen=True)
class Stop(LoopCommand):
    """End the run (the loop's last command is t_min)."""

    def apply(self, group: ServoGroup) -> None:
        group.stop_event.set()


@dataclass(frozen=True)
class Record(LoopCommand):
    """Record every tick from now on to ``path`` (a ``.tchi``; its header the devices as the
    child drives them, `ServoGroup.header`, and ``meta``), ending the recording under way;
    ``path`` None ends it."""

    path: str | None
    meta: dict | None = None

    def apply(self, group: ServoGroup) -> None:
        if group.recorder is not None:
            try:
                group.recorder.close()
                group.recorder = None
            except OSError as exc:  # its last rows could not be written: say so
                group.drop_recorder(exc)
        if self.path is not None:
            group.stats.record_error = ""
            objects = [o.name for o in group.scene.objects]
            try:
                header = group.header(**(self.meta or {}))
                group.recorder = Recorder(self.path, objects=objects, meta=header)
            except (OSError, RecordingError) as exc:  # the loop runs on regardless; say why
                group.recorder = None
                group.stats.record_error = str(exc)


@dataclass(frozen=True)
class SetRegions(LoopCommand):
    """New compliance regions on every device's view of the scene (each applies them once its
    finger is off the skin)."""

    regions: tuple[Region, ...]

    def apply(self, group: ServoGroup) -> None:
        for loop in group.loops:
            loop.set_regions(self.regions)


@dataclass(frozen=True)
class ResetMetrics(LoopCommand):
    """Start every finger's `ContactMetrics` again (a training trial starts)."""

    def apply(self, group: ServoGroup) -> None:
        for loop in group.loops:
            for observer in loop.observers:
                if isinstance(observer, _Metrics):
                    observer.metrics.reset()


@dataclass(frozen=True)
class TrackPoints(LoopCommand):
    """Every finger's `ContactMetrics` from now on follows these points (at most `POINTS`):
    ``names``, ``points`` (N, 3) m, within ``radius_m``, pressing with ``press_n`` N, each with
    its tender threshold (N, inf: none); it starts from nothing."""

    names: tuple[str, ...]
    points: tuple[tuple[float, float, float], ...]
    radius_m: float
    press_n: float
    thresholds: tuple[float, ...]

    def apply(self, group: ServoGroup) -> None:
        for loop in group.loops:
            for observer in loop.observers:
                if isinstance(observer, _Metrics):
                    observer.metrics = ContactMetrics(
                        np.array(self.points[:POINTS]),
                        list(self.names[:POINTS]),
                        self.radius_m,
                        press_n=self.press_n,
                        thresholds=self.thresholds[:POINTS],
                    )


@dataclass(frozen=True)
class SetFindings(LoopCommand):
    """A patient's findings on every device's view of the scene (`Scene.set_findings`),
    applied once each finger is off the skin, as regions are."""

    findings: tuple[Finding, ...]

    def apply(self, group: ServoGroup) -> None:
        for loop in group.loops:
            loop.set_findings(self.findings)


@dataclass(frozen=True)
class SetGuide(DeviceCommand):
    """Guidance towards an expert's path (`Guide`) from the next tick: ``t_s`` (K,) s and
    ``points`` (K, 3) m of the reference, the pull's gain (N/m) and damping (N·s/m), the pace;
    an empty path: no guidance."""

    t_s: tuple[float, ...]
    points: tuple[tuple[float, float, float], ...]
    gain_n_per_m: float = 100.0
    damping_ns_per_m: float = 2.0
    pace: str = "expert"

    def apply(self, loop: ServoLoop) -> None:
        if not self.t_s:
            loop.set_guide(None)
            return
        loop.set_guide(
            Guide(
                np.array(self.t_s),
                np.array(self.points),
                gain_n_per_m=self.gain_n_per_m,
                damping_ns_per_m=self.damping_ns_per_m,
                pace=self.pace,  # type: ignore[arg-type]
            )
        )


@dataclass(frozen=True)
class SetTarget(DeviceCommand):
    """Move the position target and a simulated user's hand, m."""

    position: tuple[float, float, float]

    def apply(self, loop: ServoLoop) -> None:
        loop.set_target(self.position)


@dataclass(frozen=True)
class ReleaseHand(DeviceCommand):
    """Give a simulated user's hand back to its script."""

    def apply(self, loop: ServoLoop) -> None:
        loop.release_hand()


@dataclass(frozen=True)
class PlaceFinger(DeviceCommand):
    """Put a simulated finger at a point, at rest, m."""

    position: tuple[float, float, float]

    def apply(self, loop: ServoLoop) -> None:
        loop.place_finger(self.position)


@dataclass(frozen=True)
class SetGeometry(DeviceCommand):
    """New base lengths, m."""

    geometry: Geometry
    edits = True

    def apply(self, loop: ServoLoop) -> str:
        loop.set_geometry(self.geometry)
        return ""


@dataclass(frozen=True)
class SetLimits(DeviceCommand):
    """New tension limits (N) and hardware, as the device takes them."""

    limits: TensionLimits
    hardware: HardwareSpec
    edits = True

    def apply(self, loop: ServoLoop) -> str:
        return loop.set_limits(self.limits, self.hardware)


@dataclass(frozen=True)
class SetStrategy(DeviceCommand):
    """How an infeasible force is mapped."""

    strategy: Strategy
    edits = True

    def apply(self, loop: ServoLoop) -> str:
        loop.set_strategy(self.strategy)
        return ""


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
        self.loop: ServoGroup | None = None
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

    def watch(self, loop: ServoGroup) -> None:
        """The loop is built: a signal halts it from now on (at once if one came already)."""
        self.loop = loop
        if self.signalled:
            loop.halt()

    def check(self, loop: ServoGroup) -> None:
        """Every `COMMAND_POLL_TICKS` ticks: halt the loop if the parent is gone."""
        if self.signalled or os.getppid() != self.parent_pid:
            self.orphaned = self.orphaned or os.getppid() != self.parent_pid
            loop.halt()


@dataclass(frozen=True)
class _Shared:
    """What the two processes share: each device's row, the loop's row, the tick starts."""

    states: list[Seqlock]
    loop: Seqlock
    periods: Any

    @classmethod
    def make(cls, devices: int, ctx: Any) -> _Shared:
        states = [Seqlock(STATE_DTYPE, ctx) for _ in range(devices)]
        return cls(states, Seqlock(LOOP_DTYPE, ctx), ctx.RawArray("d", RING_TICKS + 1))

    @property
    def ring(self) -> PeriodRing:
        return PeriodRing(np.frombuffer(self.periods, dtype=np.float64))


def _open_group(
    modules: list[str], scene_path: str, uris: dict[str, str], mode: Mode, rate_hz: float, ring
) -> tuple[ServoGroup, list[_Metrics]]:
    """The child's loop: every device of the scene opened (a device that does not answer fails
    here, before "ready"), each with the trial's metrics as an observer."""
    from tchi_web.haptics.scene import load_scene

    for module in modules:  # extensions registered in the parent: register them here too
        importlib.import_module(module)
    scene = load_scene(scene_path)
    loops = []
    for view, uri in zip(scene.views(), uris.values(), strict=True):
        device = open_device(uri, view, rate_hz=rate_hz)
        device.open()
        loops.append(ServoLoop(device, view, mode=mode, rate_hz=rate_hz))
    sites = scene.anatomy.sites if scene.anatomy is not None else {}
    names = list(sites)[:POINTS]
    points = np.array([sites[n]["skin"] for n in names], dtype=float).reshape(-1, 3)
    metrics = []
    for loop in loops:
        metrics.append(_Metrics(ContactMetrics(points, names, TOUCH_RADIUS_M)))
        loop.observers.append(metrics[-1])
    return ServoGroup(loops, periods=ring), metrics


class _ChildSide:
    """The child's end of the loop: every tick it publishes the rows; every
    `COMMAND_POLL_TICKS` ticks it checks its parent, takes the commands and answers them."""

    def __init__(
        self,
        group: ServoGroup,
        metrics: list[_Metrics],
        shared: _Shared,
        commands: Any,
        replies: Any,
        watch: _ParentWatch,
    ):
        self.group, self.metrics, self.shared = group, metrics, shared
        self.commands, self.replies, self.watch = commands, replies, watch
        self.objects = ["", *(o.name for o in group.scene.objects)]
        self._points = np.zeros((6, POINTS))  # touched, pressed, first, peak near, over, impulse
        self.reported = ""  # the recording's failure last told to the parent
        self.publish_every = max(1, round(1.0 / (PUBLISH_HZ * group.period)))
        """The rows go to the parent every this many ticks (every tick up to `PUBLISH_HZ`)."""

    def after_tick(self, group: ServoGroup) -> None:
        ticks = group.stats.ticks
        if ticks % self.publish_every == 0:
            self.publish(running=True)
        if ticks % COMMAND_POLL_TICKS == 0:
            self.watch.check(group)
            if group.stats.record_error != self.reported:
                self.reported = group.stats.record_error
                self.replies.put(("record", self.reported))
            self._take_commands()

    def _take_commands(self) -> None:
        group = self.group
        try:
            while True:
                k, request, command = self.commands.get_nowait()
                if isinstance(command, LoopCommand):
                    command.apply(group)
                    continue
                loop = group.loops[k]
                note = command.apply(loop)
                if command.edits:
                    effective = Effective.of(loop, note or "", request)
                    self.replies.put(("settings", (k, effective)))
                    self._note_settings(loop, effective)
        except queue.Empty:
            pass

    def _note_settings(self, loop: ServoLoop, effective: Effective) -> None:
        """A device's settings changed during a recording: its notes say when and to what."""
        recorder = self.group.recorder
        if recorder is None or loop.state is None:
            return
        entry = scene_meta(self.group.scene, devices=[effective.slot])["devices"][0]
        entry.pop("device_info")
        text = f"{effective.slot.name}: settings changed" + (
            f" ({effective.note})" if effective.note else ""
        )
        with contextlib.suppress(OSError):
            add_note(recorder.path, loop.state.step.t, "settings", text, device=entry)

    def publish(self, *, running: bool) -> None:
        group, shared = self.group, self.shared
        for k, loop in enumerate(group.loops):
            if loop.state is not None:
                shared.states[k].write(self._row(k, loop, loop.state))
        st = group.stats
        shared.loop.write((group.t, st.ticks, st.missed, priority_granted(st.priority), running))

    def _row(self, k: int, loop: ServoLoop, tick: TickState) -> tuple:
        m, st = self.metrics[k].metrics, loop.stats
        rows, n = self._points, len(m.touched)
        rows[:, n:] = 0.0
        rows[0, :n], rows[1, :n], rows[2, :n] = m.touched, m.pressed, m.first
        rows[3, :n], rows[4, :n], rows[5, :n] = m.peak_near, m.over, m.impulse_near
        return (
            *tick_values(tick, self.objects, k, self.group.clearance[k]),
            tick.gain,
            tick.safe,
            st.stale,
            loop._faults_seen & 0xFFFF,
            st.recoveries,
            st.bridged,
            st.held_off_s,
            st.link_lost,
            st.gave_up,
            m.path_m,
            m.peak_n,
            m.impulse_ns,
            m.contact_s,
            *rows[:5],
            m.force_hist,
            rows[5],
            m.near_s,
            m.pressed_in_m,
            m.pressing_in_s,
            *_guide_values(loop.guide),
        )


def _guide_values(guide: Guide | None) -> tuple:
    if guide is None:
        return (False, (math.nan, math.nan, math.nan), 0.0, 0.0, 0.0)
    return (True, guide.last_ghost, guide.clock_s, guide.asked_ns, guide.rendered_ns)


def _child(
    parent_pid: int,
    modules: list[str],
    scene_path: str,
    uris: dict[str, str],
    mode: Mode,
    rate_hz: float,
    shared: _Shared,
    commands: Any,
    replies: Any,
) -> None:
    watch = _ParentWatch(parent_pid)
    if os.getppid() != parent_pid:  # the parent died before the guard was set
        return
    try:
        group, metrics = _open_group(modules, scene_path, uris, mode, rate_hz, shared.ring)
    except Exception as exc:  # any failure to start is reported to the parent, which raises
        replies.put(("error", f"{type(exc).__name__}: {exc}"))
        return
    watch.watch(group)
    side = _ChildSide(group, metrics, shared, commands, replies, watch)
    group.after_tick = side.after_tick
    objects = [o.name for o in group.scene.objects]
    replies.put(("ready", ([Effective.of(loop) for loop in group.loops], objects)))
    group.run()  # its last command is t_min, and it closes (disables) every device
    if group.recorder is not None:
        with contextlib.suppress(OSError):  # the loop's last flush is done: nothing is lost
            group.recorder.close()
    side.publish(running=False)
    if watch.orphaned or os.getppid() != parent_pid:  # nobody reads the replies: go at once
        os._exit(0)
    replies.put(("done", group.stats.message))


# --------------------------------------------------------------------------------- parent


class LoopProcess:
    """The servo loop of a scene's devices (a `ServoGroup`) in a spawned process (see the
    module docstring); ``devices`` holds each device's part, in the scene's order.

    Args:
        scene_path: the scene file the child loads (the parent draws its own copy).
        devices: each device's URI (the scene's device name -> URI, in the scene's order);
            the child opens them.
        mode, rate_hz: as for `ServoLoop`.
    """

    def __init__(
        self,
        scene_path: str | Path,
        devices: Mapping[str, str],
        *,
        mode: Mode = "force",
        rate_hz: float = 1000.0,
    ):
        uris = dict(devices)
        for uri in uris.values():
            parse_device_uri(uri)  # a bad URI is an error now, not in the child
        ctx = mp.get_context("spawn")
        self.period = 1.0 / rate_hz
        self._shared = _Shared.make(len(uris), ctx)
        self._ring = self._shared.ring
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
                self._shared,
                self._commands,
                self._replies,
            ),
        )
        self._message = ""
        self.record_error = ""
        """Why the servo process's recording stopped ("" while it records)."""
        self.objects: list[str] = [""]
        """The names behind the rows' object codes ("" first), from the child."""
        self.devices = [DeviceLink(self, k, name) for k, name in enumerate(uris)]
        """Each device's part of the loop, in the scene's order."""
        self._listeners: list[Callable[[int, Effective], None]] = []
        self._requests = 0
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None
        self._stopping = threading.Event()
        self._done = threading.Event()  # the child said why it ended, or is gone

    def subscribe(self, listener: Callable[[int, Effective], None]) -> None:
        """Call ``listener(k, effective)`` whenever the child answers an edit of device ``k``
        (on the parent's reader thread, as the answer arrives)."""
        self._listeners.append(listener)

    def start(
        self, timeout_s: float = 30.0, *, cancelled: Callable[[], bool] | None = None
    ) -> bool:
        """Start the child; raises `DeviceError` if it cannot open a device. ``cancelled``
        (say, a signal came) is asked every 50 ms meanwhile: if True, the child is stopped and
        `start` returns False. True once every device runs (each one's `DeviceLink.effective`
        set)."""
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
                    return False
                if time.monotonic() > deadline or not self._process.is_alive():
                    self._process.kill()
                    raise DeviceError("the servo process did not start") from None
        if kind == "error":
            self._process.join(5)
            raise DeviceError(message.split(": ", 1)[-1])
        effectives, self.objects = message
        self.objects = ["", *self.objects]
        for device, effective in zip(self.devices, effectives, strict=True):
            device._answered(effective)
        self._reader = threading.Thread(target=self._read_answers, name="tchi-answers", daemon=True)
        self._reader.start()
        return True

    def _read_answers(self) -> None:
        """The parent's reader: each answer as it comes, until the child is gone."""
        try:
            while not self._stopping.is_set():
                try:
                    kind, message = self._replies.get(timeout=ANSWER_POLL_S)
                except queue.Empty:
                    if not self._process.is_alive():
                        return
                    continue
                self._take(kind, message)
        except (EOFError, OSError):
            return
        finally:
            self._done.set()

    def _take(self, kind: str, message: Any) -> None:
        if kind == "settings":
            k, effective = message
            self.devices[k]._answered(effective)
            for listener in list(self._listeners):
                listener(k, effective)
        elif kind == "record":
            self.record_error = message
        elif kind == "done":
            self._message = message
            self._done.set()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (its last command is t_min) and wait for the child."""
        if self._process.is_alive():
            self.send(Stop())
            self._process.join(timeout)
        if self._process.is_alive():
            self._process.kill()
        self._stopping.set()
        if self._reader is not None:
            self._reader.join(1.0)

    def send(self, command: LoopCommand) -> None:
        """Queue a command for the whole loop, applied within `COMMAND_POLL_TICKS` ticks."""
        self._commands.put((-1, 0, command))

    def _send(self, k: int, command: DeviceCommand) -> int:
        with self._lock:
            self._requests += 1
            request = self._requests
        self._commands.put((k, request, command))
        return request

    @property
    def stats(self) -> LoopStats:
        """The loop's figures as the child publishes them (its ticks, missed deadlines and
        priority; rate and jitter are `recent_periods`'), and whether it ended and why."""
        r = self._shared.loop.read()
        dead = self._process.pid is not None and not self._process.is_alive()
        rows = [device.row() for device in self.devices]
        lost = dead or any(row is not None and bool(row["link_lost"]) for row in rows)
        gave_up = any(row is not None and bool(row["gave_up"]) for row in rows)
        if (lost or gave_up) and not self._message:
            self._done.wait(0.5)  # the child's last word, or its end
            self._message = self._message or self._ended()
        stats = LoopStats(
            link_lost=lost,
            gave_up=gave_up,
            message=self._message if lost or gave_up else "",
            record_error=self.record_error,
        )
        if r is not None:
            stats.ticks, stats.missed = int(r["ticks"]), int(r["missed"])
            stats.priority = "SCHED_FIFO" if r["fifo"] else "normal"
        return stats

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
    def time_s(self) -> float | None:
        """The loop's last tick's time, s from the start of its run (the recording's clock;
        None before the first tick)."""
        r = self._shared.loop.read()
        return None if r is None else float(r["t"])

    @property
    def alive(self) -> bool:
        """Whether the servo process runs (False before `start` and after it ended)."""
        return self._process.is_alive()

    @property
    def commanded_t_min(self) -> bool:
        """Whether the loop is running or ended as it should (its last command t_min): False
        when the servo process was killed or crashed."""
        return self._process.is_alive() or self._process.exitcode == 0

    @property
    def pid(self) -> int | None:
        """The servo process's id (None before it starts)."""
        return self._process.pid

    def recent_periods(self, seconds: float) -> np.ndarray:
        """Periods between the child's tick starts of the last ``seconds``, s."""
        return self._ring.recent_periods(seconds, self.period)


class DeviceLink:
    """One device's part of a `LoopProcess`: its settings as the child answered them
    (`effective`), its latest tick (`state`), its figures (`stats`), the trial's metrics, and
    the commands that go to it (`send`)."""

    def __init__(self, process: LoopProcess, k: int, name: str):
        self.process, self.k, self.name = process, k, name
        self.effective: Effective | None = None
        """The device's settings as the child drives it (None before the start)."""
        self.target: tuple[float, float, float] | None = None
        """Where the position target (and a simulated hand) was last sent, m."""
        self._answers = threading.Condition()

    def _answered(self, effective: Effective) -> None:
        with self._answers:
            self.effective = effective
            if self.target is None:
                s = effective.slot.start
                self.target = (float(s[0]), float(s[1]), float(s[2]))
            self._answers.notify_all()

    def send(self, command: DeviceCommand) -> int:
        """Queue a command for this device, applied within `COMMAND_POLL_TICKS` ticks; returns
        its number (an edit's answer carries it: `Effective.request`, `wait`)."""
        return self.process._send(self.k, command)

    def wait(self, request: int, timeout_s: float = 2.0) -> Effective | None:
        """The answer to edit number ``request`` once it came (None if none came in time)."""
        deadline = time.monotonic() + timeout_s
        with self._answers:
            while self.effective is None or self.effective.request < request:
                left = deadline - time.monotonic()
                if left <= 0 or not self.process.alive:
                    return None
                self._answers.wait(min(left, 0.05))
            return self.effective

    def set_target(self, position: VecLike) -> None:
        self.target = (float(position[0]), float(position[1]), float(position[2]))
        self.send(SetTarget(self.target))

    def release_hand(self) -> None:
        self.send(ReleaseHand())

    def row(self) -> np.void | None:
        """The device's newest shared row (None before its first tick)."""
        return self.process._shared.states[self.k].read()

    @property
    def state(self) -> TickState | None:
        r = self.row()
        return None if r is None else tick_of(r, self.process.objects)

    @property
    def clearance_m(self) -> float:
        """The device's least distance to another device's cables at its last tick, m (NaN
        alone, or before the first tick)."""
        r = self.row()
        return math.nan if r is None else float(r["clearance"])

    @property
    def stats(self) -> DeviceStats:
        """The device's figures as the child publishes them."""
        r = self.row()
        if r is None:
            return DeviceStats()
        fault = int(r["faults"])
        stats = DeviceStats(
            stale=int(r["stale"]),
            faults=fault_names(int(r["faults_seen"])),
            fault=fault,
            recoveries=int(r["recoveries"]),
            bridged=int(r["bridged"]),
            held_off_s=float(r["held_off_s"]),
            link_lost=bool(r["link_lost"]),
            gave_up=bool(r["gave_up"]),
        )
        if stats.held_off_s > 0:
            objects = self.process.objects
            code = int(r["object"])
            desired = math.hypot(float(r["fd_x"]), float(r["fd_y"]), float(r["fd_z"]))
            stats.held_off = held_off_message(
                float(r["depth"]),
                objects[code] if code < len(objects) else "",
                desired,
                stats.recoveries == 0 and not stats.faults,
            )
        return stats

    def guidance(self) -> dict[str, Any] | None:
        """The guidance as the servo process last published it: the ghost (m), its clock (s),
        the pull's impulse asked and rendered (N·s) and the rendered share (None: no guide)."""
        r = self.row()
        if r is None or not r["guided"]:
            return None
        asked, rendered = float(r["guide_asked_ns"]), float(r["guide_rendered_ns"])
        return {
            "ghost": tuple(float(c) for c in r["ghost"]),
            "clock_s": float(r["guide_clock_s"]),
            "asked_ns": asked,
            "rendered_ns": rendered,
            "share": rendered / asked if asked > 0 else None,
        }

    def metrics(self, names: Sequence[str]) -> ContactTotals | None:
        """What the finger did since the last `ResetMetrics`, from every tick of the loop;
        ``names``: the scene's candidate sites, in order (None before the first tick)."""
        r = self.row()
        if r is None:
            return None
        return contact_totals(
            r["path_m"],
            r["peak_n"],
            r["impulse_ns"],
            r["contact_s"],
            list(names),
            r["touched_s"],
            pressed=r["pressed_s"],
            first=r["first_s"],
            peak_near=r["peak_near_n"],
            over=r["over"],
            force_hist=r["force_hist"],
            impulse_near=r["impulse_near_ns"],
            near_s=r["near_s"],
            pressed_in_m=r["pressed_in_m"],
            pressing_in_s=r["pressing_in_s"],
        )
