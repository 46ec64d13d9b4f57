"""Crash-safe recording of every servo tick, reading it back, CSV export, and replay.

A recording (``.tchi``) is a header (magic ``TCHIREC1``, a length-prefixed JSON description of
the columns and the names behind the small integer codes) followed by fixed-size little-endian
binary rows, one per tick. Rows are buffered and handed to the kernel with ``os.write`` at least
every 50 ms, so a process killed with SIGKILL loses at most the last 50 ms; a reader ignores a
trailing partial row.
"""

from __future__ import annotations

import csv
import json
import os
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tchi_web.core import Geometry, HardwareSpec, TensionLimits, inverse_kinematics
from tchi_web.devices.device import DeviceSample, DeviceStatus, HapticDevice, tchi_specs
from tchi_web.devices.protocol import Fault, Status
from tchi_web.haptics.trajectory import SIMULATE_COLUMNS

__all__ = ["COLUMNS", "Recorder", "Recording", "ReplayDevice", "read_recording"]

MAGIC = b"TCHIREC1"
COLUMNS = (
    "t",
    "x",
    "y",
    "z",
    "L1",
    "L2",
    "L3",
    "proxy_x",
    "proxy_y",
    "proxy_z",
    "fd_x",
    "fd_y",
    "fd_z",
    "fr_x",
    "fr_y",
    "fr_z",
    "t1",
    "t2",
    "t3",
    "depth",
    "feasible",
    "in_contact",
    "mode",
    "layer",
    "object",
    "faults",
    "seq",
)
"""t (s since the start), fingertip (m), cable lengths (m), proxy (m), desired and rendered force
(N), tensions (N), depth (m), flags, codes of mode / layer / object, device faults, sequence."""
ROW = struct.Struct("<20d5BHI")
LAYERS = ("", "skin", "tissue", "bone", "surface")
MODES = ("force", "position", "combined")
CSV_COLUMNS = (*SIMULATE_COLUMNS, "L1", "L2", "L3", "mode", "faults", "t_ms")
"""The CSV export: the columns of ``tchi-web simulate``, then lengths, mode, faults and time in
ms (the paper's Figure 7 axis)."""


class Recorder:
    """Appends tick rows to ``path``; flushed to the kernel every ``flush_s`` seconds."""

    def __init__(
        self,
        path: str | Path,
        *,
        objects: Sequence[str],
        meta: dict | None = None,
        flush_s: float = 0.05,
    ):
        self.path = Path(path)
        self.objects = ("", *objects)
        header = {
            "columns": COLUMNS,
            "objects": self.objects,
            "layers": LAYERS,
            "modes": MODES,
            "row_bytes": ROW.size,
            **(meta or {}),
        }
        blob = json.dumps(header).encode()
        self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.write(self.fd, MAGIC + struct.pack("<I", len(blob)) + blob)
        self.buffer = bytearray()
        self.flush_s = flush_s
        self.last_flush = time.monotonic()
        self.rows = 0

    def append(
        self,
        t: float,
        position,
        lengths,
        proxy,
        desired,
        rendered,
        tensions,
        depth: float,
        feasible: bool,
        in_contact: bool,
        mode: int,
        layer: str,
        obj: str,
        faults: int,
        seq: int,
    ) -> None:
        self.buffer += ROW.pack(
            t,
            *position,
            *lengths,
            *proxy,
            *desired,
            *rendered,
            *tensions,
            depth,
            feasible,
            in_contact,
            mode,
            LAYERS.index(layer),
            self.objects.index(obj),
            faults & 0xFFFF,
            seq & 0xFFFFFFFF,
        )
        self.rows += 1
        now = time.monotonic()
        if now - self.last_flush >= self.flush_s:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        if self.buffer:
            os.write(self.fd, self.buffer)
            self.buffer.clear()
        self.last_flush = now if now is not None else time.monotonic()

    def close(self) -> None:
        self.flush()
        os.close(self.fd)


@dataclass
class Recording:
    """A recording read back: ``data`` maps each of `COLUMNS` to a (N,) array."""

    meta: dict
    data: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.data["t"])

    def to_csv(self, path: str | Path) -> None:
        """Export with `CSV_COLUMNS` (names for object, layer and mode)."""
        objects, layers, modes = self.meta["objects"], self.meta["layers"], self.meta["modes"]
        d = self.data
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(CSV_COLUMNS)
            for i in range(len(self)):
                row = []
                for c in CSV_COLUMNS:
                    if c == "object":
                        row.append(objects[int(d["object"][i])])
                    elif c == "layer":
                        row.append(layers[int(d["layer"][i])])
                    elif c == "mode":
                        row.append(modes[int(d["mode"][i])])
                    elif c == "t_ms":
                        row.append(round(1e3 * float(d["t"][i]), 3))
                    elif c in ("feasible", "in_contact", "faults"):
                        row.append(int(d[c][i]))
                    else:
                        row.append(float(d[c][i]))
                w.writerow(row)


def read_recording(path: str | Path) -> Recording:
    """Read a recording, including one cut short by a crash (a partial last row is dropped)."""
    raw = Path(path).read_bytes()
    if raw[:8] != MAGIC or len(raw) < 12:
        raise ValueError(f"{path}: not a tchi-web recording")
    (size,) = struct.unpack_from("<I", raw, 8)
    meta = json.loads(raw[12 : 12 + size])
    body = raw[12 + size :]
    n = len(body) // ROW.size
    dtype = np.dtype(
        [(c, "<f8") for c in COLUMNS[:20]]
        + [(c, "u1") for c in COLUMNS[20:25]]
        + [("faults", "<u2"), ("seq", "<u4")]
    )
    rows = np.frombuffer(body[: n * ROW.size], dtype=dtype)
    return Recording(meta, {c: rows[c].copy() for c in COLUMNS})


class ReplayDevice(HapticDevice):
    """Plays a recording's fingertip motion back in real time; commands are only noted."""

    def __init__(
        self,
        path: str | Path,
        geometry: Geometry,
        hardware: HardwareSpec,
        limits: TensionLimits,
        rate_hz: float = 1000.0,
    ):
        self.recording = read_recording(path)
        if len(self.recording) == 0:
            raise ValueError(f"{path}: the recording has no rows")
        self.geometry, self.hardware = geometry, hardware
        self.specs = tchi_specs(f"replay of {path}", geometry, hardware, limits, rate_hz)
        d = self.recording.data
        self.times = d["t"] - d["t"][0]
        self.points = np.column_stack([d["x"], d["y"], d["z"]])
        self.elapsed = 0.0
        self._status = DeviceStatus()
        self._seq = 0
        self.applied = (limits.t_min,) * 3

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    def open(self) -> None:
        self.elapsed = 0.0

    def close(self) -> None:
        pass

    def advance(self, dt: float) -> None:
        self.elapsed += dt

    def read(self) -> DeviceSample:
        p = [float(np.interp(self.elapsed, self.times, self.points[:, k])) for k in range(3)]
        lengths = inverse_kinematics(self.geometry, p)
        self._seq += 1
        return DeviceSample(
            t=time.monotonic(),
            seq=self._seq,
            counts=tuple(self.hardware.counts_from_lengths(lengths).tolist()),
            lengths=tuple(lengths.tolist()),
            applied=self.applied,
            status=Status.ENABLED,
            faults=Fault.NONE,
        )

    def command(self, tensions: Sequence[float]) -> None:
        self.applied = tuple(float(t) for t in tensions)

    @property
    def status(self) -> DeviceStatus:
        return self._status
