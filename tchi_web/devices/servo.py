"""The servo loop: a fixed-rate thread that reads the device, renders, maps and commands.

Each tick (default 1 kHz): read the device's newest sample; forward kinematics (eq. 4) of its
cable lengths; the controller (the paper's three modes: ``force`` renders the scene's contact
forces, ``position`` pulls the fingertip towards a target point, ``combined`` does both); the
feasibility filter `map_force`; command the tensions; record the tick.

Safety, as mature haptic SDKs do it: forces ramp in over ``ramp_s`` at start and after any
fault, and the ramp only begins once the unramped force is small (a finger that starts inside
the back is not slammed); a stale sample or a lost link commands t_min at once; tensions never
leave the limits. The loop sleeps to just before each deadline and spins the rest, and lowers
Python's thread switch interval so a busy web server cannot hold the GIL for long.
"""

from __future__ import annotations

import gc
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from tchi_web.core import SingularPoseError, UnreachableError, forward_kinematics, map_force
from tchi_web.devices.device import (
    DeviceError,
    FingerPhysics,
    HapticDevice,
    SimulatedDevice,
    parse_device_uri,
    scripted_target,
)
from tchi_web.devices.link import LinkDevice, SerialTransport, UdpTransport
from tchi_web.devices.recording import MODES, Recorder, ReplayDevice
from tchi_web.haptics.scene import HapticPipeline, Scene

__all__ = ["LoopStats", "Mode", "ServoLoop", "TickState", "open_device", "scene_target"]

Mode = Literal["force", "position", "combined"]
STAGES = ("read", "kinematics", "contact", "map", "command", "record")


@dataclass(frozen=True, slots=True)
class TickState:
    """What the loop did on its last tick (for the app and tests); SI units."""

    t: float
    position: tuple[float, float, float]
    lengths: tuple[float, float, float]
    proxy: tuple[float, float, float]
    desired: tuple[float, float, float]
    rendered: tuple[float, float, float]
    tensions: tuple[float, float, float]
    feasible: bool
    in_contact: bool
    depth: float
    object: str
    layer: str
    gain: float
    safe: bool  # t_min commanded because of a stale sample, a fault or the base plane
    faults: int


@dataclass
class LoopStats:
    """Figures of a run (periods measured between tick starts)."""

    ticks: int = 0
    missed: int = 0
    rate_hz: float = 0.0
    jitter_p50_ms: float = 0.0
    jitter_p99_ms: float = 0.0
    over_2ms: int = 0
    link_lost: bool = False
    stale: int = 0
    faults: list[str] = field(default_factory=list)
    stage_us: dict[str, float] = field(default_factory=dict)
    link: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    message: str = ""
    priority: str = ""

    def as_dict(self) -> dict:
        return {
            "ticks": self.ticks,
            "missed": self.missed,
            "rate_hz": round(self.rate_hz, 3),
            "jitter_p50_ms": round(self.jitter_p50_ms, 4),
            "jitter_p99_ms": round(self.jitter_p99_ms, 4),
            "over_2ms": self.over_2ms,
            "link_lost": self.link_lost,
            "stale": self.stale,
            "faults": self.faults,
            "stage_us": {k: round(v, 2) for k, v in self.stage_us.items()},
            "link": self.link,
            "duration_s": round(self.duration_s, 4),
            "message": self.message,
        }


def realtime_priority(level: int = 40) -> str:
    """Ask the OS to run the calling thread under SCHED_FIFO (as haptic servo threads do).

    Late wake-ups from sleep, not the work, are what make a Python loop miss 2 ms; a real-time
    policy removes most of them. Needs root or CAP_SYS_NICE; without it the thread stays
    normal. Returns what the thread got.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(level))
    except (AttributeError, PermissionError, OSError):
        return "normal"
    return f"SCHED_FIFO {level}"


def scene_target(
    script: str, scene: Scene, *, speed: float = 0.05, rate_hz: float = 1000.0
) -> Callable[[float], tuple[float, float, float]]:
    """The simulated user's target motion for a script in a scene: t (s) -> position (m).

    ``palpate`` is the scripted palpation session on the scene's back
    (`palpation_trajectory`), repeated for as long as the device runs; the other scripts are
    those of `scripted_target`, from the scene's start.
    """
    if script != "palpate":
        return scripted_target(script, scene.start, speed=speed)
    if scene.anatomy is None:
        raise DeviceError("the palpate script needs a scene with the back")
    from tchi_web.haptics.trajectory import palpation_trajectory

    trajectory = palpation_trajectory(scene.anatomy, rate_hz=rate_hz)
    return scripted_target("trajectory", scene.start, trajectory=trajectory, repeat=True)


def open_device(uri: str, scene: Scene, *, rate_hz: float = 1000.0) -> HapticDevice:
    """The device behind a URI for a scene (see `tchi_web.devices.device`)."""
    kind, address, options = parse_device_uri(uri)
    g, hw, lim = scene.geometry, scene.hardware, scene.limits
    if kind == "sim":
        unknown = set(options) - {"script", "speed"}
        if unknown:
            raise DeviceError(f"device URI {uri!r}: unknown option {sorted(unknown)[0]!r}")
        name = options.get("script", "hold")
        try:
            speed = float(options.get("speed", 0.05))
        except ValueError:
            raise DeviceError(f"device URI {uri!r}: speed must be a number (m/s)") from None
        target = scene_target(name, scene, speed=speed, rate_hz=rate_hz)
        physics = FingerPhysics(g, hw, lim, scene.start, target)
        return SimulatedDevice(g, hw, lim, physics, rate_hz)
    if kind == "udp":
        host, port = address.rsplit(":", 1)
        return LinkDevice(UdpTransport.connect(host, int(port)), uri, g, hw, lim, rate_hz=rate_hz)
    if kind == "serial":
        try:
            baud = int(options.get("baud", 921600))
        except ValueError:
            raise DeviceError(f"device URI {uri!r}: baud must be a whole number") from None
        return LinkDevice(SerialTransport.open(address, baud), uri, g, hw, lim, rate_hz=rate_hz)
    return ReplayDevice(address, g, hw, lim, rate_hz)


class _PeriodTally:
    """Figures of a run's tick periods in bounded memory, however long it runs.

    A histogram of the jitter |period - nominal| in 0.1 µs bins up to 20 ms (the last bin
    holds everything longer), the count of periods over 2 ms, and the first and last start.
    """

    _BIN_S = 1e-7
    _BINS = 200_001

    def __init__(self, period_s: float):
        self.period_s = period_s
        self.bins = [0] * self._BINS
        self.periods = 0
        self.over_2ms = 0
        self.first = self.last = 0.0
        self._started = False

    def add(self, start_s: float) -> None:
        """Count the period ending at this tick start (perf_counter, s)."""
        if not self._started:
            self.first = self.last = start_s
            self._started = True
            return
        period = start_s - self.last
        self.last = start_s
        self.periods += 1
        self.over_2ms += period > 0.002
        self.bins[min(int(abs(period - self.period_s) / self._BIN_S), self._BINS - 1)] += 1

    def jitter_percentile_ms(self, q: float) -> float:
        """The q-th percentile of the jitter (the middle of its bin), ms."""
        rank = q / 100.0 * (self.periods - 1)
        seen = 0
        for i, count in enumerate(self.bins):
            seen += count
            if seen > rank:
                return (i + 0.5) * self._BIN_S * 1e3
        return (self._BINS - 0.5) * self._BIN_S * 1e3


class ServoLoop:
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
    """

    def __init__(
        self,
        device: HapticDevice,
        scene: Scene,
        *,
        mode: Mode = "force",
        rate_hz: float = 1000.0,
        target: Sequence[float] | None = None,
        guide_stiffness: float = 150.0,
        guide_damping: float = 4.0,
        ramp_s: float = 0.5,
        ramp_below_n: float = 1.0,
        stale_s: float = 0.003,
        recorder: Recorder | None = None,
        realtime: bool = True,
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if not (math.isfinite(rate_hz) and 10.0 <= rate_hz <= 20000.0):
            raise ValueError(f"rate_hz must be between 10 and 20000, got {rate_hz}")
        self.device, self.scene, self.mode = device, scene, mode
        self.period = 1.0 / rate_hz
        self.pipeline = HapticPipeline(scene)
        self.target = tuple(float(c) for c in (target if target is not None else scene.start))
        self.kg, self.bg = guide_stiffness, guide_damping
        self.ramp_s, self.ramp_below = ramp_s, ramp_below_n
        self.stale_s = stale_s
        self.recorder = recorder
        self.realtime = realtime
        self.stop_event = threading.Event()
        self.state: TickState | None = None
        self.stats = LoopStats()
        self.thread: threading.Thread | None = None
        t_min = scene.limits.t_min
        self._safe = (t_min, t_min, t_min)
        self._gain = 0.0
        self._armed = False
        self._last_x: tuple[float, float, float] | None = None
        self.after_tick: Callable[[ServoLoop], None] | None = None  # e.g. publish the state
        self._spin_s = 0.0006
        self._starts = np.zeros(1 << 16)  # ring of tick start times, s (perf_counter)
        self._n_starts = 0

    # -------------------------------------------------------------- control
    def set_target(self, position: Sequence[float]) -> None:
        """Move the position-control target (and a simulated user's hand), m."""
        self.target = (float(position[0]), float(position[1]), float(position[2]))
        self.device.set_target(self.target)

    def release_hand(self) -> None:
        """Give a simulated user's hand back to its script (after `set_target`)."""
        self.device.set_target(None)

    def reset_ramp(self) -> None:
        """Start the force ramp-in again (after a fault)."""
        self._gain, self._armed = 0.0, False

    def _ramp(self, magnitude: float) -> float:
        if not self._armed:
            if magnitude > self.ramp_below:
                return 0.0
            self._armed = True
        self._gain = min(1.0, self._gain + self.period / self.ramp_s)
        return self._gain

    # ------------------------------------------------------------------ run
    def start(self, duration_s: float | None = None) -> threading.Thread:
        """Run in a daemon thread; returns it."""
        self.thread = threading.Thread(
            target=self.run, args=(duration_s,), name="tchi-servo", daemon=True
        )
        self.thread.start()
        return self.thread

    def stop(self, timeout: float = 2.0) -> None:
        self.stop_event.set()
        if self.thread is not None and self.thread is not threading.current_thread():
            self.thread.join(timeout)

    def run(self, duration_s: float | None = None) -> LoopStats:
        """Run until ``duration_s`` elapses, `stop` is called or the link is lost."""
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, 0.0005))
        self._take_priority()
        gc.freeze()  # what exists now is never scanned again
        device, stats = self.device, self.stats
        stage_sum = dict.fromkeys(STAGES, 0.0)
        tally = _PeriodTally(self.period)
        device.open()
        self.pipeline.reset(self.scene.start)
        clock = time.perf_counter
        t0 = clock()
        deadline = t0
        n_max = None if duration_s is None else max(1, round(duration_s / self.period))
        try:
            while not self.stop_event.is_set() and (n_max is None or stats.ticks < n_max):
                if self.realtime:
                    self._wait(deadline)
                start = clock()
                tally.add(start)
                self._starts[self._n_starts & 0xFFFF] = start
                self._n_starts += 1
                self._tick(start - t0, stage_sum)
                stats.ticks += 1
                if self.after_tick is not None:
                    self.after_tick(self)
                deadline += self.period
                if clock() > deadline:
                    stats.missed += 1
                    if self.realtime and clock() > deadline + self.period:
                        deadline = clock()  # do not try to catch up a backlog
                if stats.link_lost:
                    break
        finally:
            device.command(self._safe)
            device.close()
            sys.setswitchinterval(switch)
            if self.recorder is not None:
                self.recorder.flush()
        self._summarise(tally, stage_sum)
        return stats

    def recent_periods(self, seconds: float) -> np.ndarray:
        """Periods between the tick starts of the last ``seconds`` (at most 65,535), s."""
        n = min(self._n_starts, len(self._starts), int(seconds / self.period) + 1)
        end = self._n_starts
        idx = np.arange(end - n, end) & 0xFFFF
        return np.diff(self._starts[idx])

    def _take_priority(self) -> None:
        """Ask for SCHED_FIFO for the calling thread; spin less before deadlines if granted."""
        self.stats.priority = realtime_priority()
        self._spin_s = 0.00015 if self.stats.priority != "normal" else 0.0006

    def _wait(self, deadline: float) -> None:
        """Sleep to just before the deadline, then spin the rest.

        Under SCHED_FIFO the OS wakes the thread within ~0.1 ms, so 0.15 ms of spinning is
        enough; without it sleeps overshoot by up to a millisecond, so it spins 0.6 ms. Young-
        generation garbage collection is done here, in the slack, not inside a tick.
        """
        delay = deadline - time.perf_counter()
        if delay > 0.0008 and gc.get_count()[0] > 350:
            gc.collect(0)  # before the threshold (700) would make a tick do it
            delay = deadline - time.perf_counter()
        margin = self._spin_s
        if delay > margin + 0.0001:
            time.sleep(delay - margin)
        while time.perf_counter() < deadline:
            pass

    def _tick(self, t: float, stage_sum: dict[str, float]) -> None:
        clock = time.perf_counter
        device, scene = self.device, self.scene
        a = clock()
        device.advance(self.period)  # simulated and replayed worlds move on one period
        sample = device.read()
        status = device.status
        b = clock()
        stage_sum["read"] += b - a
        faults = int(sample.faults) if sample is not None else 0
        if not status.link_ok:
            self.stats.link_lost = True
            self.stats.message = status.message or "device link lost"
            self._go_safe(t, faults)
            return
        if sample is None or (self.realtime and time.monotonic() - sample.t > self.stale_s):
            self.stats.stale += 1
            self._go_safe(t, faults)
            return
        if faults:
            name = f"device fault 0x{faults:x}"
            if name not in self.stats.faults:
                self.stats.faults.append(name)
            self._go_safe(t, faults)
            return
        try:
            x = tuple(forward_kinematics(scene.geometry, sample.lengths).tolist())
        except UnreachableError:
            self.stats.stale += 1
            self._go_safe(t, faults)
            return
        c = clock()
        stage_sum["kinematics"] += c - b
        if self.mode == "position":  # the mode is fixed: contacts are never rendered
            desired, deepest, name = (0.0, 0.0, 0.0), None, ""
        else:
            desired, deepest, name = self.pipeline.contact(t, x)
        contact_force = math.sqrt(sum(f * f for f in desired))
        if self.mode != "force":
            v = (
                (0.0, 0.0, 0.0)
                if self._last_x is None
                else tuple((x[i] - self._last_x[i]) / self.period for i in range(3))
            )
            g = self.target
            desired = tuple(desired[i] + self.kg * (g[i] - x[i]) - self.bg * v[i] for i in range(3))
        self._last_x = x
        gain = self._ramp(contact_force)  # only contact can slam a finger; guidance ramps in
        scaled = (gain * desired[0], gain * desired[1], gain * desired[2])
        d = clock()
        stage_sum["contact"] += d - c
        try:
            mapped = map_force(scene.geometry, x, scaled, scene.limits, scene.strategy)
        except SingularPoseError:
            self._go_safe(t, faults, x)
            return
        lo, hi = scene.limits.t_min, scene.limits.t_max
        tensions = tuple(min(max(v, lo), hi) for v in mapped.tensions.tolist())
        e = clock()
        stage_sum["map"] += e - d
        device.command(tensions)
        f = clock()
        stage_sum["command"] += f - e
        rendered = tuple(mapped.force.tolist())
        proxy = deepest.proxy if deepest is not None else x
        depth = deepest.depth if deepest is not None else 0.0
        layer = deepest.layer if deepest is not None else ""
        self.state = TickState(
            t,
            x,
            sample.lengths,
            proxy,
            desired,
            rendered,
            tensions,
            mapped.feasible,
            deepest is not None,
            depth,
            name,
            layer,
            gain,
            False,
            faults,
        )
        if self.recorder is not None:
            self.recorder.append(
                t,
                x,
                sample.lengths,
                proxy,
                desired,
                rendered,
                tensions,
                depth,
                mapped.feasible,
                deepest is not None,
                MODES.index(self.mode),
                layer,
                name,
                faults,
                sample.seq,
            )
        stage_sum["record"] += clock() - f

    def _go_safe(self, t: float, faults: int, x=None) -> None:
        """Cables to t_min now; the force ramps in again afterwards."""
        self.device.command(self._safe)
        self.reset_ramp()
        last = self.state
        x = x or (last.position if last is not None else tuple(self.scene.start.tolist()))
        zero = (0.0, 0.0, 0.0)
        self.state = TickState(
            t,
            x,
            last.lengths if last else zero,
            x,
            zero,
            zero,
            self._safe,
            False,
            False,
            0.0,
            "",
            "",
            0.0,
            True,
            faults,
        )
        if self.recorder is not None:
            self.recorder.append(
                t,
                x,
                self.state.lengths,
                x,
                zero,
                zero,
                self._safe,
                0.0,
                False,
                False,
                MODES.index(self.mode),
                "",
                "",
                faults,
                0,
            )

    def _summarise(self, tally: _PeriodTally, stage_sum: dict[str, float]) -> None:
        s = self.stats
        if tally.periods:
            s.duration_s = tally.last - tally.first
            s.rate_hz = tally.periods / s.duration_s if s.duration_s > 0 else 0.0
            s.jitter_p50_ms = tally.jitter_percentile_ms(50)
            s.jitter_p99_ms = tally.jitter_percentile_ms(99)
            s.over_2ms = tally.over_2ms
        s.stage_us = {k: 1e6 * v / max(s.ticks, 1) for k, v in stage_sum.items()}
        link = self.device.status.stats
        s.link = link.as_dict()
