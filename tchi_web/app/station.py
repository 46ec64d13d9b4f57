"""The station: the one owner of the app's state, and every change to it (no viser here).

A `Station` is one session at one place: the scene, the servo process that drives its devices
(one `LoopProcess`), the instructors, the recording under way and the folder's retention, the
guided tour, and one `DeviceState` per device of the scene (one device is a list of one): that
device's force panel settings, its simulated hand, what is shown of it and its history.

**Every setting of a device has one owner: the servo process.** An edit (`DeviceState.set_limits`,
`set_geometry`, `set_strategy`) is a request; the process answers with what the device took
(`Effective`), and that answer, as it arrives, becomes the scene's slot of the device
(`Scene.devices`, the one record every page, the Design panel and the recording's header read)
and its ``note`` says why it differs from the edit ("the device caps t_max at 13.865 N: its
pulley is 12 mm ..."). Panels, the trainer and the session viewer read the station and change
it only through its methods; each change tells the station's listeners (`subscribe`) what
changed and of which device, so that the viser side (`tchi_web.app.server`) redraws and puts
every browser's widgets in step.

It is usable without a browser or a viser server: a test or a notebook can build one, start
its loop, change its settings and read what it would show (`DeviceState.compute_display`).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from tchi_web.core import (
    ForceCheck,
    ForceSet,
    Geometry,
    Strategy,
    TchiError,
    TensionLimits,
    VecLike,
    available_force_set,
    check_force,
    evaluate_workspace,
    forward_kinematics,
    grid_points,
    map_force,
)
from tchi_web.design import Design
from tchi_web.design.compare import DeviceRecord, load_device
from tchi_web.design.judge import Judgement, judge, scene_task
from tchi_web.devices import (
    DeviceLink,
    Effective,
    LoopProcess,
    Mode,
    Retention,
    add_note,
    parse_device_uri,
    prune_recordings,
    recordings_dir,
)
from tchi_web.devices.process import (
    PlaceFinger,
    Record,
    SetGeometry,
    SetLimits,
    SetStrategy,
)
from tchi_web.devices.recording import DEFAULT_RETENTION, device_labels, size_text
from tchi_web.haptics import Scene, load_scene
from tchi_web.haptics.scene import DeviceSlot

__all__ = [
    "HISTORY_S",
    "PAPER_FORCES",
    "PAPER_GEOMETRY",
    "PAPER_POSE_LENGTHS",
    "QUANTITIES",
    "Change",
    "DeviceState",
    "Display",
    "ForceSource",
    "History",
    "Station",
    "Tour",
    "WorkspaceSlice",
]

PAPER_POSE_LENGTHS = (0.4, 0.6, 1.0)
"""The paper's example pose: cable lengths, m (eq. 4 gives P = (-0.525, 0.2747, -0.0944) m)."""
PAPER_GEOMETRY = Geometry(lx=0.8, lz=0.9)
"""The paper's base for its examples: Lx 0.8 m, Lz 0.9 m."""
PAPER_FORCES = ((0.1, 1.0, 0.2), (-0.5, -1.0, -0.5), (-0.3, -0.9, -0.2))
"""The paper's Examples 1-3: desired forces, N."""
HISTORY_S = 5.0
"""The live plots show the last this many seconds."""
WORKSPACE_GRID = 120
"""Points per side of a workspace slice."""
WORKSPACE_MARGIN_M = 0.1
"""A workspace slice reaches this far past the base triangle, m."""
DESIGN_PUSH_N = 5.0
"""The Design panel's task: a push of this force (N) along the skin normal at every skin point."""
DESIGN_RECORDS = ("phantom-premium-3.0",)
"""The device records the Design panel compares with."""


@functools.cache
def design_records() -> tuple[DeviceRecord, ...]:
    """`DESIGN_RECORDS`, loaded once per process."""
    return tuple(load_device(key) for key in DESIGN_RECORDS)


QUANTITIES = ("feasible", "largest force", "inscribed radius", "condition number")
"""What a workspace slice can show."""
LISTING_S = 1.0
"""The recordings folder is listed at most this often (s), for every browser together."""
ANSWER_WAIT_S = 2.0
"""How long the tour waits for the servo process's answer to its edits, s."""

ForceSource = Literal["contact", "typed"]
Change = Literal["settings", "force_set", "tour", "recordings"]
"""What a listener is told (with the device's number, or None for the whole station): any
setting changed (redraw the device, sync the widgets), a force set was shown or hidden, the
tour moved on (frame the cameras for it), the recordings folder's listing changed."""
Listener = Callable[[Change, "int | None"], None]


@dataclass(frozen=True)
class Display:
    """Everything the 3D scene shows of a device at one instant (SI units): fingertip (3,) m,
    desired and rendered force (3,) N, tensions (3,) N, the feasibility check and the force set
    at P (in the device's frame {0})."""

    position: np.ndarray
    desired: np.ndarray
    rendered: np.ndarray
    tensions: np.ndarray
    check: ForceCheck | None
    force_set: ForceSet | None


@dataclass(frozen=True)
class History:
    """The recent displayed states, oldest first: times (N,) s (monotonic), positions (N, 3) m,
    rendered forces (N, 3) N and tensions (N, 3) N."""

    t: np.ndarray
    position: np.ndarray
    rendered: np.ndarray
    tensions: np.ndarray


@dataclass(frozen=True)
class WorkspaceSlice:
    """A computed workspace slice of one device (``device``: its `DeviceState.label`):
    points (N, 3) m and the quantity's values (N,) there (NaN where it has none), from ``low``
    to ``high``, for a force along ``direction`` (3,) at ``y`` (m)."""

    device: str
    points: np.ndarray
    values: np.ndarray
    quantity: str
    low: float
    high: float
    direction: np.ndarray
    y: float


@dataclass(frozen=True)
class Tour:
    """Where the guided tour through the paper's examples stands: the device it acts on, the
    example shown (0: the scene's own settings), and what that device had before the tour
    (its slot and force panel settings, restored by `Station.back_to_the_scene`)."""

    device: int = 0
    step: int = 0
    before: tuple | None = None


class DeviceState:
    """One device of a station (see the module docstring): its settings as the servo process
    answered them (`slot`), the force panel's settings, the simulated hand, the last display
    and its history, the design study of it."""

    def __init__(self, station: Station, index: int, uri: str, history_rows: int):
        self.station, self.index, self.uri = station, index, uri
        self.name = station.scene.devices[index].name
        """The device, as the scene names it."""
        parsed = parse_device_uri(uri)
        self.simulated = parsed.scheme == "sim"
        self.script = parsed.options.get("script", "hold") if self.simulated else None
        self.link: DeviceLink = station.process.devices[index]
        self.info, self.adopted, self.note = None, (), ""
        """The device's DEVICE_INFO record, the fields it adopted from it, and why it took
        something other than the last edit asked ("" when it took it)."""
        demo = station.scene.demo_force
        self.force_source: ForceSource = "typed" if demo is not None else "contact"
        self.typed_force = np.zeros(3) if demo is None else np.asarray(demo, dtype=float)
        self.show_force_set = demo is not None  # shown for the paper's demos; a toggle else
        self.last_verdict: tuple[float, str] | None = None  # (monotonic s, the read-out)
        self.hand_held = False  # an instructor holds the simulated hand at a point
        self.display: Display | None = None  # the last state shown
        self._history: deque = deque(maxlen=history_rows)
        self._design: tuple[tuple, Judgement] | None = None  # (the settings, the study)

    # ------------------------------------------------------------ its settings
    @property
    def slot(self) -> DeviceSlot:
        """The device's settings as the servo process answered them (geometry, hardware,
        limits, strategy; its placement and start)."""
        return self.station.scene.devices[self.index]

    @property
    def label(self) -> str:
        """How the pages name the device: "" when it is alone, else its name."""
        return device_labels(self.station.scene.device_names)[self.index]

    @property
    def geometry(self) -> Geometry:
        return self.slot.geometry

    @property
    def limits(self) -> TensionLimits:
        return self.slot.limits

    @property
    def target(self) -> tuple[float, float, float]:
        """Where its position target (and a simulated hand) is, m."""
        s = self.slot.start
        return self.link.target or (float(s[0]), float(s[1]), float(s[2]))

    def answered(self, effective: Effective) -> None:
        """The servo process's answer to the start or an edit: the device's settings now."""
        e = effective.slot
        with self.station.lock:
            self.station.scene.update_device(
                self.index,
                geometry=e.geometry,
                hardware=e.hardware,
                limits=e.limits,
                strategy=e.strategy,
            )
            self.info, self.adopted, self.note = effective.info, effective.adopted, effective.note
        self.station._tell("settings", self.index)

    def set_geometry(self, lx: float, lz: float) -> int:
        """Ask for new base lengths, m (the model, a simulated device and the drawing follow
        the answer); returns the request's number (`DeviceLink.wait`).

        Raises:
            ValueError: lengths a `Geometry` cannot have.
        """
        return self.link.send(SetGeometry(Geometry(lx=lx, lz=lz)))

    def set_limits(self, t_min: float, t_max: float, pulley_radius_m: float) -> int:
        """Ask for new tension limits (N) and pulley radius (m): the device takes what it can
        (its motors cap t_max; one that reports its own record keeps its hardware and its
        clamp) and `note` says why it took something else. Returns the request's number.

        Raises:
            ValueError: limits a `TensionLimits` or a pulley a `HardwareSpec` cannot have.
        """
        from dataclasses import replace

        hardware = replace(self.slot.hardware, pulley_radius_m=pulley_radius_m)
        return self.link.send(SetLimits(TensionLimits(t_min=t_min, t_max=t_max), hardware))

    def set_force(
        self,
        *,
        source: ForceSource,
        typed: VecLike,
        strategy: Strategy,
        show_force_set: bool,
    ) -> ForceCheck | None:
        """The force panel's settings (the strategy is asked of the servo process); returns the
        typed force's check (None when contact drives the force, or on the base plane)."""
        with self.station.lock:
            self.force_source = source
            self.typed_force = np.array(typed, dtype=float)
            if strategy != self.slot.strategy:
                self.link.send(SetStrategy(strategy))
            self.show_force_set = bool(show_force_set)
            check = self.compute_display().check
        self.station._tell("force_set", self.index)
        self.station._tell("settings", self.index)
        return check if source == "typed" else None

    # ------------------------------------------------------------ the hand
    def set_fingertip(self, position: VecLike) -> None:
        """Where the simulated user's hand takes the finger, m."""
        self.hand_held = True
        self.link.set_target(position)

    def resume_script(self) -> None:
        """Give the simulated hand back to its script after a drag."""
        self.hand_held = False
        self.link.release_hand()

    # ------------------------------------------------------------ what is shown
    def compute_display(self) -> Display:
        """What the 3D scene shows of the device now: the loop's latest tick, or the typed
        force mapped at the fingertip (Examples 1-3), with its feasibility check and force set.
        Positions and forces are the world's; the check and the force set are in the device's
        frame {0} (`SceneView` turns them into the world's)."""
        st, slot = self.link.state, self.slot
        placement, g, limits = slot.placement, slot.geometry, slot.limits
        step = None if st is None else st.step
        p = np.asarray(step.position if step is not None else slot.start, dtype=float)
        at = placement.to_device(p)
        if self.force_source == "typed":
            desired = self.typed_force.copy()
            try:
                mapped = map_force(
                    g, at, placement.to_device_vector(desired), limits, slot.strategy
                )
                rendered, tensions = placement.to_world_vector(mapped.force), mapped.tensions
            except TchiError:  # on the base plane
                rendered, tensions = np.zeros(3), np.full(3, limits.t_min)
        elif step is not None:
            desired, rendered = np.asarray(step.desired), np.asarray(step.rendered)
            tensions = np.asarray(step.tensions)
        else:
            desired, rendered, tensions = np.zeros(3), np.zeros(3), np.full(3, limits.t_min)
        try:
            check = check_force(g, at, placement.to_device_vector(desired), limits)
            force_set = available_force_set(g, at, limits) if self.show_force_set else None
        except TchiError:  # on the base plane
            check, force_set = None, None
        return Display(p, desired, rendered, tensions, check, force_set)

    def shown(self, d: Display) -> None:
        """``d`` was drawn: keep it as the current display and in the history."""
        with self.station.lock:
            self.display = d
            self._history.append(
                (time.monotonic(), d.position.copy(), d.rendered.copy(), d.tensions.copy())
            )

    @property
    def history(self) -> History:
        """The last `HISTORY_S` seconds of displayed states."""
        with self.station.lock:
            rows = list(self._history)
        if rows:  # a slow publisher keeps older rows: show the last HISTORY_S seconds only
            rows = [r for r in rows if r[0] >= rows[-1][0] - HISTORY_S]
        if not rows:
            empty = np.zeros((0, 3))
            return History(np.zeros(0), empty, empty, empty)
        return History(*(np.array([r[k] for r in rows]) for k in range(4)))

    # ------------------------------------------------------------ studies of it
    def _design_key(self) -> tuple:
        slot = self.slot
        return (slot.geometry, slot.hardware, slot.limits, slot.placement)

    def design_study(self) -> Judgement | None:
        """The design study of the device as it stands (base, pulley, limits, the scene's
        damping) on a push of `DESIGN_PUSH_N` along the back's skin normal at every skin point
        (in its frame {0}), beside `DESIGN_RECORDS` (`tchi_web.design.judge.judge`); None
        without a back. Kept until a setting changes (one to three seconds to compute anew)."""
        scene = self.station.scene
        if scene.anatomy is None:
            return None
        key = self._design_key()
        if self._design is None or self._design[0] != key:
            self._design = (key, self.judged())
        return self._design[1]

    def design(self) -> Design:
        """The device as it stands as a `Design`, at the rate its loop runs at."""
        scene = self.station.scene
        design = Design.of_scene(scene, self.index, name=self.name)
        return dataclasses.replace(design, rate_hz=self.station.rate_hz)

    def judged(self, *, with_sensitivity: bool = False) -> Judgement:
        """The design study of the device as it stands, computed now (`design_study` keeps
        one; ``with_sensitivity`` adds the sensitivity table, a few seconds more)."""
        scene = self.station.scene
        design = self.design()
        task = scene_task(scene, "push", DESIGN_PUSH_N, device=self.index)
        return judge(
            scene,
            design,
            task,
            list(design_records()),
            device=self.index,
            with_sensitivity=with_sensitivity,
        )

    def design_known(self) -> Judgement | None:
        """The design study of the device's settings now if it is computed (`design_study`),
        else None: what a page shows without waiting for it."""
        known = self._design
        return known[1] if known is not None and known[0] == self._design_key() else None

    def workspace_slice(
        self,
        direction: np.ndarray,
        y: float,
        quantity: str,
        progress: Callable[[float], None] = lambda fraction: None,
    ) -> WorkspaceSlice:
        """A slice of the device's workspace at ``y`` (m, its frame {0}) for a force along
        ``direction`` (3,, world), showing one of `QUANTITIES`; ``progress`` gets the fraction
        done. The points are the world's.

        Raises:
            TchiError: an unknown quantity or a zero direction.
        """
        if quantity not in QUANTITIES:
            raise TchiError(f"quantity must be one of {', '.join(QUANTITIES)}, got {quantity!r}")
        norm = float(np.linalg.norm(direction))
        if not (np.all(np.isfinite(direction)) and norm > 0):
            raise TchiError("the direction must not be zero")
        slot = self.slot
        g, limits, pl = slot.geometry, slot.limits, slot.placement
        m, n = WORKSPACE_MARGIN_M, WORKSPACE_GRID
        points = grid_points(np.linspace(-g.lx - m, m, n), [y], np.linspace(-g.lz - m, m, n))
        along = pl.to_device_vector(np.asarray(direction, dtype=float) / norm)
        parts = []
        chunks = np.array_split(points, 10)
        for k, chunk in enumerate(chunks):
            parts.append(evaluate_workspace(g, chunk, along, limits))
            progress((k + 1) / len(chunks))
        values = {
            "feasible": np.concatenate([p.feasible for p in parts]).astype(float),
            "largest force": np.concatenate([p.max_force for p in parts]),
            "inscribed radius": np.concatenate([p.inscribed_radius for p in parts]),
            "condition number": np.log10(np.concatenate([p.condition for p in parts])),
        }[quantity]
        finite = np.where(np.isfinite(values), values, np.nan)
        low, high = float(np.nanmin(finite)), float(np.nanmax(finite))
        return WorkspaceSlice(
            self.label, pl.to_world(points), finite, quantity, low, high, direction / norm, y
        )


class Station:
    """The app's state and its changes (see the module docstring).

    Args:
        scene_path: scene file.
        devices: each device's URI (the scene's device name -> URI; a device not named is
            simulated), or one URI for every device; by default the simulated fingertip,
            running the scripted palpation session on a scene with the back.
        mode: servo control mode.
        instructor_token: the token that unlocks the instructor role (random if None).
        record: record from the start (`start`) into ``recordings`` (default
            `recordings_dir`).
        retention: how much of ``recordings`` is kept (`check_retention`); None keeps all.
        history_rows: how many displayed states each device's `DeviceState.history` keeps.
    """

    def __init__(
        self,
        scene_path: str | Path,
        *,
        devices: str | Mapping[str, str] | None = None,
        mode: Mode = "force",
        rate_hz: float = 1000.0,
        instructor_token: str | None = None,
        record: bool = True,
        recordings: str | Path | None = None,
        retention: Retention | None = DEFAULT_RETENTION,
        history_rows: int = 200,
    ):
        self.scene: Scene = load_scene(scene_path)
        """The scene as loaded; its ``devices`` are every device's settings as the servo
        process answered them."""
        default = "sim?script=palpate" if self.scene.anatomy is not None else "sim"
        named = {} if devices is None or isinstance(devices, str) else dict(devices)
        uris = {n: named.get(n, devices if isinstance(devices, str) else default) for n in
                self.scene.device_names}  # fmt: skip
        self.mode: Mode = mode
        self.token = instructor_token or secrets.token_urlsafe(9)
        self.recordings = Path(recordings) if recordings is not None else recordings_dir()
        self.recording: Path | None = None  # the file being recorded
        self.retention = retention
        self.pruned: list[Path] = []  # the old recordings the retention deleted, oldest first
        self.record_error = ""  # why the last recording stopped on its own ("" if none did)
        self.recording_names: tuple[str, ...] = ()
        """The recordings folder's ``*.tchi`` files, newest first (`list_recordings`)."""
        self._listed_at = -LISTING_S
        self._record_at_start = record
        self.lock = threading.RLock()  # guards the state below (every device's)
        self.process = LoopProcess(self.scene.path or scene_path, uris, mode=mode, rate_hz=rate_hz)
        self.devices = [DeviceState(self, k, uri, history_rows) for k, uri in
                        enumerate(uris.values())]  # fmt: skip
        """Every device's state, in the scene's order."""
        self.process.subscribe(lambda k, effective: self.devices[k].answered(effective))
        self.tour = Tour()
        self.instructors: set[int] = set()  # the client ids that unlocked the role
        self._listeners: list[Listener] = []

    # ------------------------------------------------------------- life
    def subscribe(self, listener: Listener) -> None:
        """Call ``listener(change, device)`` after every change, with what changed and of
        which device (its number; None: the station's own)."""
        self._listeners.append(listener)

    def _tell(self, change: Change, device: int | None = None) -> None:
        for listener in list(self._listeners):
            listener(change, device)

    def start(self, *, cancelled: Callable[[], bool] | None = None) -> str:
        """Start the servo loop (raises `DeviceError` when a device cannot be opened) and, if
        asked, the recording; returns "" or why it could not record. Every device then holds
        the settings the servo process drives it with (`Effective`: what it adopted from the
        device's record). ``cancelled`` (a signal came) ends a start that is under way
        (`LoopProcess.start`)."""
        if not self.process.start(cancelled=cancelled):  # cancelled: nothing runs
            return ""
        for device in self.devices:
            if device.link.effective is not None:
                device.answered(device.link.effective)
        self.list_recordings(force=True)
        if self._record_at_start:
            try:
                self.start_recording()
            except TchiError as exc:  # serve on, unrecorded, and say why
                return str(exc)
        return ""

    def stop(self) -> None:
        """Cables to t_min (the loop's last command) and the loop stopped."""
        self.process.stop()

    # ------------------------------------------------------------- recording
    def start_recording(self) -> Path:
        """Record every tick from now on into a new file of ``recordings``
        (``YYYYmmdd-HHMMSS-<scene>.tchi``, which the servo process creates within
        `COMMAND_POLL_TICKS` ticks, its header the devices as it drives them); returns its
        path.

        Raises:
            TchiError: the folder cannot be written.
        """
        stem = time.strftime("%Y%m%d-%H%M%S") + "-" + Path(self.scene.path or "scene").stem
        path = self.recordings / f"{stem}.tchi"
        k = 1
        while path.exists():
            k += 1
            path = self.recordings / f"{stem}-{k}.tchi"
        try:
            self.recordings.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise TchiError(f"cannot record into {self.recordings}: {exc.strerror}") from None
        if not os.access(self.recordings, os.W_OK):
            raise TchiError(f"cannot record into {self.recordings}: not writable")
        if self.retention is not None:  # room for the new one first
            self.pruned += prune_recordings(self.recordings, self.retention, keep=[path])
        meta = {
            "device": " ".join(f"{d.name}={d.uri}" for d in self.devices),
            "mode": self.mode,
            "rate_hz": self.rate_hz,
        }
        with self.lock:
            self.process.send(Record(str(path), meta))
            self.recording = path
            self.record_error = ""
        self._tell("settings")
        return path

    def stop_recording(self) -> None:
        """End the recording under way (the file is complete once the loop has taken it)."""
        with self.lock:
            if self.recording is not None:
                self.process.send(Record(None))
                self.recording = None
        self._tell("settings")
        self.list_recordings(force=True)

    def check_recording(self) -> str:
        """Whether the servo process's recording failed since the last call: its reason (the
        recording is then over, `record_error` says why) or ""."""
        error = self.process.record_error
        if not error or error == self.record_error:
            return ""
        with self.lock:
            self.record_error = error
            self.recording = None
        self._tell("settings")
        return error

    def check_retention(self) -> str:
        """Keep ``recordings`` within `retention`: delete the oldest recordings beyond it (never
        the one being written; `pruned` lists them) and, when the one being written alone has
        grown past the whole size, stop it. Returns why it stopped it, or ""."""
        if self.retention is None:
            return ""
        with self.lock:
            recording = self.recording
        keep = [] if recording is None else [recording]
        self.pruned += prune_recordings(self.recordings, self.retention, keep=keep)
        limit = self.retention.max_bytes
        if recording is None or limit is None:
            return ""
        try:
            size = recording.stat().st_size
        except OSError:  # not created yet, or gone: the servo process says so
            return ""
        if size <= limit:
            return ""
        self.stop_recording()
        with self.lock:
            self.record_error = (
                f"{recording.name} reached {size_text(limit)}, the most the recordings folder keeps"
            )
        self._tell("settings")
        return self.record_error

    def list_recordings(self, *, force: bool = False) -> tuple[str, ...]:
        """List the recordings folder (newest first) into `recording_names`, at most once a
        `LISTING_S` unless ``force``d (a recording started or ended); listeners hear
        "recordings" when the listing changed."""
        now = time.monotonic()
        if not force and now - self._listed_at < LISTING_S:
            return self.recording_names
        self._listed_at = now
        found = []
        for p in self.recordings.glob("*.tchi") if self.recordings.is_dir() else ():
            try:
                found.append((-p.stat().st_mtime, p.name))
            except OSError:  # deleted meanwhile
                continue
        names = tuple(name for _, name in sorted(found))
        if names != self.recording_names:
            self.recording_names = names
            self._tell("recordings")
        return names

    @property
    def rate_hz(self) -> float:
        """The rate the servo loop runs at, Hz (its recordings, the design study and the Loop
        panel use it)."""
        return 1.0 / self.process.period

    def note(self, kind: str, text: str, **fields: Any) -> None:
        """Add a note to the recording under way at the loop's current time (see
        `tchi_web.devices.recording.add_note`)."""
        t = self.process.time_s
        if self.recording is not None and t is not None:
            add_note(self.recording, t, kind, text, **fields)

    # ------------------------------------------------------------- roles
    def is_instructor(self, client_id: int | None) -> bool:
        """Whether the browser ``client_id`` has unlocked the instructor role."""
        with self.lock:
            return client_id is not None and client_id in self.instructors

    def unlock(self, client_id: int, token: str) -> bool:
        """Grant the browser ``client_id`` the instructor role if ``token`` is right."""
        if not secrets.compare_digest(token.strip(), self.token):
            return False
        with self.lock:
            self.instructors.add(client_id)
        return True

    def forget(self, client_id: int) -> None:
        """A browser left: it is no instructor any more."""
        with self.lock:
            self.instructors.discard(client_id)

    # ------------------------------------------------------------- the tour
    def show_paper_example(self, k: int, device: int = 0) -> None:
        """The paper's example k (1-3) on device number ``device``: Lx 0.8, Lz 0.9, t_min 0,
        its pose and force (once the servo process has answered the edits, or
        `ANSWER_WAIT_S`). A tour under way on another device is undone first."""
        if self.tour.step and self.tour.device != device:
            self.back_to_the_scene()
        d = self.devices[device]
        before = self.tour.before if self.tour.step else (
            d.slot, d.force_source, d.typed_force.copy(), d.show_force_set
        )  # fmt: skip
        asked = [d.set_geometry(PAPER_GEOMETRY.lx, PAPER_GEOMETRY.lz)]
        asked.append(d.set_limits(0.0, d.limits.t_max, d.slot.hardware.pulley_radius_m))
        pose = d.slot.placement.to_world(forward_kinematics(PAPER_GEOMETRY, PAPER_POSE_LENGTHS))
        position = (float(pose[0]), float(pose[1]), float(pose[2]))
        d.link.send(PlaceFinger(position))
        d.set_fingertip(position)
        d.link.wait(max(asked), ANSWER_WAIT_S)
        with self.lock:
            d.force_source, d.typed_force = "typed", np.array(PAPER_FORCES[k - 1])
            self.tour = Tour(device, k, before)
        self._tell("settings", device)
        self._tell("tour", device)

    def back_to_the_scene(self) -> None:
        """Undo the tour: its device's base, limits, hardware, strategy and forces as before
        it, the finger put back at its start and the hand given back to its script."""
        with self.lock:
            tour, self.tour = self.tour, Tour()
        d = self.devices[tour.device]
        if tour.before is not None:
            slot, source, typed, force_set = tour.before
            d.link.send(SetGeometry(slot.geometry))
            d.link.send(SetLimits(slot.limits, slot.hardware))
            asked = d.link.send(SetStrategy(slot.strategy))
            with self.lock:
                d.force_source, d.typed_force, d.show_force_set = source, typed.copy(), force_set
            start = (float(slot.start[0]), float(slot.start[1]), float(slot.start[2]))
            d.link.send(PlaceFinger(start))
            d.link.set_target(start)
            if d.script in ("push", "palpate"):
                d.resume_script()
            d.hand_held = False
            d.link.wait(asked, ANSWER_WAIT_S)
        self._tell("force_set", tour.device)
        self._tell("settings", tour.device)
        self._tell("tour", tour.device)
