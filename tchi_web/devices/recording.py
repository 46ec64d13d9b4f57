"""The record of one servo tick, its one column schema, crash-safe recording and CSV.

`TickState` is what the loop did on one tick: the rendering `HapticStep` plus the device's side
(cable lengths, mode, ramp gain, safe state, faults, sequence). `COLUMNS` is the one list of the
columns a tick is stored as; the binary rows of a recording (`ROW_DTYPE`), the servo process's
shared memory and the CSV export (`CSV_COLUMNS`) all derive from it.

A recording (``.tchi``, documented for other readers in ``docs/recording.md``) is a header
(magic ``TCHIREC1``, a length-prefixed JSON description of the columns and the names behind the
small integer codes) followed by fixed-size little-endian binary rows, one per tick. Rows are
buffered and handed to the kernel with ``os.write`` at least every 50 ms, so a process killed
with SIGKILL loses at most the last 50 ms; a reader drops a trailing partial row and says so.
`read_recording` maps the rows from the file (``numpy.memmap``): a session of any length opens
without being read into memory. Notes the app adds while recording (a training trial's start and
answer) go to a side file, ``FILE.tchi.notes``, one JSON object per line (`add_note`).

A station's folder of recordings is bounded by a `Retention` (by total size and by age; the
newest are kept, never the one being written): `prune_recordings` deletes the rest.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import errno
import json
import math
import os
import struct
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tchi_web.core import (
    STRATEGIES,
    Geometry,
    HardwareSpec,
    Placement,
    TchiError,
    TensionLimits,
    Vec3,
    inverse_kinematics,
)
from tchi_web.haptics.scene import (
    SCENES,
    DeviceSlot,
    HapticStep,
    Scene,
    SceneError,
    load_scene,
)

__all__ = [
    "COLUMNS",
    "CSV_COLUMNS",
    "DEFAULT_RETENTION",
    "LAYERS",
    "MODES",
    "ROW_DTYPE",
    "Column",
    "Mode",
    "Recorder",
    "Recording",
    "RecordingError",
    "Retention",
    "TickState",
    "add_note",
    "check_output",
    "device_labels",
    "device_paths",
    "header_devices",
    "notes_path",
    "prune_recordings",
    "read_notes",
    "read_recording",
    "recorded_scene",
    "recordings_dir",
    "scene_meta",
    "size_text",
    "tick_of",
    "tick_values",
    "ticks_to_rows",
    "write_steps",
]

VERSION = 2
MAGIC = b"TCHIREC" + str(VERSION).encode()
READS = (1, 2)
"""The versions `read_recording` opens: 1 (one device, without the ``device`` and
``clearance`` columns) and 2."""
Mode = Literal["force", "position", "combined"]
MODES: tuple[Mode, ...] = ("force", "position", "combined")
LAYERS = ("", "skin", "tissue", "bone", "surface")
FLUSH_S = 0.05
"""Rows are handed to the kernel at least this often (s): what a SIGKILL can lose."""


class RecordingError(TchiError):
    """A file that is not a readable tchi-web recording."""


@dataclass(frozen=True, slots=True, kw_only=True)
class TickState:
    """What the servo loop did on one tick (SI units).

    Attributes:
        step: the rendering: fingertip, proxy, desired and rendered force, tensions, contact.
        lengths: cable lengths the device reported, m.
        mode: the control mode.
        gain: the force ramp's gain, 0..1.
        safe: t_min was commanded because of a stale sample, a fault or the base plane.
        faults: the device's fault bits.
        seq: the device sample's sequence number (0 when there was none).
    """

    step: HapticStep
    lengths: Vec3
    mode: Mode = "force"
    gain: float = 1.0
    safe: bool = False
    faults: int = 0
    seq: int = 0


@dataclass(frozen=True, slots=True)
class Column:
    """One stored column: name, numpy type (little-endian), unit and meaning."""

    name: str
    dtype: str
    unit: str
    doc: str


def _vector(names: str, unit: str, doc: str) -> tuple[Column, ...]:
    return tuple(Column(n, "<f8", unit, doc) for n in names.split())


COLUMNS: tuple[Column, ...] = (
    Column("t", "<f8", "s", "time since the start of the run"),
    *_vector("x y z", "m", "fingertip P, frame {0}"),
    *_vector("L1 L2 L3", "m", "cable lengths"),
    *_vector("proxy_x proxy_y proxy_z", "m", "proxy of the deepest contact (P when free)"),
    *_vector("fd_x fd_y fd_z", "N", "desired force"),
    *_vector("fr_x fr_y fr_z", "N", "rendered force"),
    *_vector("t1 t2 t3", "N", "commanded cable tensions"),
    Column("depth", "<f8", "m", "deepest penetration"),
    Column("feasible", "u1", "", "1 when the desired force was renderable as it was"),
    Column("in_contact", "u1", "", "1 when an object was touched"),
    Column("mode", "u1", "", "control mode, a code into the header's modes"),
    Column("layer", "u1", "", "tissue layer touched, a code into the header's layers"),
    Column("object", "u1", "", "object touched, a code into the header's objects"),
    Column("faults", "<u2", "", "device fault bits"),
    Column("seq", "<u4", "", "device sample sequence number (0: no sample, t_min commanded)"),
    Column("device", "u1", "", "the device of the row, an index into the header's devices"),
    Column("clearance", "<f8", "m", "least distance to another device's cables (NaN: alone)"),
)
"""The one column list of a tick (see `TickState`), version 2."""
COLUMNS_V1 = COLUMNS[:-2]
"""Version 1's columns: those of one device, without ``device`` and ``clearance``."""

ROW_DTYPE = np.dtype([(c.name, c.dtype) for c in COLUMNS])
"""A binary row: the packed little-endian structured type of `COLUMNS` (180 bytes)."""
ROW_DTYPE_V1 = np.dtype([(c.name, c.dtype) for c in COLUMNS_V1])
"""A version 1 row (171 bytes)."""
_ROW = struct.Struct(
    "<" + "".join({"<f8": "d", "u1": "B", "<u2": "H", "<u4": "I"}[c.dtype] for c in COLUMNS)
)
_CODED = {"mode": "modes", "layer": "layers", "object": "objects"}
CSV_COLUMNS = tuple(c.name for c in COLUMNS)
"""The CSV export's header: `COLUMNS` by name, the coded columns (and the device) written as
their names."""


def tick_values(
    tick: TickState, objects: Sequence[str], device: int = 0, clearance_m: float = math.nan
) -> tuple:
    """A tick's values in `COLUMNS` order (codes for mode, layer and object), for device
    number ``device`` of the scene, ``clearance_m`` from the others' cables (m)."""
    s = tick.step
    return (
        s.t,
        *s.position,
        *tick.lengths,
        *s.proxy,
        *s.desired,
        *s.rendered,
        *s.tensions,
        s.depth,
        s.feasible,
        s.in_contact,
        MODES.index(tick.mode),
        LAYERS.index(s.layer),
        objects.index(s.object) if s.object in objects else 0,
        tick.faults & 0xFFFF,
        tick.seq & 0xFFFFFFFF,
        device,
        clearance_m,
    )


def ticks_to_rows(ticks: Iterable[TickState], objects: Sequence[str]) -> np.ndarray:
    """Ticks as an (N,) array of `ROW_DTYPE`; ``objects`` are the codes' names ("" first)."""
    return np.array([tick_values(t, objects) for t in ticks], dtype=ROW_DTYPE)


def _header(objects: Sequence[str], meta: dict | None) -> dict:
    return {
        "columns": [c.name for c in COLUMNS],
        "units": [c.unit for c in COLUMNS],
        "objects": list(objects),
        "layers": list(LAYERS),
        "modes": list(MODES),
        "row_bytes": ROW_DTYPE.itemsize,
        "version": VERSION,
        "started_unix_s": time.time(),
        **(meta or {}),
    }


def check_output(out: str | Path) -> None:
    """Check an output's name before anything is written: ``.tchi`` or ``.csv``, in a folder
    that exists.

    Raises:
        RecordingError: naming the value.
    """
    out = Path(out)
    if out.suffix not in (".tchi", ".csv"):
        raise RecordingError(f"{out}: the output must end in .tchi (a recording) or .csv")
    if not out.resolve().parent.is_dir():
        raise RecordingError(f"{out}: its folder {out.resolve().parent} does not exist")


class Recorder:
    """Appends ticks to ``path``; handed to the kernel every ``flush_s`` seconds.

    Args:
        path: the ``.tchi`` file (created or truncated).
        objects: the scene's object names, in order (their codes are 1, 2, ...).
        meta: more header entries (scene, device, mode, rate).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        objects: Sequence[str],
        meta: dict | None = None,
        flush_s: float = FLUSH_S,
    ):
        self.path = Path(path)
        self.objects = ("", *objects)
        blob = json.dumps(_header(self.objects, meta)).encode()
        try:
            self.fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        except OSError as exc:
            raise RecordingError(
                f"{self.path}: cannot write the recording ({exc.strerror})"
            ) from None
        os.write(self.fd, MAGIC + struct.pack("<I", len(blob)) + blob)
        self.buffer = bytearray()
        self.flush_s = flush_s
        self.last_flush = time.monotonic()
        self.rows = 0
        self.csv: Path | None = None  # written from the rows by `close` (`for_output`)

    def append(self, tick: TickState, device: int = 0, clearance_m: float = math.nan) -> None:
        """Buffer one tick (of device number ``device``, ``clearance_m`` from the others' cables,
        m); hand the buffer to the kernel when ``flush_s`` has passed. With several devices,
        each tick appends one row per device, in the header's order."""
        self.buffer += _ROW.pack(*tick_values(tick, self.objects, device, clearance_m))
        self.rows += 1
        now = time.monotonic()
        if now - self.last_flush >= self.flush_s:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        """Hand the buffered rows to the kernel.

        Raises:
            OSError: the write failed (a full disk), or the file was removed (its folder
                deleted): the rows would go nowhere.
        """
        if self.buffer:
            os.write(self.fd, self.buffer)
            self.buffer.clear()
        if os.fstat(self.fd).st_nlink == 0:
            raise OSError(errno.ENOENT, "its file was removed while recording")
        self.last_flush = now if now is not None else time.monotonic()

    def close(self) -> None:
        """Flush and close (the file descriptor is closed even when the flush raises)."""
        try:
            self.flush()
        finally:
            fd, self.fd = self.fd, -1
            os.close(fd)
        if self.csv is not None:  # the output was a CSV: write it, drop the temporary file
            read_recording(self.path).to_csv(self.csv)
            os.unlink(self.path)

    def discard(self) -> None:
        """Stop and remove what was written (a run that failed leaves no output behind)."""
        self.flush()
        os.close(self.fd)
        os.unlink(self.path)

    @classmethod
    def for_output(cls, out: str | Path, *, objects: Sequence[str], meta: dict | None) -> Recorder:
        """A recorder for a command's ``--out``: a ``.tchi`` is recorded as it is; a ``.csv`` is
        recorded to a temporary ``.tchi`` beside it, which `close` writes as CSV
        (`CSV_COLUMNS`) and removes.

        Raises:
            RecordingError: ``out`` is neither, or cannot be written.
        """
        out = Path(out)
        check_output(out)
        if out.suffix == ".tchi":
            return cls(out, objects=objects, meta=meta)
        folder = out.resolve().parent
        fd, temporary = tempfile.mkstemp(suffix=".tchi", prefix=f".{out.name}.", dir=folder)
        os.close(fd)
        recorder = cls(temporary, objects=objects, meta=meta)
        recorder.csv = out
        return recorder


@dataclass
class Recording:
    """A recording read back: ``meta`` (the header) and ``data``, an (N,) array of `ROW_DTYPE`
    (``data["t"]`` is the time column, s), mapped from the file when read from one.

    Attributes:
        path: the file (None when built in memory).
        dropped_bytes: bytes of a partial last row that was not read (a run cut short).
    """

    meta: dict
    data: np.ndarray
    path: Path | None = None
    dropped_bytes: int = 0

    def __len__(self) -> int:
        return len(self.data)

    @property
    def devices(self) -> list[dict]:
        """Each device's entry: name, placement (``origin_m``, ``yaw_deg``), geometry (m),
        limits (N) and hardware; a version 1 recording's one device is named "tchi"."""
        devices = self.meta.get("devices")
        if isinstance(devices, list) and devices:
            return devices
        return [
            {
                "name": "tchi",
                "placement": {"origin_m": [0.0, 0.0, 0.0], "yaw_deg": 0.0},
                **{k: self.meta[k] for k in ("geometry", "limits", "hardware") if k in self.meta},
            }
        ]

    def finger(self, name: str | int) -> Recording:
        """One device's rows, as a recording of its own (rows interleave one per device per
        tick: a strided view, nothing copied); its header's geometry, limits and hardware are
        that device's, and ``placement`` says where it sits.

        Raises:
            RecordingError: no device of that name (or number).
        """
        devices = self.devices
        names = [d["name"] for d in devices]
        k = name if isinstance(name, int) else names.index(name) if name in names else -1
        if not 0 <= k < len(devices):
            raise RecordingError(
                f"{self.name}: no device {name!r} in the recording (its devices: "
                f"{', '.join(names)})"
            )
        n = len(devices)
        whole = (len(self.data) // n) * n  # a crash can cut the last tick's rows short
        meta = {**self.meta, **devices[k], "finger": devices[k]["name"]}
        return Recording(meta, self.data[k:whole:n], self.path, self.dropped_bytes)

    @property
    def placement(self) -> dict:
        """Where the device of a one-device view (`finger`) sits: origin_m (m), yaw_deg."""
        return self.meta.get("placement") or {"origin_m": [0.0, 0.0, 0.0], "yaw_deg": 0.0}

    @property
    def duration_s(self) -> float:
        """Time from the first row to the last, s (0 without rows)."""
        return float(self.data["t"][-1] - self.data["t"][0]) if len(self.data) else 0.0

    @property
    def name(self) -> str:
        return self.path.name if self.path is not None else "recording"

    @property
    def warning(self) -> str:
        """One line on what was not read ("" when the file was whole)."""
        if not self.dropped_bytes:
            return ""
        return (
            f"{self.name}: the recording was cut short; its partial last row "
            f"({self.dropped_bytes} of {self.data.dtype.itemsize} bytes) was dropped"
        )

    def rows_between(self, t_from: float | None = None, t_to: float | None = None) -> slice:
        """The rows with ``t_from <= t <= t_to`` (s, the recording's own clock)."""
        t = self.data["t"]
        lo = 0 if t_from is None else int(np.searchsorted(t, t_from, side="left"))
        hi = len(t) if t_to is None else int(np.searchsorted(t, t_to, side="right"))
        return slice(lo, max(lo, hi))

    def to_csv(
        self, path: str | Path, t_from: float | None = None, t_to: float | None = None
    ) -> int:
        """Write `CSV_COLUMNS` of the rows between ``t_from`` and ``t_to`` (s), with names for
        the coded columns; returns the number of rows written."""
        names = {c: self.meta[key] for c, key in _CODED.items()}
        names["device"] = [d.get("name", "") for d in self.devices]
        rows = self.data[self.rows_between(t_from, t_to)]
        header = [c for c in CSV_COLUMNS if c in (rows.dtype.names or ())]  # version 1: no device
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            for lo in range(0, len(rows), 50_000):  # a chunk at a time: the file may be long
                chunk = rows[lo : lo + 50_000]
                columns = [chunk[c].tolist() for c in header]
                for k, c in enumerate(header):
                    if c in names:
                        known = names[c]  # a damaged row's code names nothing: "?"
                        columns[k] = [known[i] if i < len(known) else "?" for i in columns[k]]
                w.writerows(zip(*columns, strict=True))
        return len(rows)


def device_paths(names: Sequence[str]) -> list[str]:
    """Where each device of a scene lives in the app's 3D scene and an MCAP export's topics:
    ``/tchi`` when it is alone, else ``/tchi/<name>``, its spaces as underscores
    (``/tchi/left_thumb``). The one place a device's name depends on how many there are."""
    if len(names) == 1:
        return ["/tchi"]
    return ["/tchi/" + "_".join(name.split()) for name in names]


def device_labels(names: Sequence[str]) -> list[str]:
    """How the pages title each device's panels and read-outs: nothing when it is alone, else
    its name (the labels' counterpart of `device_paths`)."""
    return [""] if len(names) == 1 else list(names)


# ----------------------------------------------------------------- the header, written and read


def scene_meta(
    scene: Scene,
    *,
    devices: Sequence[DeviceSlot] | None = None,
    infos: Sequence[dict | None] = (),
    **more,
) -> dict:
    """The header entries that let a viewer draw a recording as it was run: the scene file,
    its title, and for every device (``devices``: each one's `DeviceSlot` as it was driven,
    default the scene's own; ``infos``: each one's DEVICE_INFO record as a dict, or None) its
    name, placement, geometry (m), tension limits (N), hardware (SI units) and record; the
    first device's are also the header's own ``geometry``, ``limits``, ``hardware`` and
    ``device_info``; the clearance the devices keep (m); and ``more``. Read back by
    `header_devices` and `recorded_scene`."""
    slots = list(devices if devices is not None else scene.devices)
    records = list(infos) + [None] * (len(slots) - len(infos))
    entries = [_device_entry(slot, info) for slot, info in zip(slots, records, strict=True)]
    first = entries[0]
    return {
        "scene": str(scene.path) if scene.path is not None else "",
        "title": scene.title,
        "geometry": first["geometry"],
        "limits": first["limits"],
        "hardware": first["hardware"],
        "device_info": first["device_info"],
        "devices": entries,
        "clearance_m": scene.clearance_m,
        **more,
    }


def _device_entry(slot: DeviceSlot, info: dict | None) -> dict:
    placement = slot.placement
    return {
        "name": slot.name,
        "placement": {
            "origin_m": list(placement.origin_m),
            "yaw_deg": math.degrees(placement.yaw_rad),
        },
        "geometry": {"lx": slot.geometry.lx, "lz": slot.geometry.lz},
        "limits": {"t_min": slot.limits.t_min, "t_max": slot.limits.t_max},
        "hardware": dataclasses.asdict(slot.hardware),
        "strategy": slot.strategy,
        "device_info": info,
    }


def header_devices(meta: dict, scene: Scene) -> tuple[DeviceSlot, ...]:
    """The devices of a recording's header (`scene_meta`) as slots over ``scene``'s (the one
    it was run on): each one's placement, geometry, limits, hardware and strategy as recorded,
    its start and sites the scene's device of that name (else its first's). A version 1
    header's one device is the header's own geometry and limits.

    Raises:
        RecordingError: an entry that cannot be read (naming the device).
    """
    entries = meta.get("devices")
    if not isinstance(entries, list) or not entries:
        entries = [{"name": scene.devices[0].name, **meta}]
    named = {d.name: d for d in scene.devices}
    return tuple(
        _slot(entry, named.get(str(entry.get("name", "")), scene.devices[0])) for entry in entries
    )


def _slot(entry: dict, base: DeviceSlot) -> DeviceSlot:
    try:
        placement = entry.get("placement") or {}
        o = [float(c) for c in placement.get("origin_m", (0.0, 0.0, 0.0))]
        g, lim, hw = (entry.get(k) or {} for k in ("geometry", "limits", "hardware"))
        hardware = base.hardware
        if hw:
            known = {f.name for f in dataclasses.fields(HardwareSpec)}
            values: dict[str, Any] = {
                k: tuple(v) if isinstance(v, list) else v for k, v in hw.items() if k in known
            }
            hardware = HardwareSpec(**values)
        strategy = entry.get("strategy", base.strategy)
        return dataclasses.replace(
            base,
            name=str(entry.get("name", base.name)),
            placement=Placement(
                origin_m=(o[0], o[1], o[2]),
                yaw_rad=math.radians(float(placement.get("yaw_deg", 0.0))),
            ),
            geometry=Geometry(lx=float(g["lx"]), lz=float(g["lz"])) if g else base.geometry,
            limits=(
                TensionLimits(t_min=float(lim["t_min"]), t_max=float(lim["t_max"]))
                if lim
                else base.limits
            ),
            hardware=hardware,
            strategy=strategy if strategy in STRATEGIES else base.strategy,
        )
    except (KeyError, TypeError, ValueError, TchiError):
        raise RecordingError(
            f"the recording's header is damaged (device {entry.get('name')!r})"
        ) from None


_SCENES: dict[str, Scene] = {}


def recorded_scene(meta: dict) -> tuple[Scene, str]:
    """The scene a recording was run on (`scene_meta`'s ``scene``, loaded once per process;
    the bundled scene of that name, or the back, when the file is not here) with its devices
    as recorded (`header_devices`), each recording its own copy (the meshes are shared); and
    a note on what could not be taken from the header ("" when all was).

    Raises:
        RecordingError: a device entry that cannot be read.
    """
    name = str(meta.get("scene") or "")
    note = ""
    scene = None
    for candidate in (name, Path(name).name):
        if candidate:
            try:
                scene = _load_once(candidate)
                break
            except SceneError:
                continue
    if scene is None:
        scene = _load_once(str(SCENES / "back.toml"))
        note = f"scene {name or '(none)'} is not here: drawn on the back"
    scene = copy.copy(scene)
    scene.devices = header_devices(meta, scene)
    return scene, note


def _load_once(name: str) -> Scene:
    if name not in _SCENES:
        _SCENES[name] = load_scene(name)
    return _SCENES[name]


def tick_of(row: np.void, objects: Sequence[str]) -> TickState:
    """A stored row back into the tick it records (`tick_values` the other way): a
    recording's row, or the servo process's shared one (whose ``gain`` and ``safe`` it takes
    too); ``objects`` are the object codes' names ("" first)."""
    names = row.dtype.names or ()

    def vec(a: str, b: str, c: str) -> Vec3:
        return (float(row[a]), float(row[b]), float(row[c]))

    code, layer, mode = int(row["object"]), int(row["layer"]), int(row["mode"])
    step = HapticStep(
        t=float(row["t"]),
        position=vec("x", "y", "z"),
        proxy=vec("proxy_x", "proxy_y", "proxy_z"),
        desired=vec("fd_x", "fd_y", "fd_z"),
        rendered=vec("fr_x", "fr_y", "fr_z"),
        tensions=vec("t1", "t2", "t3"),
        feasible=bool(row["feasible"]),
        in_contact=bool(row["in_contact"]),
        depth=float(row["depth"]),
        object=objects[code] if code < len(objects) else "",
        layer=LAYERS[layer] if layer < len(LAYERS) else "",
    )
    seq = int(row["seq"])
    return TickState(
        step=step,
        lengths=vec("L1", "L2", "L3"),
        mode=MODES[mode] if mode < len(MODES) else "force",
        gain=float(row["gain"]) if "gain" in names else 1.0,
        safe=bool(row["safe"]) if "safe" in names else seq == 0,
        faults=int(row["faults"]),
        seq=seq,
    )


def read_recording(path: str | Path) -> Recording:
    """Open a recording, including one cut short by a crash (a partial last row is dropped and
    `Recording.warning` says so). The rows are mapped from the file, not read.

    Raises:
        RecordingError: one line naming the problem: no such file, not a tchi-web recording,
            another version, a header cut short or damaged, columns of another layout.
    """
    path = Path(path)
    version, meta, offset = _read_header(path)
    layout, row = (COLUMNS, ROW_DTYPE) if version == 2 else (COLUMNS_V1, ROW_DTYPE_V1)
    if meta.get("columns") != [c.name for c in layout] or meta.get("row_bytes") != row.itemsize:
        raise RecordingError(
            f"{path}: the recording's columns are not version {version}'s ({row.itemsize}-byte "
            f"rows of {len(layout)} columns)"
        )
    devices = meta.get("devices", [{}]) if version == 2 else [{}]
    if (
        not isinstance(devices, list)
        or not devices
        or not all(isinstance(d, dict) and isinstance(d.get("name", ""), str) for d in devices)
    ):
        raise RecordingError(f"{path}: the recording's header is damaged (its devices)")
    for key in _CODED.values():
        names = meta.get(key)
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise RecordingError(f"{path}: the recording's header is damaged (its {key})")
    n, dropped = divmod(path.stat().st_size - offset, row.itemsize)
    if n == 0:
        data = np.zeros(0, dtype=row)
    else:
        data = np.memmap(path, dtype=row, mode="r", offset=offset, shape=(n,))
    return Recording(meta, data, path, dropped)


def _read_header(path: Path) -> tuple[int, dict, int]:
    """A recording's version, its header (the JSON object) and where its rows start (B)."""
    try:
        with open(path, "rb") as f:
            head = f.read(12)
            if not head:
                raise RecordingError(f"{path}: the file is empty")
            if head[:7] != MAGIC[:7] or (len(head) >= 8 and not head[7:8].isdigit()):
                raise RecordingError(f"{path}: not a tchi-web recording")
            if len(head) < 8:
                raise RecordingError(f"{path}: the recording's header is cut short")
            version = int(head[7:8])
            if version not in READS:
                raise RecordingError(
                    f"{path}: a recording of version {version}; this tchi-web reads versions "
                    f"{' and '.join(map(str, READS))}"
                )
            if len(head) < 12:
                raise RecordingError(f"{path}: the recording's header is cut short")
            (size,) = struct.unpack_from("<I", head, 8)
            blob = f.read(size)
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a folder, not a recording") from None
    if len(blob) < size:
        raise RecordingError(
            f"{path}: the recording's header is cut short ({len(blob)} of {size} bytes)"
        )
    try:
        meta = json.loads(blob)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise RecordingError(f"{path}: the recording's header is damaged") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{path}: the recording's header is damaged")
    return version, meta, 12 + size


def recordings_dir() -> Path:
    """Where ``tchi-web serve`` records sessions: ``recordings`` in tchi-web's data folder,
    ``$TCHI_WEB_DATA`` (else ``$XDG_DATA_HOME/tchi-web``, else ``~/.local/share/tchi-web``),
    where the training store keeps its database too."""
    data = os.environ.get("TCHI_WEB_DATA") or Path(
        os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share", "tchi-web"
    )
    return Path(data) / "recordings"


@dataclass(frozen=True)
class Retention:
    """How much of a station's recordings folder is kept: the newest recordings up to
    ``max_bytes`` in all (B, notes included) and none older than ``max_age_s`` (s, by the time
    they were last written); None leaves that bound out. The default, 5 GB and 30 days, keeps
    about eight hours of sessions at 1 kHz (10 MB a minute) and a month of classes.
    """

    max_bytes: int | None = 5_000_000_000
    max_age_s: float | None = 30 * 86400.0

    def __post_init__(self) -> None:
        if self.max_bytes is not None and self.max_bytes <= 0:
            raise TchiError(f"retention max_bytes must be positive, got {self.max_bytes}")
        if self.max_age_s is not None and not self.max_age_s > 0:
            raise TchiError(f"retention max_age_s must be positive, got {self.max_age_s}")

    def describe(self) -> str:
        """In words: "the newest 5 GB of recordings, none older than 30 days"."""
        size = (
            "recordings of any total size"
            if self.max_bytes is None
            else f"the newest {size_text(self.max_bytes)} of recordings"
        )
        age = "" if self.max_age_s is None else f", none older than {self.max_age_s / 86400:g} days"
        return size + age


DEFAULT_RETENTION = Retention()
"""What a station keeps unless told: 5 GB, 30 days."""


def size_text(n_bytes: float) -> str:
    """A size in bytes as people read it: "5 GB", "12.3 MB" (SI prefixes)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.3g} {unit}"
    return f"{n_bytes:.0f} B"


def prune_recordings(
    folder: str | Path,
    retention: Retention,
    *,
    keep: Iterable[str | Path] = (),
    now: float | None = None,
) -> list[Path]:
    """Delete the oldest recordings of ``folder`` (``*.tchi`` and their notes) until the rest
    fit ``retention``; never one of ``keep`` (the recording being written), which counts in
    the total all the same. ``now`` is the wall clock (s since the epoch, default now).
    Returns what was deleted, oldest first; a file that vanishes or resists is left out."""
    now = time.time() if now is None else now
    kept = {Path(k).resolve() for k in keep}
    found = []
    for path in Path(folder).glob("*.tchi"):
        try:
            st = path.stat()
        except OSError:
            continue
        notes = notes_path(path)
        size = st.st_size + (notes.stat().st_size if notes.exists() else 0)
        found.append((path.resolve() in kept, st.st_mtime, size, path))
    found.sort(reverse=True)  # the ones kept, then the newest first
    total = 0
    deleted = []
    for is_kept, mtime, size, path in found:
        total += size
        if is_kept:
            continue
        too_big = retention.max_bytes is not None and total > retention.max_bytes
        too_old = retention.max_age_s is not None and now - mtime > retention.max_age_s
        if too_big or too_old:
            try:
                path.unlink()
                notes_path(path).unlink(missing_ok=True)
            except OSError:
                continue
            total -= size
            deleted.append(path)
    return deleted[::-1]


def notes_path(path: str | Path) -> Path:
    """The side file of a recording's notes: ``FILE.tchi.notes``."""
    return Path(str(path) + ".notes")


def add_note(path: str | Path, t: float, kind: str, text: str, **fields) -> None:
    """Append a note to a recording's side file: at ``t`` (s, the recording's clock), a
    ``kind`` (such as "trial" or "answer"), a line of ``text`` and any JSON ``fields``."""
    line = json.dumps({"t": float(t), "kind": kind, "text": text, **fields})
    with open(notes_path(path), "a") as f:
        f.write(line + "\n")


def read_notes(path: str | Path) -> list[dict]:
    """A recording's notes, in time order (none without a side file; bad lines skipped)."""
    try:
        lines = notes_path(path).read_bytes().decode("utf-8", "replace").splitlines()
    except FileNotFoundError:
        return []
    notes = []
    for line in lines:
        try:
            note = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut short by a crash
        if isinstance(note, dict) and isinstance(note.get("t"), int | float):
            notes.append(note)
    return sorted(notes, key=lambda n: n["t"])


def write_steps(path: str | Path, scene: Scene, *fingers: Sequence[HapticStep], **meta) -> Path:
    """A recording of rendered ticks, as a pipeline without a servo loop gives them (a
    simulated exam's, say): ``fingers`` holds each of the scene's first devices' steps, in its
    order; the cable lengths come from each tick's fingertip. A finger with fewer ticks than
    another holds its last one (a finger done waits where it ended). Readable as any other
    (`read_recording`); ``meta``: more header entries."""
    slots = list(scene.devices[: len(fingers)])
    if not fingers or len(slots) != len(fingers) or not all(fingers):
        raise RecordingError(
            f"write_steps needs steps for 1 to {len(scene.devices)} device(s), each with a "
            f"tick, got {len(fingers)}"
        )
    header = scene_meta(scene, devices=slots, mode="force", **meta)
    recorder = Recorder(path, objects=[o.name for o in scene.objects], meta=header)
    for i in range(max(len(f) for f in fingers)):
        for k, (slot, steps) in enumerate(zip(slots, fingers, strict=True)):
            step = steps[min(i, len(steps) - 1)]
            device_point = slot.placement.to_device(np.asarray(step.position))
            lengths = inverse_kinematics(slot.geometry, device_point)
            lengths_m = (float(lengths[0]), float(lengths[1]), float(lengths[2]))
            recorder.append(TickState(step=step, lengths=lengths_m), device=k)
    recorder.close()
    return Path(path)
