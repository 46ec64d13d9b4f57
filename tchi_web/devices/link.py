"""The live driver (host side of protocol v1.1) over UDP or a serial line, and the device emulator.

`LinkDevice` talks to firmware: it enables the device, checks the hardware record the device
answers with (DEVICE_INFO) against the scene and adopts what the scene leaves open, reads the
newest SAMPLE each servo tick (counting lost, late, duplicated, reordered and corrupt frames),
sends a COMMAND every tick, and reports the link lost when no valid sample has come for
``lost_after_s`` (40 ms; the servo loop already commands t_min after 3 ms without a fresh
sample). `enable` starts a new session after a fault (the servo loop's recovery).

`DeviceEmulator` is what firmware would do, as a separate process (``tchi-web emulate``): it
integrates `FingerPhysics` at 1 kHz, answers every tick with encoder counts and the tensions it
applies (commands clamped to its own limits, compared in float32), starts a session on every
ENABLE (faults cleared, the sequence window restarted, DEVICE_INFO sent), and runs a watchdog:
no valid command for 20 ms drops every cable to t_min and raises the WATCHDOG fault until the
host sends ENABLE. Garbage input is counted and ignored. ``docs/protocol.md`` is the contract
both follow.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import math
import os
import socket
import struct
import threading
import time
import tty
from dataclasses import replace
from typing import Any

from tchi_web.core import Geometry, HardwareSpec, ParameterError, TensionLimits, VecLike
from tchi_web.devices.device import (
    DeviceSample,
    DeviceStatus,
    FingerPhysics,
    HapticDevice,
    tchi_specs,
)
from tchi_web.devices.protocol import (
    COMMAND_PAYLOAD,
    Command,
    CommandMode,
    DeviceInfo,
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
    "adopt_device_info",
    "open_pty",
]

SERIAL_BAUD = 921600
"""Default serial line rate, baud: a 40-byte frame each way every 1 ms needs about 800 kbaud."""
LOST_AFTER_S = 0.040
"""No valid sample for this long (s) is a lost link (the loop commands t_min after 3 ms)."""
LATE_AFTER_US = 5000
"""A sample arriving this much later (µs) than the fastest one's clock offset counts as late."""


INFO_WAIT_S = 0.1
"""After the first sample, the host waits this long (s) for DEVICE_INFO; none is a v1.0 device."""


def _now_us() -> int:
    return time.monotonic_ns() // 1000


def _f32(value: float) -> float:
    """``value`` rounded to float32, as it travels on the wire."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def adopt_device_info(
    info: DeviceInfo,
    hardware: HardwareSpec,
    limits: TensionLimits,
    explicit: frozenset[str],
    uri: str = "the device",
) -> tuple[HardwareSpec, TensionLimits, list[str]]:
    """Check a device's hardware record against a scene's and fill in what the scene left open.

    Args:
        info: the device's DEVICE_INFO.
        hardware, limits: the scene's.
        explicit: the ``hardware.*`` and ``limits.*`` keys the scene file sets (`Scene.explicit`).

    Returns:
        The hardware and limits to drive the device with, and the names of the fields adopted
        from the device.

    Raises:
        DeviceError: one line naming the field, the device's value and the scene's, when a key
            the scene sets disagrees with the device (beyond float32 rounding), or the scene's
            tension limits lie outside the device's own clamp.
    """

    def show(value: object) -> str:
        if isinstance(value, tuple):
            return "(" + ", ".join(show(v) for v in value) + ")"
        return f"{value:.6g}" if isinstance(value, float) else str(value)

    def refuse(field: str, device: object, scene: object) -> DeviceError:
        return DeviceError(
            f"{uri}: the device's {field} is {show(device)}, the scene's is {show(scene)}: fix "
            f"the scene's [{field.split('.')[0]}] or the device"
        )

    def close(a: float, b: float) -> bool:
        return abs(a - b) <= 1e-6 * max(abs(a), abs(b), 1e-3)

    fields: dict[str, object] = {}
    adopted: list[str] = []
    home = tuple(float(v) for v in info.home_lengths_m)
    if "hardware.home_lengths_m" in explicit:
        if not all(close(a, b) for a, b in zip(home, hardware.home_lengths_m, strict=True)):
            raise refuse("hardware.home_lengths_m", home, hardware.home_lengths_m)
    elif not all(close(a, b) for a, b in zip(home, hardware.home_lengths_m, strict=True)):
        fields["home_lengths_m"] = home
        adopted.append("home_lengths_m")
    if info.counts_per_turn != hardware.counts_per_turn:
        if explicit & {"hardware.encoder_lines", "hardware.quadrature"}:
            raise refuse("hardware counts per turn", info.counts_per_turn, hardware.counts_per_turn)
        fields.update(encoder_lines=int(info.counts_per_turn), quadrature=1)
        adopted.append("counts_per_turn")
    for name, value in (("gear_ratio", info.gear_ratio), ("pulley_radius_m", info.pulley_radius_m)):
        ours = getattr(hardware, name)
        if not close(value, ours):
            if f"hardware.{name}" in explicit:
                raise refuse(f"hardware.{name}", value, ours)
            fields[name] = float(value)
            adopted.append(name)
    try:
        hardware = replace(hardware, **fields) if fields else hardware
    except ParameterError as exc:
        raise DeviceError(f"{uri}: the device's hardware record is not usable ({exc})") from None
    t_min, t_max = limits.t_min, limits.t_max
    if _f32(t_min) < _f32(info.t_min):
        if "limits.t_min" in explicit or "hardware.t_min" in explicit:
            raise refuse("limits.t_min (the device clamps below it)", info.t_min, t_min)
        t_min = info.t_min
        adopted.append("t_min")
    if _f32(t_max) > _f32(info.t_max):
        if "limits.t_max" in explicit:
            raise refuse("limits.t_max (the device clamps above it)", info.t_max, t_max)
        t_max = info.t_max
        adopted.append("t_max")
    try:
        limits = (
            TensionLimits(t_min=t_min, t_max=t_max)
            if (t_min, t_max)
            != (
                limits.t_min,
                limits.t_max,
            )
            else limits
        )
    except ParameterError as exc:
        raise DeviceError(f"{uri}: the device's tension limits are not usable ({exc})") from None
    return hardware, limits, adopted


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
    """The live driver: a TCHI behind protocol v1.1 (or v1.0) on a transport.

    Args:
        transport: any registered `Transport` (`UdpTransport`, `SerialTransport`, ...).
        uri: for messages.
        lost_after_s: no valid sample for this long means the link is lost.
        explicit: the scene's ``hardware.*``/``limits.*`` keys (`Scene.explicit`): the device's
            DEVICE_INFO must match them and fills in the rest (`adopt_device_info`).
        on_adopt: called with the adopted hardware and limits when DEVICE_INFO changed them
            (the servo loop's scene follows).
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
        explicit: frozenset[str] = frozenset(),
        on_adopt: Any = None,
    ):
        self.transport, self.uri = transport, uri
        self.geometry, self.hardware, self.limits = geometry, hardware, limits
        self.rate_hz = rate_hz
        self.specs = tchi_specs(f"TCHI on {uri}", geometry, hardware, limits, rate_hz)
        self.lost_after_s = lost_after_s
        self.explicit = explicit
        self.on_adopt = on_adopt
        self.info: DeviceInfo | None = None
        self.adopted: list[str] = []
        self._directions = (1, 1, 1)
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
        """ENABLE until the first sample; then up to `INFO_WAIT_S` for DEVICE_INFO, which is
        checked against the scene (`adopt_device_info`: a mismatch raises `DeviceError`)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._send(MessageType.ENABLE)
            self.command([self.limits.t_min] * 3)
            time.sleep(0.01)
            if self.read() is not None:
                self._status.link_ok = True
                break
        else:
            raise DeviceError(f"{self.uri}: no answer from the device within {timeout_s:g} s")
        wait = time.monotonic() + INFO_WAIT_S
        while self.info is None and time.monotonic() < wait:
            self.command([self.limits.t_min] * 3)
            time.sleep(0.005)
            self.read()
        if self.info is not None:
            self._adopt(self.info)

    def _adopt(self, info: DeviceInfo) -> None:
        hardware, limits, adopted = adopt_device_info(
            info, self.hardware, self.limits, self.explicit, self.uri
        )
        self.adopted = adopted
        self._directions = info.directions
        if hardware is not self.hardware or limits is not self.limits:
            self.hardware, self.limits = hardware, limits
            self._metres_per_count = hardware.metres_per_count
            self.specs = tchi_specs(
                f"TCHI on {self.uri}", self.geometry, hardware, limits, self.rate_hz
            )
            if self.on_adopt is not None:
                self.on_adopt(hardware, limits)

    def describe(self) -> str:
        """One line on the device: its firmware and protocol, and what was adopted from it."""
        info = self.info
        if info is None:
            return f"{self.uri}: protocol 1.0 (no DEVICE_INFO): the scene's hardware is used"
        version = ".".join(str(v) for v in info.version)
        adopted = ", ".join(self.adopted) if self.adopted else "nothing (the scene matches)"
        return (
            f"{self.uri}: {info.firmware or 'unnamed firmware'} {version}, protocol "
            f"1.{info.minor_version}; adopted from the device: {adopted}"
        )

    def close(self) -> None:
        self.command([self.limits.t_min] * 3)
        self._send(MessageType.DISABLE)
        self.transport.close()

    def read(self) -> DeviceSample | None:
        frames = self.transport.receive()
        now = time.monotonic()  # after receiving: a frame's arrival is never before its sending
        for frame in frames:
            if frame.type not in (MessageType.SAMPLE, MessageType.DEVICE_INFO):
                continue
            try:
                sample = Sample.unpack(frame.payload) if frame.type == MessageType.SAMPLE else None
                info = (
                    DeviceInfo.unpack(frame.payload)
                    if frame.type == MessageType.DEVICE_INFO
                    else None
                )
            except FrameError:
                self.transport.stats.corrupt += 1
                continue
            if not self.tracker.accept(frame.seq):  # the device numbers all its frames
                continue
            if info is not None:
                if self.info is not None and info != self.info:
                    self._adopt(info)
                self.info = info
                continue
            assert sample is not None
            arrival_us = int(now * 1e6)
            offset = arrival_us - frame.timestamp_us
            if self._offset_us is None or offset < self._offset_us:
                self._offset_us = offset
            if offset - self._offset_us > LATE_AFTER_US:
                self.transport.stats.late += 1
            c, h, step, d = (
                sample.counts,
                self.hardware.home_lengths_m,
                self._metres_per_count,
                self._directions,
            )
            self._latest = DeviceSample(
                t=now,
                seq=frame.seq,
                counts=sample.counts,
                lengths=(
                    h[0] + d[0] * c[0] * step,
                    h[1] + d[1] * c[1] * step,
                    h[2] + d[2] * c[2] * step,
                ),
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
        """Start a new session: the device clears its faults (after a watchdog trip), restarts
        its sequence window and accepts commands again."""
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
        data = encode(type_, self.seq, _now_us(), payload)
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
            lo, hi = _f32(self.limits.t_min), _f32(self.limits.t_max)  # compared as sent
            clamped = [min(max(_f32(v), lo), hi) for v in values]
            self.saturated = any(c != _f32(v) for c, v in zip(clamped, values, strict=True))
            self.physics.set_tensions(clamped)
            self.last_command = now
        # HEARTBEAT keeps a link alive; it does not feed the watchdog

    def tick(self, dt: float) -> None:
        now = time.monotonic()
        for frame in self.transport.receive():
            self._handle(frame, now)
        if self.enabled and now - self.last_command > self.watchdog_s:
            self.enabled, self.saturated = False, False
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
        data = self._send(MessageType.SAMPLE, sample.pack())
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
