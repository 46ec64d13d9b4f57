"""Wire protocol v1.1 between tchi-web (the host) and TCHI firmware (the device).

Every frame, little-endian (see ``docs/protocol.md`` for the firmware author's description)::

    offset size  field
    0      2     magic 0x54 0x43 ("TC")
    2      1     protocol version (1)
    3      1     message type
    4      4     sequence number (u32, per sender, +1 per frame)
    8      8     sender timestamp, µs (u64)
    16     2     payload length (u16)
    18     n     payload
    18+n   4     CRC-32 (zlib/IEEE 802.3) of bytes 0 .. 18+n-1

On UDP a datagram carries one frame; on a serial line frames follow each other and a receiver
resynchronises on the magic after a bad frame. Receivers count lost, duplicated, reordered,
late and corrupt frames (`LinkStats`) and drop all but in-order, intact ones.

v1.1 keeps v1's frames (the header's version byte is the major version, 1) and adds DEVICE_INFO:
a v1.1 device answers every ENABLE with its hardware record and protocol minor version; a host
that gets none talks to a v1.0 device. ENABLE starts a session (``docs/protocol.md``).
"""

from __future__ import annotations

import dataclasses
import struct
import time
import zlib
from dataclasses import asdict, dataclass, field
from enum import IntEnum, IntFlag

from tchi_web.core.errors import ParameterError, TchiError

__all__ = [
    "COMMAND_PAYLOAD",
    "DEVICE_INFO_DIRECTIONS_AT",
    "DEVICE_INFO_PAYLOAD",
    "HEADER",
    "MAGIC",
    "MAX_GAP",
    "MINOR_VERSION",
    "SAMPLE_PAYLOAD",
    "VERSION",
    "Command",
    "CommandMode",
    "DeviceInfo",
    "Fault",
    "Frame",
    "FrameError",
    "LinkStats",
    "MessageType",
    "Sample",
    "SequenceTracker",
    "Status",
    "StreamDecoder",
    "decode",
    "encode",
    "f32",
    "now_us",
]

MAGIC = b"TC"
VERSION = 1
"""The header's version byte: the protocol's major version."""
MINOR_VERSION = 1
"""The minor version this side speaks (v1.1), carried in DEVICE_INFO."""
MAX_GAP = 1024
"""A sequence jump further ahead than this is a restart or a stray frame, not that many lost
frames: it is counted once in ``jumped`` (so a flood of garbage cannot make ``lost`` absurd)."""
HEADER = struct.Struct("<2sBBIQH")  # magic, version, type, seq, timestamp_us, payload length
CRC = struct.Struct("<I")
MAX_PAYLOAD = 256


class MessageType(IntEnum):
    """Message types of protocol v1.1 (DEVICE_INFO is new in 1.1)."""

    SAMPLE = 1  # device -> host: encoder counts, applied tensions, status, faults
    COMMAND = 2  # host -> device: three tensions (N) or currents (A)
    ENABLE = 3  # host -> device: clear faults, accept commands
    DISABLE = 4  # host -> device: all cables to t_min, ignore commands
    HEARTBEAT = 5  # both ways: keeps the link alive when nothing else is sent
    DEVICE_INFO = 6  # device -> host (v1.1): the hardware record, in answer to every ENABLE


class CommandMode(IntEnum):
    TENSION = 0  # values in N
    CURRENT = 1  # values in A


class Status(IntFlag):
    ENABLED = 1
    CALIBRATED = 2
    SATURATED = 4  # a command was clamped to the device's own limits


class Fault(IntFlag):
    NONE = 0
    WATCHDOG = 1  # no valid command for the watchdog period: cables at t_min until ENABLE
    ENCODER = 2
    OVERCURRENT = 4
    BAD_COMMAND = 8  # non-finite or malformed command (ignored)


SAMPLE_PAYLOAD = struct.Struct(
    "<3i3fIHH"
)  # counts, applied tensions N, command age µs, status, faults
COMMAND_PAYLOAD = struct.Struct("<B3f")
"""COMMAND: mode, three values (N or A)."""


DEVICE_INFO_PAYLOAD = struct.Struct("<BBHHH3fIf3bBfffII20s")
DEVICE_INFO_DIRECTIONS_AT = struct.calcsize("<BBHHH3fIf")
"""Where DEVICE_INFO's three cable directions (int8, +1 or -1) start in its payload, bytes."""


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """Device -> host (v1.1): what the firmware is and the hardware it drives (SI units).

    Attributes:
        minor_version: the protocol minor version the device speaks (1).
        firmware: its name (ASCII, at most 20 bytes) and ``version`` (major, minor, patch).
        home_lengths_m: cable lengths where the encoders read zero, m.
        counts_per_turn: encoder counts per motor turn (lines x quadrature).
        gear_ratio: motor turns per pulley turn.
        directions: per cable +1 when counts grow as the cable pays out, -1 when they fall.
        pulley_radius_m: m.
        t_min, t_max: the device's own clamp, N (it compares in float32).
        watchdog_us: its watchdog period, µs. sample_period_us: its SAMPLE period, µs.
    """

    home_lengths_m: tuple[float, float, float]
    counts_per_turn: int
    gear_ratio: float
    pulley_radius_m: float
    t_min: float
    t_max: float
    directions: tuple[int, int, int] = (1, 1, 1)
    watchdog_us: int = 20000
    sample_period_us: int = 1000
    firmware: str = ""
    version: tuple[int, int, int] = (0, 0, 0)
    minor_version: int = MINOR_VERSION

    def as_dict(self) -> dict:
        """The record as a dict of plain values (a recording's header, a command's JSON)."""
        return dataclasses.asdict(self)

    def pack(self) -> bytes:
        return DEVICE_INFO_PAYLOAD.pack(
            self.minor_version,
            0,
            *self.version,
            *self.home_lengths_m,
            self.counts_per_turn,
            self.gear_ratio,
            *self.directions,
            0,
            self.pulley_radius_m,
            self.t_min,
            self.t_max,
            self.watchdog_us,
            self.sample_period_us,
            self.firmware.encode("ascii", "replace")[:20],
        )

    @classmethod
    def unpack(cls, payload: bytes) -> DeviceInfo:
        if len(payload) != DEVICE_INFO_PAYLOAD.size:
            raise FrameError(
                f"device info payload has {len(payload)} bytes, not {DEVICE_INFO_PAYLOAD.size}"
            )
        minor, _, v1, v2, v3, h1, h2, h3, cpt, gear, d1, d2, d3, _, radius, t_min, t_max = (
            DEVICE_INFO_PAYLOAD.unpack(payload)[:17]
        )
        watchdog, period, name = DEVICE_INFO_PAYLOAD.unpack(payload)[17:]
        if any(d not in (-1, 1) for d in (d1, d2, d3)):
            raise FrameError(f"device info directions must be +1 or -1, got {(d1, d2, d3)}")
        return cls(
            home_lengths_m=(h1, h2, h3),
            counts_per_turn=cpt,
            gear_ratio=gear,
            pulley_radius_m=radius,
            t_min=t_min,
            t_max=t_max,
            directions=(d1, d2, d3),
            watchdog_us=watchdog,
            sample_period_us=period,
            firmware=name.rstrip(b"\0").decode("ascii", "replace"),
            version=(v1, v2, v3),
            minor_version=minor,
        )


class FrameError(TchiError):
    """A frame that is truncated, has a bad magic, version, length or CRC."""


@dataclass(frozen=True, slots=True)
class Frame:
    type: int
    seq: int
    timestamp_us: int
    payload: bytes


@dataclass(frozen=True, slots=True)
class Sample:
    """Device -> host: encoder counts, the tensions the device applies (N), its status.

    ``command_age_us`` is how long ago the device received its last valid command.
    """

    counts: tuple[int, int, int]
    applied: tuple[float, float, float]
    command_age_us: int
    status: Status
    faults: Fault

    def pack(self) -> bytes:
        return SAMPLE_PAYLOAD.pack(
            *self.counts,
            *self.applied,
            min(self.command_age_us, 2**32 - 1),
            int(self.status),
            int(self.faults),
        )

    @classmethod
    def unpack(cls, payload: bytes) -> Sample:
        if len(payload) != SAMPLE_PAYLOAD.size:
            raise FrameError(f"sample payload has {len(payload)} bytes, not {SAMPLE_PAYLOAD.size}")
        c1, c2, c3, t1, t2, t3, age, status, faults = SAMPLE_PAYLOAD.unpack(payload)
        return cls((c1, c2, c3), (t1, t2, t3), age, Status(status), Fault(faults))


@dataclass(frozen=True, slots=True)
class Command:
    """Host -> device: three cable tensions (N) or motor currents (A)."""

    values: tuple[float, float, float]
    mode: CommandMode = CommandMode.TENSION

    def pack(self) -> bytes:
        return COMMAND_PAYLOAD.pack(int(self.mode), *self.values)

    @classmethod
    def unpack(cls, payload: bytes) -> Command:
        if len(payload) != COMMAND_PAYLOAD.size:
            raise FrameError(
                f"command payload has {len(payload)} bytes, not {COMMAND_PAYLOAD.size}"
            )
        mode, a, b, c = COMMAND_PAYLOAD.unpack(payload)
        if mode not in (0, 1):
            raise FrameError(f"unknown command mode {mode}")
        return cls((a, b, c), CommandMode(mode))


def now_us() -> int:
    """The host's monotonic clock, µs: the sender timestamp of every frame."""
    return time.monotonic_ns() // 1000


def f32(value: float) -> float:
    """``value`` rounded to float32, as it travels on the wire."""
    return struct.unpack("<f", struct.pack("<f", value))[0]


def encode(type_: int, seq: int, timestamp_us: int, payload: bytes = b"") -> bytes:
    """One frame's bytes."""
    if len(payload) > MAX_PAYLOAD:
        raise ParameterError(f"payload of {len(payload)} bytes is over {MAX_PAYLOAD}")
    head = HEADER.pack(
        MAGIC,
        VERSION,
        int(type_),
        seq & 0xFFFFFFFF,
        timestamp_us & 0xFFFFFFFFFFFFFFFF,
        len(payload),
    )
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))


def decode(data: bytes) -> Frame:
    """Parse exactly one frame; raises `FrameError` on any defect."""
    if len(data) < HEADER.size + CRC.size:
        raise FrameError(f"frame of {len(data)} bytes is too short")
    magic, version, type_, seq, ts, length = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameError(f"bad magic {magic!r}")
    if version != VERSION:
        raise FrameError(f"protocol version {version}, expected {VERSION}")
    end = HEADER.size + length
    if len(data) != end + CRC.size:
        raise FrameError(f"frame length {len(data)} does not match payload length {length}")
    (crc,) = CRC.unpack_from(data, end)
    if crc != zlib.crc32(data[:end]):
        raise FrameError("CRC mismatch")
    return Frame(type_, seq, ts, bytes(data[HEADER.size : end]))


class StreamDecoder:
    """Frames from a byte stream (a serial line): resynchronises on the magic after garbage."""

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.corrupt = 0

    def feed(self, data: bytes) -> list[Frame]:
        buf = self._buffer
        buf.extend(data)
        frames = []
        while True:
            start = buf.find(MAGIC)
            if start < 0:
                if len(buf) > 1:
                    self.corrupt += 1 if buf[:-1].strip(b"\x00") else 0
                    del buf[:-1]  # keep a possible first magic byte
                break
            if start > 0:
                self.corrupt += 1
                del buf[:start]
            if len(buf) < HEADER.size:
                break
            length = HEADER.unpack_from(buf)[5]
            if length > MAX_PAYLOAD:
                self.corrupt += 1
                del buf[:1]
                continue
            size = HEADER.size + length + CRC.size
            if len(buf) < size:
                break
            try:
                frames.append(decode(bytes(buf[:size])))
            except FrameError:
                self.corrupt += 1
                del buf[:1]
                continue
            del buf[:size]
        return frames


@dataclass
class LinkStats:
    """Counters of one receiving end."""

    received: int = 0
    """Frames accepted (in order, intact): not datagrams or bytes."""
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    late: int = 0
    corrupt: int = 0
    jumped: int = 0
    """Sequence jumps of more than `MAX_GAP` (a restarted sender, a stray frame)."""

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class SequenceTracker:
    """Classifies incoming sequence numbers; only newer frames are accepted.

    A gap counts the skipped numbers as lost (a jump past `MAX_GAP` counts once as ``jumped``
    instead); one of them arriving afterwards is reordered (late) and no longer lost; a number
    seen before is a duplicate. The last 256 numbers are remembered.
    """

    stats: LinkStats = field(default_factory=LinkStats)
    last: int | None = None
    _seen: set[int] = field(default_factory=set)
    _missing: set[int] = field(default_factory=set)

    def restart(self, seq: int | None = None) -> None:
        """Forget the window: the next frame is accepted whatever its number (or, given
        ``seq``, any frame newer than it). A device does this on ENABLE."""
        self.last = seq
        self._seen = set() if seq is None else {seq}
        self._missing = set()

    def accept(self, seq: int) -> bool:
        s = self.stats
        if seq in self._seen:
            s.duplicated += 1
            return False
        if self.last is not None:
            delta = (seq - self.last) & 0xFFFFFFFF
            if delta > 0x7FFFFFFF:  # older than the newest accepted
                s.reordered += 1
                if seq in self._missing:
                    self._missing.discard(seq)
                    s.lost -= 1
                self._seen.add(seq)
                return False
            if delta > MAX_GAP:
                s.jumped += 1
                self._missing.clear()
            else:
                s.lost += delta - 1
                gap = min(delta - 1, 256)
                self._missing.update((self.last + k) & 0xFFFFFFFF for k in range(1, gap + 1))
        s.received += 1
        self.last = seq
        self._seen.add(seq)
        if len(self._seen) > 512:
            floor = (seq - 256) & 0xFFFFFFFF
            keep = lambda q: ((q - floor) & 0xFFFFFFFF) <= 256  # noqa: E731
            self._seen = {q for q in self._seen if keep(q)}
            self._missing = {q for q in self._missing if keep(q)}
        return True
