"""The live driver: the host side of protocol v1.1 over any transport (UDP, a serial line).

`LinkDevice` talks to firmware: it enables the device, checks the hardware record the device
answers with (DEVICE_INFO) against the scene and adopts what the scene leaves open, reads the
newest SAMPLE each servo tick (counting lost, late, duplicated, reordered and corrupt frames),
sends a COMMAND every tick, and reports the link lost when no valid sample has come for
``lost_after_s`` (40 ms; the servo loop already commands t_min after 3 ms without a fresh
sample). `enable` starts a new session after a fault (the servo loop's recovery).

The transports are in `tchi_web.devices.transports`, the emulator (the device side) in
`tchi_web.devices.emulator`; ``docs/protocol.md`` is the contract both sides follow.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from tchi_web.core import Geometry, HardwareSpec, ParameterError, TensionLimits, VecLike
from tchi_web.devices._servo import Link
from tchi_web.devices.device import (
    DeviceSample,
    DeviceStatus,
    HapticDevice,
    capped_limits,
    tchi_specs,
)
from tchi_web.devices.protocol import (
    DEVICE_INFO_DIRECTIONS_AT,
    DEVICE_INFO_PAYLOAD,
    MAX_GAP,
    Command,
    DeviceInfo,
    Fault,
    FrameError,
    MessageType,
    Sample,
    SequenceTracker,
    Status,
    encode,
    f32,
    now_us,
)
from tchi_web.devices.transports import UdpTransport
from tchi_web.devices.uri import DeviceError, Transport

__all__ = ["LOST_AFTER_S", "LinkDevice", "adopt_device_info", "device_accepts"]

LOST_AFTER_S = 0.040
"""No valid sample for this long (s) is a lost link (the loop commands t_min after 3 ms)."""
LATE_AFTER_US = 5000
"""A sample arriving this much later (µs) than the fastest one's clock offset counts as late."""


INFO_WAIT_S = 0.1
"""After the first sample, the host waits this long (s) for DEVICE_INFO; none is a v1.0 device."""


def _show(value: object) -> str:
    if isinstance(value, tuple):
        return "(" + ", ".join(_show(v) for v in value) + ")"
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def _close(a: float, b: float) -> bool:
    """Equal but for float32 rounding (a device reports its record in float32)."""
    return abs(a - b) <= 1e-6 * max(abs(a), abs(b), 1e-3)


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

    def refuse(field: str, device: object, scene: object) -> DeviceError:
        return DeviceError(
            f"{uri}: the device's {field} is {_show(device)}, the scene's is {_show(scene)}: fix "
            f"the scene's [{field.split('.')[0]}] or the device"
        )

    hardware, adopted = _adopt_hardware(info, hardware, explicit, refuse, uri)
    t_min, t_max = limits.t_min, limits.t_max
    if "limits.t_max" not in explicit and t_max > hardware.t_max:  # the device's motors' cap
        t_max = hardware.t_max
        adopted.append("t_max")
    if f32(t_min) < f32(info.t_min):
        if "limits.t_min" in explicit:
            raise refuse("limits.t_min (the device clamps below it)", info.t_min, t_min)
        t_min = info.t_min
        adopted.append("t_min")
    if f32(t_max) > f32(info.t_max):
        if "limits.t_max" in explicit:
            raise refuse("limits.t_max (the device clamps above it)", info.t_max, t_max)
        t_max = info.t_max
        if "t_max" not in adopted:
            adopted.append("t_max")
    if (t_min, t_max) == (limits.t_min, limits.t_max):
        return hardware, limits, adopted
    try:
        return hardware, TensionLimits(t_min=t_min, t_max=t_max), adopted
    except ParameterError as exc:
        raise DeviceError(f"{uri}: the device's tension limits are not usable ({exc})") from None


def _adopt_hardware(
    info: DeviceInfo,
    hardware: HardwareSpec,
    explicit: frozenset[str],
    refuse: Callable[[str, object, object], DeviceError],
    uri: str,
) -> tuple[HardwareSpec, list[str]]:
    """The hardware of `adopt_device_info`: the device's record where the scene is silent
    (home lengths, encoder counts, gear, pulley), a refusal where the scene disagrees."""
    fields: dict[str, object] = {}
    adopted: list[str] = []
    home = tuple(float(v) for v in info.home_lengths_m)
    if not all(_close(a, b) for a, b in zip(home, hardware.home_lengths_m, strict=True)):
        if "hardware.home_lengths_m" in explicit:
            raise refuse("hardware.home_lengths_m", home, hardware.home_lengths_m)
        fields["home_lengths_m"] = home
        adopted.append("home_lengths_m")
    if info.counts_per_turn != hardware.counts_per_turn:
        if explicit & {"hardware.encoder_lines", "hardware.quadrature"}:
            raise refuse("hardware counts per turn", info.counts_per_turn, hardware.counts_per_turn)
        fields.update(encoder_lines=int(info.counts_per_turn), quadrature=1)
        adopted.append("counts_per_turn")
    for name, value in (("gear_ratio", info.gear_ratio), ("pulley_radius_m", info.pulley_radius_m)):
        ours = getattr(hardware, name)
        if not _close(value, ours):
            if f"hardware.{name}" in explicit:
                raise refuse(f"hardware.{name}", value, ours)
            fields[name] = float(value)
            adopted.append(name)
    try:
        return (replace(hardware, **fields) if fields else hardware), adopted
    except ParameterError as exc:
        raise DeviceError(f"{uri}: the device's hardware record is not usable ({exc})") from None


def device_accepts(
    info: DeviceInfo, hardware: HardwareSpec, limits: TensionLimits, current: TensionLimits
) -> tuple[HardwareSpec, TensionLimits, str]:
    """What an edit of the hardware and limits (N) becomes on a device that reported
    ``info``: the hardware the device reports (home lengths, encoder counts, gear ratio, pulley
    radius) is what it is and stays; the limits are kept inside the device's own clamp and what
    its motors pull (`capped_limits`; an edit with nothing left between them keeps
    ``current``). Returns the hardware and limits to drive it with, and why they differ from
    the edit ("" when the edit is taken as it is)."""
    wanted = hardware
    hardware, _ = _adopt_hardware(info, hardware, frozenset(), lambda *a: DeviceError(""), "")
    kept = [
        f"its {label} of {show(getattr(hardware, name))}"
        for name, label, show in (
            ("pulley_radius_m", "pulley", lambda r: f"{1e3 * r:.4g} mm"),
            ("gear_ratio", "gear", lambda g: f"{g:g}:1"),
            ("home_lengths_m", "home lengths", lambda h: f"{_show(h)} m"),
            ("counts_per_turn", "encoder", lambda c: f"{c} counts per turn"),
        )
        if getattr(hardware, name) != getattr(wanted, name)
    ]
    limits, capped = capped_limits(hardware, limits, current, (info.t_min, info.t_max))
    why = [f"the device keeps {', '.join(kept)} (its DEVICE_INFO)"] if kept else []
    return hardware, limits, "; ".join([*why, *([capped] if capped else [])])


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
        compiled: on UDP, read and send through the compiled `Link` (``wire``), which
            the compiled servo tick (`tchi_web.devices.compiled`) reads in its one call; False
            keeps the Python decoder and `SequenceTracker` (the reference it is tested
            against). Either way the frames, the counts and the samples are the same.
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
        compiled: bool = True,
    ):
        self.transport, self.uri = transport, uri
        self.geometry, self.hardware, self.limits = geometry, hardware, limits
        self.rate_hz = rate_hz
        self.specs = tchi_specs(f"TCHI on {uri}", geometry, hardware, limits, rate_hz)
        self.lost_after_s = lost_after_s
        self.explicit = explicit
        self.on_adopt = on_adopt
        self.info: DeviceInfo | None = None
        self.adopted: tuple[str, ...] = ()
        self._directions = (1, 1, 1)
        self._metres_per_count = hardware.metres_per_count
        self.tracker = SequenceTracker(stats=transport.stats)
        self._status = DeviceStatus(stats=transport.stats)
        self._latest: DeviceSample | None = None
        self._last_arrival = 0.0
        self._offset_us: int | None = None
        self._seq = 0
        self._opened = False
        self.wire: Link | None = None
        if compiled and isinstance(transport, UdpTransport):
            host, port = transport.peer or ("", 0)
            self.wire = Link(
                transport.sock.fileno(),
                host,
                port,
                MAX_GAP,
                LATE_AFTER_US,
                DEVICE_INFO_PAYLOAD.size,
                DEVICE_INFO_DIRECTIONS_AT,
            )

    def _send(self, type_: MessageType, payload: bytes = b"") -> None:
        if self.wire is not None:
            self.wire.send(int(type_), payload)
            return
        self._seq += 1
        self.transport.send(encode(type_, self._seq, now_us(), payload))

    def open(self, timeout_s: float = 2.0) -> None:
        """ENABLE until the first sample; then up to `INFO_WAIT_S` for DEVICE_INFO, which is
        checked against the scene (`adopt_device_info`: a mismatch raises `DeviceError`).
        Opening an open link does nothing: a second ENABLE, and the wait for its answer, would
        leave the other devices of a group without commands for that long (their watchdogs
        trip at 20 ms)."""
        if self._opened:
            return
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._send(MessageType.ENABLE)
            self.command([self.limits.t_min] * 3)
            time.sleep(0.005)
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
        self._opened = True

    def _adopt(self, info: DeviceInfo) -> None:
        hardware, limits, adopted = adopt_device_info(
            info, self.hardware, self.limits, self.explicit, self.uri
        )
        self.adopted += tuple(a for a in adopted if a not in self.adopted)  # opened again: kept
        self._directions = info.directions
        if hardware is not self.hardware or limits is not self.limits:
            self.hardware, self.limits = hardware, limits
            self._metres_per_count = hardware.metres_per_count
            self.specs = tchi_specs(
                f"TCHI on {self.uri}", self.geometry, hardware, limits, self.rate_hz
            )
            if self.on_adopt is not None:
                self.on_adopt(hardware, limits)

    def configure(
        self, hardware: HardwareSpec, limits: TensionLimits
    ) -> tuple[HardwareSpec, TensionLimits, str]:
        """An edit (see `HapticDevice.configure`): a v1.1 device keeps the hardware it
        reported and its clamp (`device_accepts`); a v1.0 device takes it."""
        if self.info is None:
            hardware, limits, why = super().configure(hardware, limits)
        else:
            hardware, limits, why = device_accepts(self.info, hardware, limits, self.limits)
            self.hardware, self.limits = hardware, limits
        self._metres_per_count = hardware.metres_per_count  # the counts read with it from now
        return hardware, limits, why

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
        self._opened = False
        self.command([self.limits.t_min] * 3)
        self._send(MessageType.DISABLE)
        self.transport.close()

    def read(self) -> DeviceSample | None:
        if self.wire is not None:
            return self._read_wire(self.wire)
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
        self._check_link(now, self.transport.error)
        return self._latest

    def _check_link(self, now: float, error: str) -> None:
        if error:
            self._status.link_ok = False
            self._status.message = f"{self.uri}: {error}"
        elif self._latest is not None and now - self._last_arrival > self.lost_after_s:
            self._status.link_ok = False
            self._status.message = (
                f"{self.uri}: no valid sample for {1e3 * (now - self._last_arrival):.0f} ms"
            )

    def _read_wire(self, wire: Link) -> DeviceSample | None:
        """`read` through the compiled link: it drained the socket, checked the frames and
        their sequence numbers; what is left is DEVICE_INFO and the newest sample's units."""
        now, infos = wire.receive()
        for payload in infos:
            info = DeviceInfo.unpack(payload)  # the link checked what unpack checks
            if self.info is not None and info != self.info:
                self._adopt(info)
            self.info = info
        fields = wire.sample()
        if fields is not None and (self._latest is None or self._latest.seq != fields[1]):
            t, seq, c, applied, age_us, status, faults = fields
            h, step, d = self.hardware.home_lengths_m, self._metres_per_count, self._directions
            self._latest = DeviceSample(
                t=t,
                seq=seq,
                counts=c,
                lengths=(
                    h[0] + d[0] * c[0] * step,
                    h[1] + d[1] * c[1] * step,
                    h[2] + d[2] * c[2] * step,
                ),
                applied=applied,
                status=Status(status),
                faults=Fault(faults),
                command_age_s=age_us / 1e6,
            )
            self._status.faults = self._latest.faults
        self._last_arrival = wire.last_arrival
        self._sync_stats(wire)
        self._check_link(now, wire.error)
        return self._latest

    def _sync_stats(self, wire: Link) -> None:
        s = self._status.stats
        s.received, s.lost, s.duplicated = wire.received, wire.lost, wire.duplicated
        s.reordered, s.late, s.corrupt, s.jumped = (
            wire.reordered,
            wire.late,
            wire.corrupt,
            wire.jumped,
        )

    def command(self, tensions: VecLike) -> None:
        values = (float(tensions[0]), float(tensions[1]), float(tensions[2]))
        if self.wire is not None:
            self.wire.command(*values)
            return
        self._send(MessageType.COMMAND, Command(values).pack())

    def enable(self) -> None:
        """Start a new session: the device clears its faults (after a watchdog trip), restarts
        its sequence window and accepts commands again."""
        self._send(MessageType.ENABLE)

    @property
    def status(self) -> DeviceStatus:
        if self.wire is not None:
            self._sync_stats(self.wire)
        return self._status
