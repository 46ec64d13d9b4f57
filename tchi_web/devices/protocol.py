"""Wire protocol v1 between tchi-web (the host) and TCHI firmware (the device).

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
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import asdict, dataclass, field
from enum import IntEnum, IntFlag

from tchi_web.core.errors import ParameterError, TchiError

__all__ = [
    "HEADER",
    "MAGIC",
    "VERSION",
    "Command",
    "CommandMode",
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
]

MAGIC = b"TC"
VERSION = 1
HEADER = struct.Struct("<2sBBIQH")  # magic, version, type, seq, timestamp_us, payload length
CRC = struct.Struct("<I")
MAX_PAYLOAD = 256


class MessageType(IntEnum):
    """Message types of protocol v1."""

    SAMPLE = 1  # device -> host: encoder counts, applied tensions, status, faults
    COMMAND = 2  # host -> device: three tensions (N) or currents (A)
    ENABLE = 3  # host -> device: clear faults, accept commands
    DISABLE = 4  # host -> device: all cables to t_min, ignore commands
    HEARTBEAT = 5  # both ways: keeps the link alive when nothing else is sent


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


_SAMPLE = struct.Struct("<3i3fIHH")  # counts, applied tensions N, command age µs, status, faults
_COMMAND = struct.Struct("<B3f")  # mode, three values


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
        return _SAMPLE.pack(
            *self.counts,
            *self.applied,
            min(self.command_age_us, 2**32 - 1),
            int(self.status),
            int(self.faults),
        )

    @classmethod
    def unpack(cls, payload: bytes) -> Sample:
        if len(payload) != _SAMPLE.size:
            raise FrameError(f"sample payload has {len(payload)} bytes, not {_SAMPLE.size}")
        c1, c2, c3, t1, t2, t3, age, status, faults = _SAMPLE.unpack(payload)
        return cls((c1, c2, c3), (t1, t2, t3), age, Status(status), Fault(faults))


@dataclass(frozen=True, slots=True)
class Command:
    """Host -> device: three cable tensions (N) or motor currents (A)."""

    values: tuple[float, float, float]
    mode: CommandMode = CommandMode.TENSION

    def pack(self) -> bytes:
        return _COMMAND.pack(int(self.mode), *self.values)

    @classmethod
    def unpack(cls, payload: bytes) -> Command:
        if len(payload) != _COMMAND.size:
            raise FrameError(f"command payload has {len(payload)} bytes, not {_COMMAND.size}")
        mode, a, b, c = _COMMAND.unpack(payload)
        if mode not in (0, 1):
            raise FrameError(f"unknown command mode {mode}")
        return cls((a, b, c), CommandMode(mode))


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
    lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    late: int = 0
    corrupt: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class SequenceTracker:
    """Classifies incoming sequence numbers; only newer frames are accepted.

    A gap counts the skipped numbers as lost; one of them arriving afterwards is reordered
    (late) and no longer lost; a number seen before is a duplicate. The last 256 numbers are
    remembered.
    """

    stats: LinkStats = field(default_factory=LinkStats)
    last: int | None = None
    _seen: set[int] = field(default_factory=set)
    _missing: set[int] = field(default_factory=set)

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
            gap = min(delta - 1, 256)
            s.lost += delta - 1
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
