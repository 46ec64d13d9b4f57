"""The device emulator: what firmware does, as a separate process (``tchi-web emulate``).

`DeviceEmulator` integrates `FingerPhysics` at 1 kHz, answers every tick with encoder counts and
the tensions it applies (commands clamped to its own limits, compared in float32), starts a
session on every ENABLE (faults cleared, the sequence window restarted, DEVICE_INFO sent), and
runs a watchdog: no valid command for 20 ms drops every cable to t_min and raises the WATCHDOG
fault until the host sends ENABLE. Garbage input is counted and ignored. ``docs/protocol.md``
is the contract it follows, as the C reference firmware in ``firmware/`` does.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import math
import socket
import threading
import time

from tchi_web.core import TensionLimits
from tchi_web.devices.protocol import (
    COMMAND_PAYLOAD,
    CommandMode,
    DeviceInfo,
    Fault,
    Frame,
    MessageType,
    Sample,
    SequenceTracker,
    Status,
    encode,
    f32,
    now_us,
)
from tchi_web.devices.realtime import EMULATOR_PRIORITY, realtime_priority, realtime_section
from tchi_web.devices.simulated import FingerPhysics
from tchi_web.devices.uri import Transport

__all__ = ["DeviceEmulator"]


class DeviceEmulator:
    """Firmware in a process: physics at ``rate_hz``, samples out, commands in, a watchdog.

    Args:
        transport: where the host talks to it (UDP or a pty).
        physics: the simulated world.
        limits: the firmware's own tension limits.
        monitor: optional extra UDP address that gets a copy of every sample (for tests).
    """

    def __init__(
        self,
        transport: Transport,
        physics: FingerPhysics,
        limits: TensionLimits,
        *,
        rate_hz: float = 1000.0,
        watchdog_s: float = 0.020,
        monitor: tuple[str, int] | None = None,
    ):
        self.transport, self.physics, self.limits = transport, physics, limits
        self.period = 1.0 / rate_hz
        self.watchdog_s = watchdog_s
        self.monitor = monitor
        self._monitor_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if monitor else None
        self.enabled = False
        self.faults = Fault.NONE
        self.saturated = False
        self.last_command = time.monotonic()
        self.seq = 0
        self.tracker = SequenceTracker(stats=transport.stats)
        self.stop_event = threading.Event()
        self.halted = False  # set by `halt`, from a signal handler

    def halt(self) -> None:
        """Stop serving after the period under way. Safe in a signal handler: it only assigns a
        flag (``stop_event.set()`` takes a lock the interrupted thread may hold)."""
        self.halted = True

    def info(self) -> DeviceInfo:
        """This device's DEVICE_INFO: its hardware record and limits."""
        hw = self.physics.hardware
        release = importlib.metadata.version("tchi-web").split(".")
        major, minor, patch = ([int(p) if p.isdigit() else 0 for p in release[:3]] + [0, 0])[:3]
        return DeviceInfo(
            home_lengths_m=hw.home_lengths_m,
            counts_per_turn=hw.counts_per_turn,
            gear_ratio=hw.gear_ratio,
            pulley_radius_m=hw.pulley_radius_m,
            t_min=self.limits.t_min,
            t_max=self.limits.t_max,
            watchdog_us=round(self.watchdog_s * 1e6),
            sample_period_us=round(self.period * 1e6),
            firmware="tchi-web emulate",
            version=(major, minor, patch),
        )

    def _send(self, type_: MessageType, payload: bytes) -> bytes:
        self.seq += 1
        data = encode(type_, self.seq, now_us(), payload)
        self.transport.send(data)
        return data

    def _handle(self, frame: Frame, now: float) -> None:
        if frame.type == MessageType.ENABLE:  # a new session, whatever its sequence number
            self.enabled, self.faults, self.saturated = True, Fault.NONE, False
            self.last_command = now
            self.tracker.restart(frame.seq)
            self._send(MessageType.DEVICE_INFO, self.info().pack())
        elif frame.type == MessageType.DISABLE:  # always obeyed: the safe direction
            self.enabled, self.saturated = False, False
            self.physics.set_tensions([self.limits.t_min] * 3)
        elif frame.type == MessageType.COMMAND:
            if not self.enabled or not self.tracker.accept(frame.seq):
                return  # disabled, stale or repeated: ignored, and no fault
            if len(frame.payload) != COMMAND_PAYLOAD.size:
                self.transport.stats.corrupt += 1
                return
            mode, *values = COMMAND_PAYLOAD.unpack(frame.payload)
            if mode not in (CommandMode.TENSION, CommandMode.CURRENT) or not all(
                math.isfinite(v) for v in values
            ):
                self.faults |= Fault.BAD_COMMAND  # ignored; latched until ENABLE
                return
            if mode == CommandMode.CURRENT:  # currents, A
                values = [float(self.physics.hardware.tension_from_current(v)) for v in values]
            lo, hi = f32(self.limits.t_min), f32(self.limits.t_max)  # compared as sent
            clamped = [min(max(f32(v), lo), hi) for v in values]
            self.saturated = any(c != f32(v) for c, v in zip(clamped, values, strict=True))
            self.physics.set_tensions(clamped)
            self.last_command = now
        # HEARTBEAT keeps a link alive; it does not feed the watchdog

    def command_age_us(self, now: float) -> int:
        """How long ago (µs, whole) the last valid COMMAND (or ENABLE) came, at ``now``
        (monotonic s): what a sample reports and the watchdog judges."""
        return int(1e6 * (now - self.last_command))

    def tick(self, dt: float) -> None:
        now = time.monotonic()
        for frame in self.transport.receive():
            self._handle(frame, now)
        age_us = self.command_age_us(now)  # judged as reported: whole µs
        if self.enabled and age_us > round(self.watchdog_s * 1e6):
            self.enabled, self.saturated = False, False
            self.faults |= Fault.WATCHDOG
            self.physics.set_tensions([self.limits.t_min] * 3)
        self.physics.step(dt)
        status = Status.CALIBRATED | (Status.ENABLED if self.enabled else 0)
        if self.saturated:
            status |= Status.SATURATED
        sample = Sample(
            self.physics.counts,
            self.physics.applied_n,
            age_us,
            status,
            self.faults,
        )
        data = self._send(MessageType.SAMPLE, sample.pack())
        if self._monitor_sock is not None and self.monitor is not None:
            with contextlib.suppress(OSError):
                self._monitor_sock.sendto(data, self.monitor)

    def serve(self) -> None:
        """Run until `stop_event` is set or `halt` is called (by SIGTERM/SIGINT in the CLI),
        as the servo loop runs (`realtime_section`: what is loaded is frozen, so a collection
        never scans the scene's objects)."""
        realtime_priority(EMULATOR_PRIORITY)
        with realtime_section():
            self._serve()

    def _serve(self) -> None:
        next_tick = time.monotonic()
        last = next_tick
        while not (self.halted or self.stop_event.is_set()):
            now = time.monotonic()
            self.tick(min(now - last, 0.01))
            last = now
            next_tick += self.period
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.monotonic()
        self.physics.set_tensions([self.limits.t_min] * 3)
        self.transport.close()
