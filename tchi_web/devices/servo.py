"""The servo loop: a fixed-rate thread that reads the device, renders, maps and commands.

Each tick (default 1 kHz) runs in three stages, as CHAI3D's haptic tool does:

1. **read**: the device's newest sample (its faults, staleness and the recovery), and forward
   kinematics (eq. 4) of its cable lengths;
2. **compute**: the controller (the paper's three modes: ``force`` renders the scene's contact
   forces, ``position`` pulls the fingertip towards a target point, ``combined`` does both),
   the ramp-in, and the feasibility filter `render_force` (`map_force` on floats), the same
   function `HapticPipeline.map` uses;
3. **apply**: command the tensions, and hand the tick's `TickState` to the recorder and to
   every observer (`ServoLoop.observers`: the training's `ContactMetrics`, say), so that
   nothing that follows the finger misses a tick.

Safety, as mature haptic SDKs do it: forces ramp in over ``ramp_s`` at start and after any
fault, and the ramp only begins once the unramped force is small (a finger that starts inside
the back is not slammed); a stale sample or a lost link commands t_min at once; tensions never
leave the limits. A short gap is not a fault (`Gap`): when fresh samples come back within the
device's watchdog period and the finger has moved less than `GAP_MOVE_M`, the force returns to
what it was over `RESUME_S`, not over a whole ramp-in. Timing (priority, sleeping and spinning,
the switch interval) is `tchi_web.devices.realtime`'s.
"""

from __future__ import annotations

import contextlib
import math
import os
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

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
    device_clearances,
    forward_kinematics,
)
from tchi_web.devices.device import DeviceSample, HapticDevice
from tchi_web.devices.realtime import (
    PeriodRing,
    PeriodTally,
    realtime_priority,
    realtime_section,
    spin_margin_s,
    wait_until,
)
from tchi_web.devices.recording import MODES, Mode, Recorder, TickState
from tchi_web.haptics.render import Contact, Region
from tchi_web.haptics.scene import HapticPipeline, HapticStep, Scene, render_force

__all__ = ["LoopStats", "ServoGroup", "ServoLoop", "held_off_message", "run_fixed_rate"]

STAGES: tuple[str, ...] = ("read", "kinematics", "contact", "map", "command", "record")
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
ends the run (`LoopStats.gave_up`)."""
GIVE_UP_AFTER_S = 0.32
FAULT_LIMIT = 5
"""More faults than this within `FAULT_WINDOW_S` end the run: the device keeps faulting."""
FAULT_WINDOW_S = 10.0


def _rounded(digits: int) -> dict[str, Any]:
    return {"digits": digits}


@dataclass
class LoopStats:
    """Figures of a run (periods measured between tick starts); SI units, times in ms."""

    ticks: int = 0
    missed: int = 0
    rate_hz: float = field(default=0.0, metadata=_rounded(3))
    jitter_p50_ms: float = field(default=0.0, metadata=_rounded(4))
    jitter_p99_ms: float = field(default=0.0, metadata=_rounded(4))
    over_2ms: int = 0
    link_lost: bool = False
    stale: int = 0
    faults: list[str] = field(default_factory=list)
    stage_us: dict[str, float] = field(default_factory=dict, metadata=_rounded(2))
    link: dict[str, int] = field(default_factory=dict)
    duration_s: float = field(default=0.0, metadata=_rounded(4))
    message: str = ""
    """Why the run ended early (a lost link, a device that keeps faulting); "" otherwise."""
    priority: str = ""
    """"SCHED_FIFO" when the loop's thread got real-time priority, else "normal"."""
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
    record_error: str = ""
    """Why the recording stopped (a full disk, a folder removed); "" while it records. The loop
    runs on; the rows written before stay readable."""
    gave_up: bool = False
    """The device kept faulting (more than `FAULT_LIMIT` in `FAULT_WINDOW_S`) or did not recover
    after the last ENABLE: the run ended with the cables at t_min."""

    def as_dict(self) -> dict[str, Any]:
        """Every field, floats rounded to the digits their metadata gives."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            digits = f.metadata.get("digits")
            if digits is not None:
                value = (
                    {k: round(v, digits) for k, v in value.items()}
                    if isinstance(value, dict)
                    else round(value, digits)
                )
            out[f.name] = value
        return out


def held_off_message(
    depth_m: float, name: str, force_n: float, at_start: bool, below_n: float = RAMP_BELOW_N
) -> str:
    """Why the ramp-in holds the force off, for a user."""
    when = " at start" if at_start else ""
    return (
        f"force held off: finger {1e3 * depth_m:.0f} mm inside {name or 'an object'}{when} "
        f"({force_n:.1f} N asked; the force ramps in once it is under {below_n:g} N); back out"
    )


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


class _Runs(ABC):
    """What `ServoLoop` and `ServoGroup` share to run: in a thread of their own (`start`),
    halted from a signal handler (`halt`) or stopped (`stop`); their ``run`` is
    `run_fixed_rate`'s."""

    stop_event: threading.Event
    halted: bool
    thread: threading.Thread | None

    def _init_run(self) -> None:
        self.stop_event = threading.Event()
        self.halted = False  # set by `halt`, from a signal handler
        self.thread = None

    @abstractmethod
    def run(self, duration_s: float | None = None) -> Any:
        """Run until ``duration_s`` elapses, `stop` is called or a link is lost."""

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


class ServoLoop(_Runs):
    """The fixed-rate haptic loop (see the module docstring).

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
        recorder: optional `Recorder` for every tick.
        realtime: sleep to the deadlines (False runs as fast as possible, for tests).
        periods: where the tick start times go (a `PeriodRing`, perhaps over shared memory).
        path: a target that moves: t (s since the start) -> position (m), set every tick
            (haptic playback of a recorded path in position mode; a simulated hand is led
            along it too).
        fault_limit, fault_window_s: more device faults than ``fault_limit`` within
            ``fault_window_s`` (s) end the run (`Recovery`); each fault before that is
            recovered from: ENABLE with backoff, then the force ramps in again.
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
        recorder: Recorder | None = None,
        realtime: bool = True,
        periods: PeriodRing | None = None,
        path: Callable[[float], VecLike] | None = None,
        fault_limit: int = FAULT_LIMIT,
        fault_window_s: float = FAULT_WINDOW_S,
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
        self.recorder = recorder
        self.path = path
        self.realtime = realtime
        self.periods = periods or PeriodRing()
        self._init_run()
        self.state: TickState | None = None
        self.stats = LoopStats()
        self._gain = 0.0
        self._armed = False
        self._resume_to = 0.0  # a bridged gap: the gain to return to over RESUME_S
        self.gap: Gap | None = None
        self._last_x: tuple[float, float, float] | None = None
        self.after_tick: Callable[[ServoLoop], None] | None = None  # e.g. publish the state
        self.observers: list[Callable[[TickState], None]] = []  # fed every tick's state
        self._pending_regions: tuple[Region, ...] | None = None
        self._spin_s = spin_margin_s("normal")
        self.recovery = Recovery(fault_limit, fault_window_s)
        self.held_off_spans: list[tuple[float, float]] = []  # s from the start: (from, to)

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
        self.scene.geometry = geometry
        self.device.set_geometry(geometry)

    def set_limits(self, limits: TensionLimits, hardware: HardwareSpec) -> str:
        """New tension limits (N) and hardware, as the device takes them
        (`HapticDevice.configure`); the safe tensions follow. Returns why the device kept
        something else ("" when it took the edit)."""
        hardware, limits, why = self.device.configure(hardware, limits)
        self.scene.hardware, self.scene.limits = hardware, limits
        return why

    def set_strategy(self, strategy: Strategy) -> None:
        """How an infeasible force is mapped (see `map_force`)."""
        self.scene.strategy = strategy

    def set_regions(self, regions: Sequence[Region]) -> None:
        """New compliance regions, applied on the first tick with the finger off the skin, so
        that a region never appears under a pressing finger (no jolt)."""
        self._pending_regions = tuple(regions)

    def place_finger(self, position: VecLike) -> None:
        """Put a simulated finger at ``position`` (world, m), at rest (no-op for real devices)."""
        self.device.place_finger(self._to_device(position))

    def reset_ramp(self) -> None:
        """Start the force ramp-in again (after a fault)."""
        self._gain, self._armed, self._resume_to = 0.0, False, 0.0
        self.gap = None

    @property
    def gap_limit_s(self) -> float:
        """The longest gap that is bridged, s: the device's watchdog period, else `GAP_S`."""
        info = getattr(self.device, "info", None)
        watchdog_us = getattr(info, "watchdog_us", 0)
        return watchdog_us * 1e-6 if watchdog_us else GAP_S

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

    # ------------------------------------------------------------------ run
    def run(self, duration_s: float | None = None) -> LoopStats:
        """Run until ``duration_s`` elapses, `stop` is called or the link is lost."""
        run_fixed_rate(self, [self], duration_s)
        return self.stats

    def recent_periods(self, seconds: float) -> np.ndarray:
        """Periods between the tick starts of the last ``seconds`` (at most 65,535), s."""
        return self.periods.recent_periods(seconds, self.period)

    def take_priority(self) -> None:
        """Ask for SCHED_FIFO for the calling thread, and spin for what it got."""
        self.stats.priority = realtime_priority()
        self._spin_s = spin_margin_s(self.stats.priority)

    def wait(self, deadline: float) -> None:
        """The loop's wait for a deadline (perf_counter, s): `wait_until` with its margin."""
        wait_until(deadline, self._spin_s)

    def _tick(self, t: float, stage_sum: dict[str, float]) -> None:
        """One tick in stages, as CHAI3D's tool does: read the device, compute the force,
        apply it (command the tensions and hand the tick to the observers)."""
        clock = time.perf_counter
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
        step = render_force(self.scene, t, x, desired, commanded, deepest, name)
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
        if faults:
            name = f"device fault 0x{faults:x}"
            if name not in self.stats.faults:
                self.stats.faults.append(name)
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
        pending = self._pending_regions
        if pending is not None and (self.state is None or not self.state.step.in_contact):
            self.scene.set_regions(pending)
            self._pending_regions = None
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
            self._held_off(contact_force, deepest, name)
        commanded = (gain * desired[0], gain * desired[1], gain * desired[2])
        return desired, commanded, gain, deepest, name

    def _held_off(self, force_n: float, deepest: Contact | None, name: str) -> None:
        """The ramp-in waits: count it, note when (`held_off_spans`) and say why."""
        t = self.stats.ticks * self.period
        self.stats.held_off_s += self.period
        spans = self.held_off_spans
        if spans and t - spans[-1][1] < 2.5 * self.period:
            spans[-1] = (spans[-1][0], t)
        else:
            spans.append((t, t))
        depth = deepest.depth if deepest is not None else 0.0
        at_start = self.recovery.recoveries == 0 and not self.stats.faults
        self.stats.held_off = held_off_message(depth, name, force_n, at_start, self.ramp_below)

    def _publish(self, tick: TickState) -> None:
        """The tick is done: the latest state, the recorder and every observer."""
        self.state = tick
        if self.recorder is not None:
            try:
                self.recorder.append(tick)
            except OSError as exc:
                self.drop_recorder(exc)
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

    def drop_recorder(self, exc: OSError) -> None:
        """The recording failed (a full disk, a folder removed): stop it, say why in
        `LoopStats.record_error`, and run on; what was written stays readable."""
        recorder, self.recorder = self.recorder, None
        if recorder is not None:
            with contextlib.suppress(OSError):
                os.close(recorder.fd)
        where = recorder.path if recorder is not None else "the recording"
        self.stats.record_error = f"{where}: {exc.strerror or exc}"

    def _go_safe(self, t: float, faults: int, x: tuple[float, float, float] | None = None) -> None:
        """Cables to t_min now; the force ramps in again afterwards."""
        safe = self.safe_tensions
        self.device.command(safe)
        self.reset_ramp()
        last = self.state
        if x is None:
            x = last.step.position if last is not None else tuple(self.scene.start.tolist())
        zero = (0.0, 0.0, 0.0)
        step = HapticStep(
            t=t,
            position=x,
            proxy=x,
            desired=zero,
            rendered=zero,
            tensions=safe,
            feasible=False,
            in_contact=False,
        )
        lengths = last.lengths if last is not None else zero
        self._publish(
            TickState(
                step=step, lengths=lengths, mode=self.mode, gain=0.0, safe=True, faults=faults
            )
        )

    def _summarise(self, tally: PeriodTally, stage_sum: dict[str, float]) -> None:
        s = self.stats
        if tally.periods:
            s.duration_s = tally.last - tally.first
            s.rate_hz = tally.periods / s.duration_s if s.duration_s > 0 else 0.0
            s.jitter_p50_ms = tally.jitter_percentile_ms(50)
            s.jitter_p99_ms = tally.jitter_percentile_ms(99)
            s.over_2ms = tally.over_budget
        s.stage_us = {k: 1e6 * v / max(s.ticks, 1) for k, v in stage_sum.items()}
        s.link = self.device.status.stats.as_dict()


class ServoGroup(_Runs):
    """Several devices of one scene in one fixed-rate loop: each tick reads every device,
    renders each finger's own proxy on the same objects, maps each force through its own
    device's filter and commands them all, then measures how close the devices' cables come
    (`device_clearances`) and records every device's row (`Recorder.append`, one row per
    device per tick, in order).

    Each device keeps its own `ServoLoop` (``loops``, named by ``names``): its ramp, its gaps,
    its fault recovery and its `LoopStats`. A fault on one drops that device to t_min and
    recovers it while the others render on. A lost link or a device that keeps faulting ends
    the whole run (every cable to t_min), as it does with one device.

    Args:
        loops: one `ServoLoop` per device, each on its `Scene.for_device` (without recorders).
        clearance_m: the clearance the scene asks for, m; ticks closer are counted.
        fingertip_radius_m: the thimble's radius in the clearance check, m.
        recorder: optional `Recorder` (its header lists the devices in this order).
    """

    def __init__(
        self,
        loops: Sequence[ServoLoop],
        *,
        clearance_m: float,
        fingertip_radius_m: float = THIMBLE_RADIUS_M,
        recorder: Recorder | None = None,
    ):
        if not loops:
            raise ParameterError("a servo group needs at least one device")
        rates = {loop.period for loop in loops}
        if len(rates) != 1:
            raise ParameterError("every device of a servo group runs at the same rate")
        self.loops = list(loops)
        self.names = [loop.scene.devices[0].name for loop in loops]
        self.period = loops[0].period
        self.realtime = loops[0].realtime
        self.periods = loops[0].periods
        self.clearance_m = float(clearance_m)
        self.fingertip_radius_m = float(fingertip_radius_m)
        self.recorder = recorder
        self._init_run()
        self.after_tick: Callable[[ServoGroup], None] | None = None
        self.clearance = [math.nan] * len(self.loops)
        """Each device's least distance to another device's cables this tick, m."""
        self.closest_m = math.inf
        """The least clearance of the run so far, m."""
        self.too_close_ticks = 0
        """Ticks with two devices closer than ``clearance_m``."""
        self.too_close_s: list[tuple[float, float]] = []
        """When the clearance was broken: (from, to), s from the start."""
        self.between: tuple[str, ...] = ()
        """What was closest when the clearance was broken last: device and part, twice."""
        self.interference_us = 0.0
        self._interference_s = 0.0
        self._base_cache: dict[int, tuple] = {}

    @property
    def stats(self) -> LoopStats:
        """The first device's figures, which carry the group's timing (rate, jitter) and
        the recording's failure."""
        return self.loops[0].stats

    @property
    def scene(self) -> Scene:
        """The first device's scene (every device's has the same objects)."""
        return self.loops[0].scene

    def drop_recorder(self, exc: OSError) -> None:
        """The recording failed: stop it and say why (see `ServoLoop.drop_recorder`)."""
        recorder, self.recorder = self.recorder, None
        lead = self.loops[0]
        lead.recorder = recorder
        lead.drop_recorder(exc)

    def run(self, duration_s: float | None = None) -> list[LoopStats]:
        """Run every device until ``duration_s`` elapses, `stop` is called or a link is lost;
        returns each device's `LoopStats`."""
        run_fixed_rate(self, self.loops, duration_s)
        ticks = max(self.stats.ticks, 1)
        self.interference_us = 1e6 * self._interference_s / ticks
        return [loop.stats for loop in self.loops]

    def _bases(self, k: int) -> tuple:
        """Device ``k``'s base points in the world (floats, m), kept until its base changes."""
        scene = self.loops[k].scene
        key = (scene.geometry, scene.placement)
        cached = self._base_cache.get(k)
        if cached is None or cached[0] != key:
            points = scene.placement.base_points(scene.geometry)
            cached = (key, tuple(tuple(float(c) for c in b) for b in points))
            self._base_cache[k] = cached
        return cached[1]

    def interfere(self, t: float) -> None:
        """This tick's clearance between every pair of devices (world frame), m
        (`device_clearances`)."""
        a = time.perf_counter()
        tips = [None if loop.state is None else loop.state.step.position for loop in self.loops]
        bases = [self._bases(k) for k in range(len(self.loops))]
        clearance, worst, parts = device_clearances(bases, tips, self.fingertip_radius_m)
        self.clearance = clearance
        self.closest_m = min(self.closest_m, worst)
        if worst < self.clearance_m:
            self.too_close_ticks += 1
            i, part_i, j, part_j = parts
            self.between = (self.names[i], _part(part_i), self.names[j], _part(part_j))
            spans = self.too_close_s
            if spans and t - spans[-1][1] < 2.5 * self.period:
                spans[-1] = (spans[-1][0], t)
            else:
                spans.append((t, t))
        self._interference_s += time.perf_counter() - a

    def record(self) -> None:
        """This tick's rows, one per device, in order."""
        recorder = self.recorder
        if recorder is None:
            return
        try:
            for k, loop in enumerate(self.loops):
                if loop.state is not None:
                    recorder.append(loop.state, k, self.clearance[k])
        except OSError as exc:
            self.drop_recorder(exc)

    def interference(self) -> dict[str, Any]:
        """The run's clearance figures: the clearance asked (m), the closest approach (m),
        ticks and spans below it, what was closest, and the check's cost per tick (µs)."""
        return {
            "clearance_m": self.clearance_m,
            "closest_m": round(self.closest_m, 6) if math.isfinite(self.closest_m) else None,
            "too_close_ticks": self.too_close_ticks,
            "too_close_spans_s": [[round(a, 3), round(b, 3)] for a, b in self.too_close_s[:50]],
            "between": list(self.between),
            "check_us": round(self.interference_us, 2),
        }


def _part(k: int) -> str:
    return f"cable {k}" if k else "fingertip"


def run_fixed_rate(
    owner: ServoLoop | ServoGroup, loops: Sequence[ServoLoop], duration_s: float | None
) -> None:
    """The fixed-rate loop of one device (``owner`` is its `ServoLoop`) or of several (a
    `ServoGroup`): open every device, tick each in order on one clock, command t_min and close
    them all at the end. The periods are measured between tick starts; every device's
    `LoopStats` gets the run's timing and its own stages."""
    first = loops[0]
    first.take_priority()
    for loop in loops[1:]:
        loop.stats.priority, loop._spin_s = first.stats.priority, first._spin_s
    group = owner if isinstance(owner, ServoGroup) else None
    stage_sums = [dict.fromkeys(STAGES, 0.0) for _ in loops]
    tally = PeriodTally(first.period)
    period, realtime = first.period, first.realtime
    opened: list[ServoLoop] = []
    with realtime_section():
        try:
            for loop in loops:
                loop.device.open()
                opened.append(loop)
                loop.pipeline.reset(loop.scene.start)
            clock = time.perf_counter
            t0 = clock()
            deadline = t0
            n_max = None if duration_s is None else max(1, round(duration_s / period))
            ticks = 0
            missed = 0
            while not (owner.halted or owner.stop_event.is_set()) and (
                n_max is None or ticks < n_max
            ):
                if realtime:
                    first.wait(deadline)
                start = clock()
                tally.add(start)
                owner.periods.add(start)
                t = start - t0
                for loop, stage_sum in zip(loops, stage_sums, strict=True):
                    loop._tick(t, stage_sum)
                    loop.stats.ticks += 1
                ticks += 1
                if group is not None:
                    group.interfere(t)
                    group.record()
                if owner.after_tick is not None:
                    owner.after_tick(owner)  # type: ignore[arg-type]
                deadline += period
                if clock() > deadline:
                    missed += 1
                    for loop in loops:
                        loop.stats.missed = missed
                    if realtime and clock() > deadline + period:
                        deadline = clock()  # do not try to catch up a backlog
                if any(loop.stats.link_lost or loop.stats.gave_up for loop in loops):
                    break
        finally:
            for loop in opened:
                loop.device.command(loop.safe_tensions)
                loop.device.close()
            for recorder, dropper in [(loop.recorder, loop) for loop in loops] + (
                [(group.recorder, group)] if group is not None else []
            ):
                if recorder is not None:
                    try:
                        recorder.flush()
                    except OSError as exc:
                        dropper.drop_recorder(exc)
    for loop, stage_sum in zip(loops, stage_sums, strict=True):
        loop._summarise(tally, stage_sum)
