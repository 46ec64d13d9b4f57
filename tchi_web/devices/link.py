"""The live driver (host side of protocol v1) over UDP or a serial line, and the device emulator.

`LinkDevice` talks to firmware: it enables the device, reads the newest SAMPLE each servo tick
(counting lost, late, duplicated, reordered and corrupt frames), sends a COMMAND every tick, and
reports the link lost when no valid sample has come for ``lost_after_s`` (40 ms; the servo loop
already commands t_min after 3 ms without a fresh sample).

`DeviceEmulator` is what firmware would do, as a separate process (``tchi-web emulate``): it
integrates `FingerPhysics` at 1 kHz, answers every tick with encoder counts and the tensions it
applies (commands clamped to its own limits), and runs a watchdog: no valid command for 20 ms
drops every cable to t_min and raises the WATCHDOG fault until the host sends ENABLE. Garbage
input is counted and ignored.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import threading
import time
import tty
from typing import Any

from tchi_web.core import Geometry, HardwareSpec, TensionLimits, VecLike
from tchi_web.devices.device import (
    DeviceSample,
    DeviceStatus,
    FingerPhysics,
    HapticDevice,
    tchi_specs,
)
from tchi_web.devices.protocol import (
    Command,
    Fault,
    Frame,
    FrameError,
    LinkStats,
    MessageType,
    Sample,
    SequenceTracker,
    Status,
    StreamDecoder,
    decode,
    encode,
)
from tchi_web.devices.realtime import EMULATOR_PRIORITY, realtime_priority
from tchi_web.devices.registry import DeviceError, DeviceURI, Transport, register_transport

__all__ = [
    "SERIAL_BAUD",
    "DeviceEmulator",
    "LinkDevice",
    "SerialTransport",
    "UdpTransport",
    "open_pty",
]

SERIAL_BAUD = 921600
"""Default serial line rate, baud: a 40-byte frame each way every 1 ms needs about 800 kbaud."""
LOST_AFTER_S = 0.040
"""No valid sample for this long (s) is a lost link (the loop commands t_min after 3 ms)."""
LATE_AFTER_US = 5000
"""A sample arriving this much later (µs) than the fastest one's clock offset counts as late."""


def _now_us() -> int:
    return time.monotonic_ns() // 1000


def _check_udp(uri: DeviceURI) -> None:
    uri.host_port()


@register_transport("udp", example="udp://HOST:PORT", check=_check_udp)
class UdpTransport:
    """One frame per datagram to a fixed peer (host side) or to whoever spoke last (device)."""

    name = "udp"

    def __init__(self, sock: socket.socket, peer: tuple[str, int] | None = None):
        self.sock = sock
        self.sock.setblocking(False)
        self.peer = peer
        self.stats = LinkStats()
        self.error = ""

    @classmethod
    def connect(cls, uri: DeviceURI) -> UdpTransport:
        host, port = uri.host_port()
        try:
            peer = (socket.gethostbyname(host), port)
        except OSError as exc:
            raise uri.fail(f"cannot resolve {host} ({exc})") from None
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1" if peer[0].startswith("127.") else "0.0.0.0", 0))
        return cls(sock, peer)

    @classmethod
    def listen(cls, uri: DeviceURI) -> tuple[UdpTransport, str]:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind(uri.host_port())
        except OSError as exc:
            sock.close()
            raise uri.fail(f"cannot listen ({exc})") from None
        host, port = sock.getsockname()
        return cls(sock), f"udp://{host}:{port}"

    def send(self, data: bytes) -> None:
        if self.peer is None:
            return
        with contextlib.suppress(OSError):  # peer gone or buffer full: the watchdog handles it
            self.sock.sendto(data, self.peer)

    def receive(self) -> list[Frame]:
        frames = []
        while True:
            try:
                data, sender = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable from a dead peer
                continue
            try:
                frames.append(decode(data))
            except FrameError:
                self.stats.corrupt += 1
                continue
            if self.peer is None or sender != self.peer:
                self.peer = sender  # the device answers whoever commands it
        return frames

    def close(self) -> None:
        self.sock.close()


def _check_serial(uri: DeviceURI) -> None:
    uri.whole("baud", SERIAL_BAUD)


@register_transport(
    "serial", example="serial://PATH[?baud=N]", options=("baud",), check=_check_serial
)
class SerialTransport:
    """Frames on a byte stream: a USB serial port (pyserial) or a pseudo-terminal fd.

    A full output buffer drops the frame (the watchdog covers it); any other I/O error ends the
    transport: `error` says what failed and `LinkDevice` reports the link lost.
    """

    name = "serial"

    def __init__(self, *, port: Any = None, fd: int | None = None):
        self.port, self.fd = port, fd
        self.decoder = StreamDecoder()
        self.stats = LinkStats()
        self.error = ""

    @classmethod
    def connect(cls, uri: DeviceURI) -> SerialTransport:
        import serial  # pyserial, only needed for serial devices

        try:
            port = serial.Serial(
                uri.address, uri.whole("baud", SERIAL_BAUD), timeout=0, write_timeout=0
            )
        except (serial.SerialException, OSError) as exc:
            raise uri.fail(f"cannot open {uri.address} ({exc})") from None
        return cls(port=port)

    @classmethod
    def listen(cls, uri: DeviceURI) -> tuple[SerialTransport, str]:
        if uri.address != "pty":
            raise uri.fail("the emulator listens on serial://pty (a pseudo-terminal) only")
        master, path = open_pty()
        return cls(fd=master), f"serial://{path}"

    def _failed(self, exc: OSError) -> None:
        if not self.error:
            self.error = f"serial I/O failed ({exc})"

    def send(self, data: bytes) -> None:
        if self.error:
            return
        if self.port is not None:
            import serial

            try:
                self.port.write(data)
            except serial.SerialTimeoutException:  # a full output buffer: drop this frame
                pass
            except (serial.SerialException, OSError) as exc:
                self._failed(exc)
            return
        try:
            os.write(self.fd, data)  # type: ignore[arg-type]
        except BlockingIOError:  # a full pty buffer: drop this frame
            pass
        except OSError as exc:
            self._failed(exc)

    def receive(self) -> list[Frame]:
        if self.error:
            return []
        try:
            if self.port is not None:
                data = self.port.read(self.port.in_waiting or 1)
            else:
                data = os.read(self.fd, 65536)  # type: ignore[arg-type]
        except (BlockingIOError, InterruptedError):
            data = b""
        except OSError as exc:  # pyserial's SerialException is an OSError too
            self._failed(exc)
            data = b""
        frames = self.decoder.feed(data) if data else []
        self.stats.corrupt = self.decoder.corrupt
        return frames

    def close(self) -> None:
        if self.port is not None:
            self.port.close()
        elif self.fd is not None:
            os.close(self.fd)


def open_pty() -> tuple[int, str]:
    """A raw pseudo-terminal pair: (master fd, slave path) for a serial emulator."""
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    os.set_blocking(master, False)
    path = os.ttyname(slave)
    return master, path


class LinkDevice(HapticDevice):
    """The live driver: a TCHI behind protocol v1 on a transport.

    Args:
        transport: any registered `Transport` (`UdpTransport`, `SerialTransport`, ...).
        uri: for messages.
        lost_after_s: no valid sample for this long means the link is lost.
    """

    def __init__(
        self,
        transport: Transport,
        uri: str,
        geometry: Geometry,
        hardware: HardwareSpec,
        limits: TensionLimits,
        *,
        rate_hz: float = 1000.0,
        lost_after_s: float = LOST_AFTER_S,
    ):
        self.transport, self.uri = transport, uri
        self.geometry, self.hardware, self.limits = geometry, hardware, limits
        self.specs = tchi_specs(f"TCHI on {uri}", geometry, hardware, limits, rate_hz)
        self.lost_after_s = lost_after_s
        self._metres_per_count = hardware.metres_per_count
        self.tracker = SequenceTracker(stats=transport.stats)
        self._status = DeviceStatus(stats=transport.stats)
        self._latest: DeviceSample | None = None
        self._last_arrival = 0.0
        self._offset_us: int | None = None
        self._seq = 0

    def _send(self, type_: MessageType, payload: bytes = b"") -> None:
        self._seq += 1
        self.transport.send(encode(type_, self._seq, _now_us(), payload))

    def open(self, timeout_s: float = 2.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._send(MessageType.ENABLE)
            self.command([self.limits.t_min] * 3)
            time.sleep(0.01)
            if self.read() is not None:
                self._status.link_ok = True
                return
        raise DeviceError(f"{self.uri}: no answer from the device within {timeout_s:g} s")

    def close(self) -> None:
        self.command([self.limits.t_min] * 3)
        self._send(MessageType.DISABLE)
        self.transport.close()

    def read(self) -> DeviceSample | None:
        frames = self.transport.receive()
        now = time.monotonic()  # after receiving: a frame's arrival is never before its sending
        for frame in frames:
            if frame.type != MessageType.SAMPLE:
                continue
            try:
                sample = Sample.unpack(frame.payload)
            except FrameError:
                self.transport.stats.corrupt += 1
                continue
            if not self.tracker.accept(frame.seq):
                continue
            arrival_us = int(now * 1e6)
            offset = arrival_us - frame.timestamp_us
            if self._offset_us is None or offset < self._offset_us:
                self._offset_us = offset
            if offset - self._offset_us > LATE_AFTER_US:
                self.transport.stats.late += 1
            c, h, step = sample.counts, self.hardware.home_lengths_m, self._metres_per_count
            self._latest = DeviceSample(
                t=now,
                seq=frame.seq,
                counts=sample.counts,
                lengths=(h[0] + c[0] * step, h[1] + c[1] * step, h[2] + c[2] * step),
                applied=sample.applied,
                status=sample.status,
                faults=sample.faults,
                command_age_s=sample.command_age_us / 1e6,
            )
            self._last_arrival = now
            self._status.faults = sample.faults
        if self.transport.error:
            self._status.link_ok = False
            self._status.message = f"{self.uri}: {self.transport.error}"
        elif self._latest is not None and now - self._last_arrival > self.lost_after_s:
            self._status.link_ok = False
            self._status.message = (
                f"{self.uri}: no valid sample for {1e3 * (now - self._last_arrival):.0f} ms"
            )
        return self._latest

    def command(self, tensions: VecLike) -> None:
        values = (float(tensions[0]), float(tensions[1]), float(tensions[2]))
        self._send(MessageType.COMMAND, Command(values).pack())

    def enable(self) -> None:
        """Clear the device's faults (after a watchdog trip) and accept commands again."""
        self._send(MessageType.ENABLE)

    @property
    def status(self) -> DeviceStatus:
        return self._status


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

    def _handle(self, frame: Frame, now: float) -> None:
        if frame.type == MessageType.ENABLE:
            self.enabled, self.faults = True, Fault.NONE
            self.last_command = now
        elif frame.type == MessageType.DISABLE:
            self.enabled = False
            self.physics.set_tensions([self.limits.t_min] * 3)
        elif frame.type == MessageType.COMMAND:
            try:
                command = Command.unpack(frame.payload)
            except FrameError:
                self.transport.stats.corrupt += 1
                return
            values = command.values
            if not all(math.isfinite(v) for v in values):
                self.faults |= Fault.BAD_COMMAND
                return
            if self.enabled:
                if command.mode == 1:  # currents, A
                    values = tuple(
                        float(self.physics.hardware.tension_from_current(v)) for v in values
                    )
                self.saturated = self.physics.set_tensions(values)
                self.last_command = now

    def tick(self, dt: float) -> None:
        now = time.monotonic()
        for frame in self.transport.receive():
            if self.tracker.accept(frame.seq) or frame.type != MessageType.COMMAND:
                self._handle(frame, now)
        if self.enabled and now - self.last_command > self.watchdog_s:
            self.enabled = False
            self.faults |= Fault.WATCHDOG
            self.physics.set_tensions([self.limits.t_min] * 3)
        self.physics.step(dt)
        status = Status.CALIBRATED | (Status.ENABLED if self.enabled else 0)
        if self.saturated:
            status |= Status.SATURATED
        sample = Sample(
            self.physics.counts,
            tuple(self.physics.applied.tolist()),
            int(1e6 * (now - self.last_command)),
            status,
            self.faults,
        )
        self.seq += 1
        data = encode(MessageType.SAMPLE, self.seq, _now_us(), sample.pack())
        self.transport.send(data)
        if self._monitor_sock is not None and self.monitor is not None:
            with contextlib.suppress(OSError):
                self._monitor_sock.sendto(data, self.monitor)

    def serve(self) -> None:
        """Run until `stop_event` is set (by SIGTERM/SIGINT in the CLI)."""
        realtime_priority(EMULATOR_PRIORITY)
        next_tick = time.monotonic()
        last = next_tick
        while not self.stop_event.is_set():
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
