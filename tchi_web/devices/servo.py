"""The servo loop: a fixed-rate thread that reads every device, renders, maps and commands.

CHAI3D's way: a `ServoGroup` holds a list of devices, each with its own `ServoLoop` (one device
is a list of one), and each tick runs the three stages over that list:

1. **read**: each device's newest sample (its faults, staleness and the recovery), and forward
   kinematics (eq. 4) of its cable lengths;
2. **compute**: the controller (the paper's three modes: ``force`` renders the scene's contact
   forces, ``position`` pulls the fingertip towards a target point, ``combined`` does both),
   the ramp-in, and the feasibility filter `render_force` (`map_force` on floats), the same
   function `HapticPipeline.map` uses;
3. **apply**: command the tensions, and hand the tick's `TickState` to every observer
   (`ServoLoop.observers`: the training's `ContactMetrics`, say); then the group measures how
   close the devices' cables come (`device_clearances`) and records every device's row.

Safety, as mature haptic SDKs do it: forces ramp in over ``ramp_s`` at start and after any
fault, and the ramp only begins once the unramped force is small (a finger that starts inside
the back is not slammed); a stale sample or a lost link commands t_min at once; tensions never
leave the limits. A short gap is not a fault (`Gap`): when fresh samples come back within the
device's watchdog period and the finger has moved less than `GAP_MOVE_M`, the force returns to
what it was over `RESUME_S`, not over a whole ramp-in. Timing (priority, sleeping and spinning,
the switch interval) is `tchi_web.devices.realtime`'s.

The figures of a run are the group's `LoopStats` (the one clock: rate, jitter, missed
deadlines, the recording) and each device's `DeviceStats` (its samples, faults and recoveries).
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from tchi_web.core import (
    THIMBLE_RADIUS_M,
    Geometry,
    HardwareSpec,
    ParameterError,
    Strategy,
    TensionLimits,
    UnreachableError,
    Vec3,
    VecLike,
    forward_kinematics,
)
from tchi_web.devices._servo import clearances
from tchi_web.devices.compiled import CompiledTick, compilable
from tchi_web.devices.device import DeviceSample, HapticDevice
from tchi_web.devices.guidance import Guide
from tchi_web.devices.realtime import (
    PeriodRing,
    PeriodTally,
    WorkTally,
    realtime_priority,
    realtime_section,
    spin_margin_s,
    wait_until,
)
from tchi_web.devices.recording import MODES, Mode, Recorder, TickState, device_labels, scene_meta
from tchi_web.haptics.findings import Finding
from tchi_web.haptics.render import Contact, Region
from tchi_web.haptics.scene import HapticPipeline, HapticStep, Scene, render_force

__all__ = [
    "DeviceStats",
    "LoopStats",
    "ServoGroup",
    "ServoLoop",
    "Spans",
    "fault_names",
    "held_off_message",
]

STAGES: tuple[str, ...] = ("read", "kinematics", "contact", "map", "command", "tick", "record")
"""A tick's stages, timed (µs per tick in `LoopStats.stage_us`); "tick" is the compiled tick's
one call (`CompiledTick`), which does the five before it."""
RATE_RANGE_HZ = (10.0, 20000.0)
"""Loop rates the loop accepts, Hz."""
STALE_AFTER_S = 0.003
"""A sample older than this (s) when the loop reads it is stale: t_min is commanded."""
RAMP_S = 0.5
"""Forces ramp in over this long (s) at start and after a fault."""
RAMP_BELOW_N = 1.0
"""The ramp starts only once the unramped contact force is below this (N)."""
GAP_S = 0.020
"""A gap of stale samples this long (s) or shorter is bridged (`Gap`); a device that reports
its watchdog period (DEVICE_INFO) sets it instead: a longer gap tripped the watchdog anyway."""
GAP_MOVE_M = 0.002
"""A gap is bridged only if the finger moved less than this (m) across it."""
RESUME_S = 0.005
"""After a bridged gap the force returns to its gain before the gap over this long (s)."""
RECOVERY_BACKOFF_S = (0.0, 0.02, 0.04, 0.08, 0.16)
"""After a device fault the loop sends ENABLE at these delays (s) from the fault, each try
waiting for the device to answer healthy; after the last one a further 0.32 s without recovery
ends the run (`DeviceStats.gave_up`)."""
GIVE_UP_AFTER_S = 0.32
FAULT_LIMIT = 5
"""More faults than this within `FAULT_WINDOW_S` end the run: the device keeps faulting."""
FAULT_WINDOW_S = 10.0


def _rounded(digits: int) -> dict[str, Any]:
    return {"digits": digits}


def _as_dict(stats: Any) -> dict[str, Any]:
    """Every field of a stats record, floats rounded to the digits their metadata gives."""
    out: dict[str, Any] = {}
    for f in fields(stats):
        value = getattr(stats, f.name)
        digits = f.metadata.get("digits")
        if digits is not None:
            value = (
                {k: round(v, digits) for k, v in value.items()}
                if isinstance(value, dict)
                else round(value, digits)
            )
        out[f.name] = value
    return out


def fault_names(bits: int) -> list[str]:
    """The device fault bits of a mask, one name each ("device fault 0x1"), lowest first."""
    return [f"device fault 0x{1 << k:x}" for k in range(16) if bits >> k & 1]


@dataclass
class LoopStats:
    """The whole loop's figures of a run, every device on its one clock (periods measured
    between tick starts; times in ms)."""

    ticks: int = 0
    missed: int = 0
    rate_hz: float = field(default=0.0, metadata=_rounded(3))
    jitter_p50_ms: float = field(default=0.0, metadata=_rounded(4))
    jitter_p99_ms: float = field(default=0.0, metadata=_rounded(4))
    over_two_periods: int = 0
    duration_s: float = field(default=0.0, metadata=_rounded(4))
    priority: str = ""
    """"SCHED_FIFO" when the loop's thread got real-time priority, else "normal"."""
    stage_us: dict[str, float] = field(default_factory=dict, metadata=_rounded(2))
    """Each stage's time per tick, every device's together, µs."""
    tick_p50_us: float = field(default=0.0, metadata=_rounded(2))
    """The median tick's work, every device's and the group's (from its start to the wait for
    the next), µs, to 0.1 µs."""
    tick_p99_us: float = field(default=0.0, metadata=_rounded(2))
    """The 99th percentile of the ticks' work, µs."""
    record_error: str = ""
    """Why the recording stopped (a full disk, a folder removed); "" while it records. The loop
    runs on; the rows written before stay readable."""
    link_lost: bool = False
    """The run ended on a lost device link (or, seen from its parent, the servo process is
    gone): every cable was commanded t_min."""
    gave_up: bool = False
    """The run ended on a device that kept faulting (`DeviceStats.gave_up`)."""
    message: str = ""
    """Why the run ended early, naming the device where there are several; "" otherwise."""

    def as_dict(self) -> dict[str, Any]:
        return _as_dict(self)


@dataclass
class DeviceStats:
    """One device's figures of a run (SI units, times in µs where said)."""

    stale: int = 0
    """Ticks without a fresh sample (t_min commanded)."""
    faults: list[str] = field(default_factory=list)
    """Every device fault of the run so far, one name per fault bit (`fault_names`)."""
    fault: int = 0
    """The device's fault bits now (0: healthy)."""
    recoveries: int = 0
    """Device faults the loop recovered from (ENABLE sent, the device healthy again, the force
    ramped in)."""
    bridged: int = 0
    """Short gaps of stale samples the force came back from within `RESUME_S` (`Gap`)."""
    held_off_s: float = field(default=0.0, metadata=_rounded(3))
    """How long the ramp-in held a contact force off (s): the finger was pressing more than
    `RAMP_BELOW_N` into an object when the force was to come in."""
    held_off: str = ""
    """Why, the last time ("force held off: finger 25 mm inside wall at start; back out")."""
    link_lost: bool = False
    gave_up: bool = False
    """The device kept faulting (more than `FAULT_LIMIT` in `FAULT_WINDOW_S`) or did not recover
    after the last ENABLE: the run ended with the cables at t_min."""
    message: str = ""
    """Why this device ended the run (a lost link, a device that keeps faulting); "" else."""
    link: dict[str, int] = field(default_factory=dict)
    stage_us: dict[str, float] = field(default_factory=dict, metadata=_rounded(2))

    def as_dict(self) -> dict[str, Any]:
        return _as_dict(self)


def held_off_message(
    depth_m: float, name: str, force_n: float, at_start: bool, below_n: float = RAMP_BELOW_N
) -> str:
    """Why the ramp-in holds the force off, for a user."""
    when = " at start" if at_start else ""
    return (
        f"force held off: finger {1e3 * depth_m:.0f} mm inside {name or 'an object'}{when} "
        f"({force_n:.1f} N asked; the force ramps in once it is under {below_n:g} N); back out"
    )


class Spans(list):
    """Stretches of consecutive ticks, as (from, to) times on the rows' clock (s from the
    start): a tick that follows the one that ended the last stretch extends it, any other
    starts a new one (however late the loop's ticks came)."""

    def __init__(self) -> None:
        super().__init__()
        self._last = -2

    def add(self, tick: int, t: float) -> None:
        """Tick number ``tick`` (at ``t``, s) belongs to a stretch."""
        if self and tick == self._last + 1:
            self[-1] = (self[-1][0], t)
        else:
            self.append((t, t))
        self._last = tick


@dataclass
class Gap:
    """A run of stale samples under way (the cables at t_min meanwhile): when it began (s, the
    loop's clock), the ramp's gain and the fingertip (m) before it.

    When a fresh sample comes, the gap is **bridged** if it lasted at most the device's
    watchdog period (`GAP_S` when the device does not say) and the finger moved less than
    `GAP_MOVE_M`: the gain returns to ``gain`` over `RESUME_S`. Otherwise (a long gap, a big
    jump) the force ramps in from zero as after a fault.
    """

    since: float
    gain: float
    position: tuple[float, float, float] | None

    def bridged(self, now: float, x: VecLike, limit_s: float) -> bool:
        if now - self.since > limit_s or self.position is None:
            return False
        p = self.position
        return math.dist((x[0], x[1], x[2]), p) < GAP_MOVE_M


class Recovery:
    """When to send ENABLE after a device fault, and when to give up (see `RECOVERY_BACKOFF_S`,
    `FAULT_LIMIT`). Times are the loop's clock, s."""

    def __init__(self, limit: int = FAULT_LIMIT, window_s: float = FAULT_WINDOW_S):
        self.limit, self.window_s = limit, window_s
        self.faults: list[float] = []
        self.since: float | None = None
        self.tries = 0
        self.recoveries = 0
        self.reason = ""

    def fault(self, now: float) -> bool:
        """A tick with a fault: True when ENABLE is due now. Sets `reason` to give up."""
        if self.since is None:
            self.since, self.tries = now, 0
            self.faults = [t for t in self.faults if now - t <= self.window_s] + [now]
            if len(self.faults) > self.limit:
                self.reason = (
                    f"{len(self.faults)} device faults within {self.window_s:g} s (more than "
                    f"{self.limit})"
                )
                return False
        elapsed = now - self.since
        if self.tries < len(RECOVERY_BACKOFF_S):
            if elapsed >= RECOVERY_BACKOFF_S[self.tries]:
                self.tries += 1
                return True
            return False
        if elapsed >= RECOVERY_BACKOFF_S[-1] + GIVE_UP_AFTER_S:
            self.reason = (
                f"the device did not recover after {self.tries} ENABLEs in {1e3 * elapsed:.0f} ms"
            )
        return False

    def healthy(self) -> None:
        """A tick with no fault: a fault before it has been recovered from."""
        if self.since is not None:
            self.since = None
            self.recoveries += 1


class ServoLoop:
    """One device's part of the servo loop (see the module docstring): its controller, ramp,
    gaps, fault recovery, observers and `DeviceStats`; a `ServoGroup` ticks it (`tick`).

    Args:
        device: an opened or unopened `HapticDevice` (the loop opens and closes it).
        scene: what is rendered.
        mode: "force", "position" or "combined".
        rate_hz: loop rate.
        target: position-control target, m (default the scene's fingertip start).
        guide_stiffness, guide_damping: the position controller, N/m and N·s/m.
        ramp_s: force ramp-in time, s; ramp_below_n: the ramp starts once the contact force is
            below this (N).
        stale_s: a sample older than this (s) is stale: t_min is commanded.
        realtime: sleep to the deadlines (False runs as fast as possible, for tests); a sample
            is stale only then.
        path: a target that moves: t (s since the start) -> position (m), set every tick
            (haptic playback of a recorded path in position mode; a simulated hand is led
            along it too).
        fault_limit, fault_window_s: more device faults than ``fault_limit`` within
            ``fault_window_s`` (s) end the run (`Recovery`); each fault before that is
            recovered from: ENABLE with backoff, then the force ramps in again.
        compiled: tick in one compiled call (`CompiledTick`) where the device and scene allow
            it (`compilable`; ``compiled_why`` says why not); False always ticks in Python,
            the reference.
    """

    def __init__(
        self,
        device: HapticDevice,
        scene: Scene,
        *,
        mode: Mode = "force",
        rate_hz: float = 1000.0,
        target: VecLike | None = None,
        guide_stiffness: float = 150.0,
        guide_damping: float = 4.0,
        ramp_s: float = RAMP_S,
        ramp_below_n: float = RAMP_BELOW_N,
        stale_s: float = STALE_AFTER_S,
        realtime: bool = True,
        path: Callable[[float], VecLike] | None = None,
        fault_limit: int = FAULT_LIMIT,
        fault_window_s: float = FAULT_WINDOW_S,
        compiled: bool = True,
    ):
        if mode not in MODES:
            raise ParameterError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        low, high = RATE_RANGE_HZ
        if not (math.isfinite(rate_hz) and low <= rate_hz <= high):
            raise ParameterError(f"rate_hz must be between {low:g} and {high:g}, got {rate_hz}")
        self.device, self.scene = device, scene
        self.mode: Mode = mode
        self.period = 1.0 / rate_hz
        self.pipeline = HapticPipeline(scene)
        start = scene.start if target is None else target
        self.target = (float(start[0]), float(start[1]), float(start[2]))
        self.kg, self.bg = guide_stiffness, guide_damping
        self.ramp_s, self.ramp_below = ramp_s, ramp_below_n
        self.stale_s = stale_s
        self.path = path
        self.realtime = realtime
        self._state: TickState | None = None
        self.want_compiled = compiled
        self.compiled: CompiledTick | None = None
        """The compiled tick, once the run has opened the device (`prepare`)."""
        self.compiled_why = "" if compiled else "asked to tick in Python"
        """Why the loop ticks in Python ("" when it is compiled)."""
        self.work = WorkTally()
        """How long this device's ticks take, s (its stages, from the group's loop)."""
        self._row_pending = False  # the state is the compiled tick's row, not yet a TickState
        self.stats = DeviceStats()
        self._faults_seen = 0  # every fault bit of the run so far
        self._gain = 0.0
        self._armed = False
        self._resume_to = 0.0  # a bridged gap: the gain to return to over RESUME_S
        self.gap: Gap | None = None
        self._last_x: tuple[float, float, float] | None = None
        self.observers: list[Callable[[TickState], None]] = []  # fed every tick's state
        self._pending_regions: tuple[Region, ...] | None = None
        self._pending_findings: tuple[Finding, ...] | None = None
        self.guide: Guide | None = None  # an expert's path to follow (`set_guide`)
        self._guide_x: Vec3 | None = None
        self.recovery = Recovery(fault_limit, fault_window_s)
        self.held_off_spans = Spans()  # s from the start: (from, to)
        self.ticks = 0  # ticked so far

    @property
    def name(self) -> str:
        """The device's name in the scene."""
        return self.scene.devices[0].name

    @property
    def state(self) -> TickState | None:
        """The last tick's `TickState` (None before the first)."""
        if self._row_pending:
            assert self.compiled is not None  # only a compiled tick leaves its row pending
            self._state, self._row_pending = self.compiled.state(), False
        return self._state

    @state.setter
    def state(self, tick: TickState | None) -> None:
        self._state, self._row_pending = tick, False

    @property
    def position(self) -> Vec3 | None:
        """The last tick's fingertip, world, m (None before the first)."""
        if self._row_pending:
            assert self.compiled is not None
            return self.compiled.position
        return None if self._state is None else self._state.step.position

    def prepare(self) -> None:
        """Set up the compiled tick where it can run (`compilable`), before the run opens the
        device."""
        self.compiled = None
        if self.want_compiled:
            self.compiled_why = compilable(self)
            if not self.compiled_why:
                self.compiled = CompiledTick(self, RESUME_S)

    @property
    def safe_tensions(self) -> tuple[float, float, float]:
        """What the loop commands when it cannot render: t_min on every cable, N."""
        t_min = self.scene.limits.t_min
        return (t_min, t_min, t_min)

    # -------------------------------------------------------------- control
    def set_target(self, position: VecLike) -> None:
        """Move the position-control target (and a simulated user's hand), world, m."""
        self.target = (float(position[0]), float(position[1]), float(position[2]))
        self.device.set_target(self._to_device(self.target))

    def _to_device(self, position: VecLike) -> Vec3:
        placement = self.scene.placement
        if placement.identity:
            return (float(position[0]), float(position[1]), float(position[2]))
        return placement.point_to_device(position)

    def release_hand(self) -> None:
        """Give a simulated user's hand back to its script (after `set_target`)."""
        self.device.set_target(None)

    def set_geometry(self, geometry: Geometry) -> None:
        """New base lengths: the model and a simulated device follow."""
        self.scene.update_device(0, geometry=geometry)
        self.device.set_geometry(geometry)

    def set_limits(self, limits: TensionLimits, hardware: HardwareSpec) -> str:
        """New tension limits (N) and hardware, as the device takes them
        (`HapticDevice.configure`); the safe tensions follow. Returns why the device kept
        something else ("" when it took the edit)."""
        hardware, limits, why = self.device.configure(hardware, limits)
        self.scene.update_device(0, hardware=hardware, limits=limits)
        return why

    def set_strategy(self, strategy: Strategy) -> None:
        """How an infeasible force is mapped (see `map_force`)."""
        self.scene.update_device(0, strategy=strategy)

    def set_regions(self, regions: Sequence[Region]) -> None:
        """New compliance regions, applied on the first tick with the finger off the skin, so
        that a region never appears under a pressing finger (no jolt)."""
        self._pending_regions = tuple(regions)

    def set_findings(self, findings: Sequence[Finding]) -> None:
        """A patient's findings (`Scene.set_findings`), applied as regions are: on the first
        tick with the finger off the skin."""
        self._pending_findings = tuple(findings)

    def place_finger(self, position: VecLike) -> None:
        """Put a simulated finger at ``position`` (world, m), at rest (no-op for real devices)."""
        self.device.place_finger(self._to_device(position))

    def reset_ramp(self) -> None:
        """Start the force ramp-in again (after a fault)."""
        if self.compiled is not None:
            self.compiled.release()
        self._gain, self._armed, self._resume_to = 0.0, False, 0.0
        self.gap = None

    @property
    def gap_limit_s(self) -> float:
        """The longest gap that is bridged, s: the device's watchdog period, else `GAP_S`."""
        info = self.device.info
        return info.watchdog_us * 1e-6 if info is not None and info.watchdog_us else GAP_S

    def _resume(self, t: float, x: Vec3) -> None:
        """A fresh sample after a gap: bridge it, or ramp in from zero (`Gap`)."""
        gap, self.gap = self.gap, None
        if gap is not None and gap.gain > 0.0 and gap.bridged(t, x, self.gap_limit_s):
            self._armed, self._gain, self._resume_to = True, 0.0, gap.gain
            self.stats.bridged += 1
        else:
            self.reset_ramp()

    def _ramp(self, magnitude: float) -> float:
        if self._resume_to > 0.0:  # a bridged gap: back to the gain before it
            step = self._resume_to * self.period / RESUME_S
            self._gain = min(self._resume_to, self._gain + step)
            if self._gain >= self._resume_to:
                self._resume_to = 0.0
            return self._gain
        if not self._armed:
            if magnitude > self.ramp_below:
                return 0.0
            self._armed = True
        self._gain = min(1.0, self._gain + self.period / self.ramp_s)
        return self._gain

    # ------------------------------------------------------------------ tick
    def tick(self, t: float, stage_sum: dict[str, float]) -> None:
        """One tick in stages, as CHAI3D's tool does: read the device, compute the force,
        apply it (command the tensions and hand the tick to the observers)."""
        self.ticks += 1
        clock = time.perf_counter
        compiled = self.compiled
        if compiled is not None:
            if compiled.tick(t, stage_sum):
                return
            compiled.release()  # Python ticks: the state comes back from C
        a = clock()
        sample = self._read(t)
        b = clock()
        stage_sum["read"] += b - a
        if sample is None:
            return
        x = self._locate(t, sample)
        c = clock()
        stage_sum["kinematics"] += c - b
        if x is None:
            return
        desired, commanded, gain, deepest, name = self._desired(t, x)
        d = clock()
        stage_sum["contact"] += d - c
        guide = self.guide
        if guide is None:
            step = render_force(self.scene, t, x, desired, commanded, deepest, name)
        else:
            step = _guided(self, guide, t, x, desired, commanded, gain, deepest, name)
        e = clock()
        stage_sum["map"] += e - d
        if step is None:  # on the base plane
            self._go_safe(t, int(sample.faults), x)
            return
        self.device.command(step.tensions)
        f = clock()
        stage_sum["command"] += f - e
        self._publish(
            TickState(
                step=step,
                lengths=sample.lengths,
                mode=self.mode,
                gain=gain,
                faults=0,
                seq=sample.seq,
            )
        )
        stage_sum["record"] += clock() - f

    def _read(self, t: float) -> DeviceSample | None:
        """The read stage: the device's newest sample, or None (cables already at t_min) when
        the link is lost, the sample is stale or the device faults (then the recovery)."""
        device = self.device
        device.advance(self.period)  # simulated and replayed worlds move on one period
        sample = device.read()
        status = device.status
        faults = int(sample.faults) if sample is not None else 0
        if not status.link_ok:
            self.stats.link_lost = True
            self.stats.message = status.message or "device link lost"
            self._go_safe(t, faults)
            return None
        if sample is None or (self.realtime and time.monotonic() - sample.t > self.stale_s):
            self.stats.stale += 1
            self._hold_off(t, faults)
            return None
        self.stats.fault = faults
        if faults:
            if faults & ~self._faults_seen:
                self._faults_seen |= faults
                self.stats.faults = fault_names(self._faults_seen)
            self._go_safe(t, faults)
            if self.recovery.fault(t):
                device.enable()
            if self.recovery.reason:
                self.stats.gave_up = True
                self.stats.message = f"gave up: {self.recovery.reason}"
            return None
        self.recovery.healthy()
        self.stats.recoveries = self.recovery.recoveries
        return sample

    def _locate(self, t: float, sample: DeviceSample) -> Vec3 | None:
        """The fingertip from the cable lengths (eq. 4), in the world, m; None (cables at t_min)
        when the lengths meet at no point."""
        try:
            p = forward_kinematics(self.scene.geometry, sample.lengths)
        except UnreachableError:
            self.stats.stale += 1
            self._go_safe(t, int(sample.faults))
            return None
        if self.path is not None:
            self.set_target(self.path(t))
        x = (float(p[0]), float(p[1]), float(p[2]))
        placement = self.scene.placement
        if not placement.identity:  # the device's frame {0} to the world's
            x = placement.point_to_world(x)
        if self.gap is not None:
            self._resume(t, x)
        return x

    def _desired(self, t: float, x: Vec3) -> tuple[Vec3, Vec3, float, Contact | None, str]:
        """The compute stage before the map: the contact force at ``x`` (the proxy), the
        position controller's guidance (position and combined modes) and the ramp-in. Returns
        the desired force (N), the force to command (ramped, N), the ramp's gain, the deepest
        contact and the touched object's name."""
        free = self.state is None or not self.state.step.in_contact
        if free and self._pending_regions is not None:
            self.scene.set_regions(self._pending_regions)
            self._pending_regions = None
        if free and self._pending_findings is not None:
            self.scene.set_findings(self._pending_findings)
            self._pending_findings = None
        if self.mode == "position":  # the mode is fixed: contacts are never rendered
            desired, deepest, name = (0.0, 0.0, 0.0), None, ""
        else:
            desired, deepest, name = self.pipeline.contact(t, x)
        contact_force = math.sqrt(desired[0] ** 2 + desired[1] ** 2 + desired[2] ** 2)
        if self.mode != "force":
            last = self._last_x or x
            g, kg, bg, rate = self.target, self.kg, self.bg, 1.0 / self.period
            desired = (
                desired[0] + kg * (g[0] - x[0]) - bg * (x[0] - last[0]) * rate,
                desired[1] + kg * (g[1] - x[1]) - bg * (x[1] - last[1]) * rate,
                desired[2] + kg * (g[2] - x[2]) - bg * (x[2] - last[2]) * rate,
            )
        self._last_x = x
        gain = self._ramp(contact_force)  # only contact can slam a finger; guidance ramps in
        if not self._armed:
            self._held_off(t, contact_force, 0.0 if deepest is None else deepest.depth, name)
        commanded = (gain * desired[0], gain * desired[1], gain * desired[2])
        return desired, commanded, gain, deepest, name

    def set_guide(self, guide: Guide | None) -> None:
        """Guidance towards an expert's path from the next tick (`Guide`; None: none)."""
        self.guide = guide
        self._guide_x = None

    def _held_off(self, t: float, force_n: float, depth: float, name: str) -> None:
        """The ramp-in waits at ``t`` (s from the start), the contact ``depth`` m deep in
        ``name`` ("" when free) pushing ``force_n`` N: count it, note when (`held_off_spans`)
        and say why."""
        self.stats.held_off_s += self.period
        self.held_off_spans.add(self.ticks, t)
        at_start = self.recovery.recoveries == 0 and not self.stats.faults
        self.stats.held_off = held_off_message(depth, name, force_n, at_start, self.ramp_below)

    def _publish(self, tick: TickState) -> None:
        """The tick is done: the latest state and every observer."""
        self.state = tick
        for observer in self.observers:
            observer(tick)

    def _hold_off(self, t: float, faults: int) -> None:
        """A stale sample: cables to t_min now, and a `Gap` begins (or goes on), to be bridged
        or not when fresh samples come back."""
        if self.gap is None:
            last = self.state
            position = last.step.position if last is not None and not last.safe else None
            self.gap = Gap(t, self._gain, position)
        gap = self.gap
        self._go_safe(t, faults)
        self.gap = gap

    def _go_safe(self, t: float, faults: int, x: tuple[float, float, float] | None = None) -> None:
        """Cables to t_min now; the force ramps in again afterwards."""
        safe = self.safe_tensions
        self.device.command(safe)
        self.reset_ramp()
        last = self.state
        if x is None:
            x = last.step.position if last is not None else tuple(self.scene.start.tolist())
        lengths = last.lengths if last is not None else (0.0, 0.0, 0.0)
        step = _safe_step(t, x, safe)  # type: ignore[arg-type]
        self._publish(
            TickState(
                step=step, lengths=lengths, mode=self.mode, gain=0.0, safe=True, faults=faults
            )
        )

    def summarise(self, ticks: int, stage_sum: dict[str, float]) -> None:
        """The run is over: this device's time per stage (µs per tick) and its link's counts."""
        self.stats.stage_us = {k: 1e6 * v / max(ticks, 1) for k, v in stage_sum.items()}
        self.stats.link = self.device.status.stats.as_dict()


def _guided(
    loop: ServoLoop,
    guide: Guide,
    t: float,
    x: Vec3,
    desired: Vec3,
    commanded: Vec3,
    gain: float,
    deepest: Contact | None,
    name: str,
) -> HapticStep | None:
    """``loop``'s map with the guide's pull added to the contact force (ramped as it is), and
    the contact force alone, so that the guide learns how much of its pull was rendered
    (`Guide.rendered`)."""
    last = loop._guide_x or x
    rate = 1.0 / loop.period
    v = ((x[0] - last[0]) * rate, (x[1] - last[1]) * rate, (x[2] - last[2]) * rate)
    loop._guide_x = x
    pull = guide.force(x, v, loop.period)
    with_pull = tuple(desired[i] + pull[i] for i in range(3))
    asked = tuple(commanded[i] + gain * pull[i] for i in range(3))
    step = render_force(loop.scene, t, x, with_pull, asked, deepest, name)  # type: ignore[arg-type]
    alone = render_force(loop.scene, t, x, desired, commanded, deepest, name)
    if step is not None and alone is not None:
        guide.rendered(t, step.rendered, alone.rendered)
    return step


def _safe_step(t: float, x: Vec3, tensions: Vec3) -> HapticStep:
    """A tick at ``t`` (s) that commanded the safe ``tensions`` (N) with the fingertip at ``x``
    (m): nothing rendered."""
    zero = (0.0, 0.0, 0.0)
    return HapticStep(
        t=t,
        position=x,
        proxy=x,
        desired=zero,
        rendered=zero,
        tensions=tensions,
        feasible=False,
        in_contact=False,
    )


class ServoGroup:
    """The fixed-rate loop of a scene's devices (see the module docstring); one device is a
    group of one. Each tick reads every device, renders each finger's own proxy on the same
    objects, maps each force through its own device's filter and commands them all, then
    measures how close the devices' cables come (`device_clearances`) and records every
    device's row (`Recorder.append`, one row per device per tick, in order).

    Each device keeps its own `ServoLoop` (``loops``, named by ``names``): its ramp, its gaps,
    its fault recovery and its `DeviceStats`. A fault on one drops that device to t_min and
    recovers it while the others render on. A lost link or a device that keeps faulting ends
    the whole run (every cable to t_min).

    Args:
        loops: one `ServoLoop` per device, each on its `Scene.for_device` view, all at one
            rate.
        clearance_m: the clearance the devices keep, m (default their scene's); ticks closer
            are counted.
        fingertip_radius_m: the thimble's radius in the clearance check, m.
        recorder: optional `Recorder` (its header lists the devices in this order: `header`).
        periods: where the tick start times go (a `PeriodRing`, perhaps over shared memory).
    """

    def __init__(
        self,
        loops: Sequence[ServoLoop],
        *,
        clearance_m: float | None = None,
        fingertip_radius_m: float = THIMBLE_RADIUS_M,
        recorder: Recorder | None = None,
        periods: PeriodRing | None = None,
    ):
        if not loops:
            raise ParameterError("a servo group needs at least one device")
        rates = {loop.period for loop in loops}
        realtime = {loop.realtime for loop in loops}
        if len(rates) != 1 or len(realtime) != 1:
            raise ParameterError("every device of a servo group runs at the same rate")
        self.loops = list(loops)
        self.names = [loop.name for loop in self.loops]
        (self.period,), (self.realtime,) = rates, realtime
        self.scene: Scene = self.loops[0].scene
        """What the devices render (each loop's scene is its own view of it: the same objects,
        file and clearance)."""
        self.clearance_m = float(self.scene.clearance_m if clearance_m is None else clearance_m)
        self.fingertip_radius_m = float(fingertip_radius_m)
        self.recorder = recorder
        self.periods = periods or PeriodRing()
        self.stats = LoopStats()
        self.work = WorkTally()
        self.stop_event = threading.Event()
        self.halted = False  # set by `halt`, from a signal handler
        self.thread: threading.Thread | None = None
        self.after_tick: Callable[[ServoGroup], None] | None = None  # e.g. publish the state
        self.t = 0.0
        """The last tick's time, s from the start of the run (the rows' clock)."""
        self._spin_s = spin_margin_s("normal", self.period)
        self.clearance = [math.nan] * len(self.loops)
        """Each device's least distance to another device's cables this tick, m (NaN alone)."""
        self.closest_m = math.inf
        """The least clearance of the run so far, m."""
        self.too_close_ticks = 0
        """Ticks with two devices closer than ``clearance_m``."""
        self.too_close_s = Spans()
        """When the clearance was broken: (from, to), s from the start."""
        self.between: tuple[str, ...] = ()
        """What was closest when the clearance was broken last: device and part, twice."""
        self._own_s = dict.fromkeys(("clearance", "record"), 0.0)
        self._base_cache: dict[int, tuple] = {}

    # ------------------------------------------------------------------ run
    def start(self, duration_s: float | None = None) -> threading.Thread:
        """Run in a daemon thread; returns it."""
        self.thread = threading.Thread(
            target=self.run, args=(duration_s,), name="tchi-servo", daemon=True
        )
        self.thread.start()
        return self.thread

    def halt(self) -> None:
        """End the run after the tick under way (its last command is t_min). Safe in a signal
        handler: it only assigns a flag, where ``stop_event.set()`` takes a lock that the
        interrupted thread may hold."""
        self.halted = True

    def stop(self, timeout: float = 2.0) -> None:
        self.stop_event.set()
        if self.thread is not None and self.thread is not threading.current_thread():
            self.thread.join(timeout)

    def run(self, duration_s: float | None = None) -> LoopStats:
        """Open every device, tick each in order on one clock until ``duration_s`` elapses,
        `stop` is called or a device ends the run (a lost link, one that keeps faulting),
        command t_min and close them all; returns the run's `LoopStats` (each device's are its
        loop's `ServoLoop.stats`). The periods are measured between tick starts."""
        self.stats.priority = realtime_priority()
        self._spin_s = spin_margin_s(self.stats.priority, self.period)
        stage_sums = [dict.fromkeys(STAGES, 0.0) for _ in self.loops]
        tally = PeriodTally(self.period)
        self.work = WorkTally()
        opened: list[ServoLoop] = []
        with realtime_section():
            try:
                for loop in self.loops:  # before any device's watchdog runs: it takes ms
                    loop.prepare()
                for loop in self.loops:
                    loop.device.open()
                    opened.append(loop)
                    loop.pipeline.reset(loop.scene.start)
                self._ticks(duration_s, tally, stage_sums)
            finally:
                for loop in opened:
                    loop.device.command(loop.safe_tensions)
                    loop.device.close()
                if self.recorder is not None:
                    try:
                        self.recorder.flush()
                    except OSError as exc:
                        self.drop_recorder(exc)
        self._summarise(tally, stage_sums)
        return self.stats

    def _ticks(
        self, duration_s: float | None, tally: PeriodTally, stage_sums: list[dict[str, float]]
    ) -> None:
        clock, period, stats = time.perf_counter, self.period, self.stats
        t0 = deadline = clock()
        n_max = None if duration_s is None else max(1, round(duration_s / period))
        while not (self.halted or self.stop_event.is_set()) and (
            n_max is None or stats.ticks < n_max
        ):
            if self.realtime:
                wait_until(deadline, self._spin_s)
            start = clock()
            tally.add(start)
            self.periods.add(start)
            t = self.t = start - t0
            for loop, stage_sum in zip(self.loops, stage_sums, strict=True):
                a = clock()
                loop.tick(t, stage_sum)
                loop.work.add(clock() - a)
            stats.ticks += 1
            self.interfere(t)
            self.record()
            if self.after_tick is not None:
                self.after_tick(self)
            self.work.add(clock() - start)
            deadline += period
            if clock() > deadline:
                stats.missed += 1
                if self.realtime and clock() > deadline + period:
                    deadline = clock()  # do not try to catch up a backlog
            if self._ended():
                break

    def _ended(self) -> bool:
        """Whether a device ended the run (a lost link, one that keeps faulting): the run's
        figures say which and why."""
        for k, loop in enumerate(self.loops):
            st = loop.stats
            if st.link_lost or st.gave_up:
                label = device_labels(self.names)[k]
                self.stats.link_lost, self.stats.gave_up = st.link_lost, st.gave_up
                self.stats.message = f"{label}: {st.message}" if label else st.message
                return True
        return False

    def _summarise(self, tally: PeriodTally, stage_sums: list[dict[str, float]]) -> None:
        s = self.stats
        if tally.periods:
            s.duration_s = tally.last - tally.first
            s.rate_hz = tally.periods / s.duration_s if s.duration_s > 0 else 0.0
            s.jitter_p50_ms = tally.jitter_percentile_ms(50)
            s.jitter_p99_ms = tally.jitter_percentile_ms(99)
            s.over_two_periods = tally.over_budget
        s.tick_p50_us = self.work.percentile_us(50)
        s.tick_p99_us = self.work.percentile_us(99)
        for loop, stage_sum in zip(self.loops, stage_sums, strict=True):
            loop.summarise(s.ticks, stage_sum)
        every = {k: sum(sums[k] for sums in stage_sums) for k in STAGES}
        every["record"] += self._own_s["record"]
        every["clearance"] = self._own_s["clearance"]
        s.stage_us = {k: 1e6 * v / max(s.ticks, 1) for k, v in every.items()}

    # ------------------------------------------------------------------ each tick's end
    def _bases(self, k: int) -> tuple:
        """Device ``k``'s base points in the world (floats, m), kept until its settings change
        (`Scene.update_device` gives it a new slot)."""
        slot = self.loops[k].scene.devices[0]
        cached = self._base_cache.get(k)
        if cached is None or cached[0] is not slot:
            points = slot.placement.base_points(slot.geometry)
            cached = (slot, tuple(tuple(float(c) for c in b) for b in points))
            self._base_cache[k] = cached
        return cached[1]

    def interfere(self, t: float) -> None:
        """This tick's clearance between every pair of devices (world frame), m
        (`device_clearances`, compiled; NaN for a device alone)."""
        a = time.perf_counter()
        tips = [loop.position for loop in self.loops]
        bases = [self._bases(k) for k in range(len(self.loops))]
        self.clearance, worst, parts = clearances(bases, tips, self.fingertip_radius_m)
        self.closest_m = min(self.closest_m, worst)
        if worst < self.clearance_m:
            self.too_close_ticks += 1
            i, part_i, j, part_j = parts
            self.between = (self.names[i], _part(part_i), self.names[j], _part(part_j))
            self.too_close_s.add(self.stats.ticks, t)
        self._own_s["clearance"] += time.perf_counter() - a

    def record(self) -> None:
        """This tick's rows, one per device, in order."""
        recorder = self.recorder
        if recorder is None:
            return
        a = time.perf_counter()
        try:
            for k, loop in enumerate(self.loops):
                if loop.state is not None:
                    recorder.append(loop.state, k, self.clearance[k])
        except OSError as exc:
            self.drop_recorder(exc)
        self._own_s["record"] += time.perf_counter() - a

    def drop_recorder(self, exc: OSError) -> None:
        """The recording failed (a full disk, a folder removed): stop it, say why in
        `LoopStats.record_error`, and run on; what was written stays readable."""
        recorder, self.recorder = self.recorder, None
        if recorder is not None:
            with contextlib.suppress(OSError):
                os.close(recorder.fd)
        where = recorder.path if recorder is not None else "the recording"
        self.stats.record_error = f"{where}: {exc.strerror or exc}"

    def header(self, **more: Any) -> dict:
        """A recording's header of this run (`scene_meta`): every device as it is driven now
        (its settings and its DEVICE_INFO record), and ``more``."""
        infos = [
            None if loop.device.info is None else loop.device.info.as_dict() for loop in self.loops
        ]
        slots = [loop.scene.devices[0] for loop in self.loops]
        return scene_meta(self.scene, devices=slots, infos=infos, **more)

    def interference(self) -> dict[str, Any]:
        """The run's clearance figures: the clearance asked (m), the closest approach (m; None
        with one device), ticks and spans below it, what was closest, and the check's cost per
        tick (µs)."""
        return {
            "clearance_m": self.clearance_m,
            "closest_m": round(self.closest_m, 6) if math.isfinite(self.closest_m) else None,
            "too_close_ticks": self.too_close_ticks,
            "too_close_spans_s": [[round(a, 3), round(b, 3)] for a, b in self.too_close_s[:50]],
            "between": list(self.between),
            "check_us": round(1e6 * self._own_s["clearance"] / max(self.stats.ticks, 1), 2),
        }


def _part(k: int) -> str:
    return f"cable {k}" if k else "fingertip"
