"""The station: the one owner of the app's state, and every change to it (no viser here).

A station is one device at one place: the scene's settings as they stand (base, limits,
hardware, strategy), the force panel's settings, the guided tour, the simulated hand, the
instructors, the recording under way, and the servo loop, whose published state (`state`,
`stats`) it mirrors for everyone else. On a scene with several devices (two thumbs) the first
device's station is the lead: it owns the servo process (one `ServoGroup` of every device),
the roles and the recording, and lists a station per device in `Station.fingers`; each of
those holds its own device's settings, hand, display and history. Panels, the trainer and
the session viewer read it and change it only through its methods; each change sends the
settings to the servo process and tells the station's listeners (`subscribe`) what changed, so
that the viser side (`tchi_web.app.server`) redraws the 3D scene and puts every browser's
widgets in step.

It is usable without a browser or a viser server: a test or a notebook can build one, start
its loop, change its settings and read what it would show (`compute_display`).
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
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
from tchi_web.design import Design, DesignFigures, Task, evaluate
from tchi_web.devices import (
    LoopProcess,
    Mode,
    Retention,
    add_note,
    parse_device_uri,
    prune_recordings,
    recordings_dir,
    scene_meta,
)
from tchi_web.devices.link import device_accepts
from tchi_web.devices.process import (
    Effective,
    LoopFinger,
    PlaceFinger,
    Record,
    SetGeometry,
    SetLimits,
    SetStrategy,
)
from tchi_web.devices.protocol import DeviceInfo
from tchi_web.devices.recording import DEFAULT_RETENTION, size_text
from tchi_web.haptics import Scene, load_scene

__all__ = [
    "HISTORY_S",
    "PAPER_FORCES",
    "PAPER_POSE_LENGTHS",
    "QUANTITIES",
    "Change",
    "Display",
    "ForceSource",
    "History",
    "Station",
    "WorkspaceSlice",
]

PAPER_POSE_LENGTHS = (0.4, 0.6, 1.0)
"""The paper's example pose: cable lengths, m (eq. 4 gives P = (-0.525, 0.2747, -0.0944) m)."""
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
QUANTITIES = ("feasible", "largest force", "inscribed radius", "condition number")
"""What a workspace slice can show."""

ForceSource = Literal["contact", "typed"]
Change = Literal["geometry", "force_set", "settings", "tour"]
"""What a listener is told: the base moved (redraw it), the force set was shown or hidden, any
setting changed (sync the widgets), the tour moved on (frame the cameras for it)."""


@dataclass(frozen=True)
class Display:
    """Everything the 3D scene shows at one instant (SI units): fingertip (3,) m, desired and
    rendered force (3,) N, tensions (3,) N, the feasibility check and the force set at P."""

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
    """A computed workspace slice: points (N, 3) m, their colours (N, 3) uint8, the legend
    (markdown) and a one-line summary."""

    points: np.ndarray
    colours: np.ndarray
    legend: str
    summary: str


class Station:
    """The app's state and its changes (see the module docstring).

    Args:
        scene_path: scene file.
        device: device URI (see `tchi_web.devices.registry`); by default the simulated
            fingertip, running the scripted palpation session on a scene with the back.
        mode: servo control mode.
        instructor_token: the token that unlocks the instructor role (random if None).
        record: record from the start (`start`) into ``recordings`` (default
            `recordings_dir`).
        retention: how much of ``recordings`` is kept (`check_retention`); None keeps all.
        history_rows: how many displayed states `history` keeps.
    """

    def __init__(
        self,
        scene_path: str | Path,
        *,
        device: str | Mapping[str, str] | None = None,
        mode: Mode = "force",
        instructor_token: str | None = None,
        record: bool = True,
        recordings: str | Path | None = None,
        retention: Retention | None = DEFAULT_RETENTION,
        history_rows: int = 200,
        _lead: Station | None = None,
        _index: int = 0,
    ):
        world = load_scene(scene_path) if _lead is None else _lead.world
        self.world: Scene = world
        """The scene as loaded, every device in it (`Scene.devices`)."""
        self.name = world.devices[_index].name
        """This station's device, as the scene names it."""
        several = len(world.devices) > 1
        self.scene: Scene = world.for_device(self.name) if several else world
        default = "sim?script=palpate" if world.anatomy is not None else "sim"
        if device is None or isinstance(device, str):  # every device the same kind
            uris = {d.name: device or default for d in world.devices}
        else:
            uris = {d.name: device.get(d.name, default) for d in world.devices}
        device = uris[self.name]
        uri = parse_device_uri(device)
        self.device = device
        self.lead = _lead or self
        """The station of the scene's first device: it owns the servo process, the roles and
        the recording of every device."""
        self.simulated = uri.scheme == "sim"
        self.script = uri.options.get("script", "hold") if self.simulated else None
        self.mode: Mode = mode
        self.token = instructor_token or secrets.token_urlsafe(9)
        self.recordings = Path(recordings) if recordings is not None else recordings_dir()
        self.recording: Path | None = None  # the file being recorded
        self.retention = retention
        self.pruned: list[Path] = []  # the old recordings the retention deleted, oldest first
        self.device_info: DeviceInfo | None = None  # the device's record, once started
        self.record_error = ""  # why the last recording stopped on its own ("" if none did)
        self._record_at_start = record and _lead is None
        self.loop: LoopProcess | LoopFinger
        if _lead is None:
            self.process = LoopProcess(
                self.scene.path or scene_path,
                uris if several else device,
                mode=mode,
                start=self.scene.start,
                objects=[o.name for o in self.scene.objects],
            )
            self.loop = self.process
            self.lock = threading.RLock()  # guards the state below (every device's)
        else:
            self.process = _lead.process
            self.loop = self.process.finger(_index)
            self.loop.target = tuple(float(c) for c in self.scene.start)  # type: ignore[assignment]
            self.lock = _lead.lock
        demo = self.scene.demo_force
        self.force_source: ForceSource = "typed" if demo is not None else "contact"
        self.typed_force = np.zeros(3) if demo is None else np.asarray(demo, dtype=float)
        self.show_force_set = demo is not None  # shown for the paper's demos; a toggle else
        self.last_verdict: tuple[float, str] | None = None  # (monotonic s, the read-out)
        self.hand_held = False  # an instructor holds the simulated hand at a point
        self.workspace_legend = ""
        self.tour_step = 0  # the paper example shown by the tour (0: the scene's own)
        self.display: Display | None = None  # the last state shown
        self.instructors: set[int] = set()  # the client ids that unlocked the role
        self._own = self._settings()
        self._design: tuple[tuple, DesignFigures] | None = None  # (settings, the study)
        self.show_design_margin = False  # the skin coloured by the design study's margin
        self._history: deque = deque(maxlen=history_rows)
        self._listeners: list[Callable[[Change], None]] = []
        self.fingers: list[Station] = [self]
        """Every device's station, this one (the lead's) first; only the lead's lists them."""
        if _lead is None and several:
            self.fingers += [
                Station(
                    scene_path,
                    device=uris,
                    mode=mode,
                    instructor_token=self.token,
                    record=False,
                    recordings=self.recordings,
                    retention=None,
                    history_rows=history_rows,
                    _lead=self,
                    _index=k,
                )
                for k in range(1, len(world.devices))
            ]

    # ------------------------------------------------------------- life
    def subscribe(self, listener: Callable[[Change], None]) -> None:
        """Call ``listener`` after every change, with what changed."""
        self._listeners.append(listener)

    def _tell(self, *changes: Change) -> None:
        for change in changes:
            for listener in list(self._listeners):
                listener(change)

    def start(self, *, cancelled: Callable[[], bool] | None = None) -> str:
        """Start the servo loop (raises `DeviceError` when the device cannot be opened) and, if
        asked, the recording; returns "" or why it could not record. The scene then holds the
        device's effective settings (`Effective`: what it adopted from the device's record).
        ``cancelled`` (a signal came) ends a start that is under way (`LoopProcess.start`)."""
        self.loop.start(cancelled=cancelled)
        if self.loop.effective is None:  # cancelled: nothing runs
            return ""
        for finger in self.fingers:
            finger._adopt(finger.loop.effective)
        if self._record_at_start:
            try:
                self.start_recording()
            except TchiError as exc:  # serve on, unrecorded, and say why
                return str(exc)
        return ""

    def stop(self) -> None:
        """Cables to t_min (the loop's last command) and the loop stopped."""
        self.loop.stop()

    # ------------------------------------------------------------- recording
    def start_recording(self) -> Path:
        """Record every tick from now on into a new file of ``recordings``
        (``YYYYmmdd-HHMMSS-<scene>.tchi``, which the servo process creates within
        `COMMAND_POLL_TICKS` ticks); returns its path.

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
        fingers = self.lead.fingers
        several = len(fingers) > 1
        infos = {
            f.name: None if f.device_info is None else dataclasses.asdict(f.device_info)
            for f in fingers
        }
        meta = scene_meta(
            self.world,
            views=[f.scene for f in fingers],
            device=" ".join(f"{f.name}={f.device}" for f in fingers) if several else self.device,
            mode=self.mode,
            rate_hz=1.0 / self.loop.period,
            device_info=infos if several else infos[self.name],
        )
        with self.lock:
            self.loop.send(Record(str(path), meta))
            self.recording = path
            self.record_error = ""
        self._tell("settings")
        return path

    def check_recording(self) -> str:
        """Whether the servo process's recording failed since the last call: its reason (the
        recording is then over, `record_error` says why) or ""."""
        self.loop.refresh()
        error = self.loop.record_error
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

    def stop_recording(self) -> None:
        """End the recording under way (the file is complete once the loop has taken it)."""
        with self.lock:
            if self.recording is not None:
                self.loop.send(Record(None))
                self.recording = None
        self._tell("settings")

    def note(self, kind: str, text: str, **fields: Any) -> None:
        """Add a note to the recording under way at the loop's current time (see
        `tchi_web.devices.recording.add_note`)."""
        state = self.loop.state
        if self.recording is not None and state is not None:
            add_note(self.recording, state.step.t, kind, text, **fields)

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

    # ------------------------------------------------------------- settings
    def set_geometry(self, lx: float, lz: float) -> None:
        """New base lengths, m: the model, the simulated device and the drawing follow.

        Raises:
            ValueError: lengths a `Geometry` cannot have.
        """
        g = Geometry(lx=lx, lz=lz)
        with self.lock:
            self.scene.geometry = g
            self.loop.send(SetGeometry(g))
        self._tell("geometry", "settings")

    def _adopt(self, effective: Effective | None) -> None:
        """Take the servo process's effective settings into the scene."""
        if effective is None:
            return
        with self.lock:
            self.scene.geometry = effective.geometry
            self.scene.hardware, self.scene.limits = effective.hardware, effective.limits
            self.device_info = effective.info

    def set_limits(self, t_min: float, t_max: float, pulley_radius_m: float) -> str:
        """New tension limits (N) and pulley radius (m); t_max is capped by the motors, and a
        device that reports its own record (DEVICE_INFO) keeps its hardware and its clamp
        (`device_accepts`). Returns why the edit was not taken as it was ("" if it was).

        Raises:
            ValueError: limits a `TensionLimits` cannot have.
        """
        hw = replace(self.scene.hardware, pulley_radius_m=pulley_radius_m)
        limits = TensionLimits(t_min=t_min, t_max=min(t_max, hw.t_max))
        why = ""
        if self.device_info is not None:
            hw, limits, why = device_accepts(self.device_info, hw, limits)
        with self.lock:
            self.scene.hardware, self.scene.limits = hw, limits
            self.loop.send(SetLimits(limits, hw))
        self._tell("settings")
        return why

    def set_force(
        self,
        *,
        source: ForceSource,
        typed: VecLike,
        strategy: Strategy,
        show_force_set: bool,
    ) -> ForceCheck | None:
        """The force panel's settings; returns the typed force's check (None when contact
        drives the force, or on the base plane)."""
        with self.lock:
            self.force_source = source
            self.typed_force = np.array(typed, dtype=float)
            if strategy != self.scene.strategy:
                self.scene.strategy = strategy
                self.loop.send(SetStrategy(strategy))
            self.show_force_set = bool(show_force_set)
            check = self.compute_display().check
        self._tell("force_set", "settings")
        return check if source == "typed" else None

    def _settings(self) -> tuple:
        s = self.scene
        return (
            s.geometry,
            s.limits,
            s.hardware,
            s.strategy,
            self.force_source,
            self.typed_force.copy(),
            self.show_force_set,
        )

    # ------------------------------------------------------------- the hand
    def set_fingertip(self, position: VecLike) -> None:
        """Where the simulated user's hand takes the finger, m."""
        self.hand_held = True
        self.loop.set_target(position)

    def resume_script(self) -> None:
        """Give the simulated hand back to its script after a drag."""
        self.hand_held = False
        self.loop.release_hand()

    # ------------------------------------------------------------- the tour
    def back_to_the_scene(self) -> None:
        """Undo the tour: the scene's own base, limits, hardware, strategy and forces, the hand
        given back to its script (or the finger put back at the start)."""
        geometry, limits, hardware, strategy, source, typed, force_set = self._own
        with self.lock:
            self.scene.geometry, self.scene.strategy = geometry, strategy
            self.scene.hardware, self.scene.limits = hardware, limits
            self.force_source, self.typed_force = source, typed.copy()
            self.show_force_set = force_set
            self.tour_step = 0
        self.loop.send(SetGeometry(geometry))
        self.loop.send(SetLimits(limits, hardware))
        self.loop.send(SetStrategy(strategy))
        start = (float(self.scene.start[0]), float(self.scene.start[1]), float(self.scene.start[2]))
        self.loop.send(PlaceFinger(start))
        self.loop.set_target(start)
        if self.script in ("push", "palpate"):
            self.resume_script()
        self.hand_held = False
        self._tell("geometry", "force_set", "settings", "tour")

    def show_paper_example(self, k: int) -> None:
        """The paper's example k (1-3): Lx 0.8, Lz 0.9, t_min 0, its pose and force."""
        self.set_geometry(0.8, 0.9)
        self.set_limits(0.0, self.scene.limits.t_max, self.scene.hardware.pulley_radius_m)
        pose = forward_kinematics(self.scene.geometry, PAPER_POSE_LENGTHS)
        position = (float(pose[0]), float(pose[1]), float(pose[2]))
        self.loop.send(PlaceFinger(position))
        self.set_fingertip(position)
        with self.lock:
            self.force_source = "typed"
            self.typed_force = np.array(PAPER_FORCES[k - 1])
            self.tour_step = k
        self._tell("settings", "tour")

    def tour_caption(self) -> str:
        """What the tour's current step shows and why (the scene's caption before it starts)."""
        k = self.tour_step
        if k == 0:
            return self.scene.caption or (
                "A guided tour of the paper's three examples at L = (0.4, 0.6, 1.0) m: press "
                "Example 1, 2, 3; Back to the scene restores this scene's own settings."
            )
        g = self.scene.geometry
        pose = forward_kinematics(g, PAPER_POSE_LENGTHS)
        force = PAPER_FORCES[k - 1]
        check = check_force(g, pose, force)  # the paper's test: tensions > 0
        t = ", ".join(f"{v:+.3f}" for v in check.tensions)
        head = (
            f"**Example {k}**: P = ({pose[0]:.3f}, {pose[1]:.3f}, {pose[2]:.3f}) m, "
            f"F = ({force[0]:g}, {force[1]:g}, {force[2]:g}) N, T = ({t}) N. "
        )
        if not check.L > 0:
            why = (
                f"L = {check.L:+.3f} m < 0: F points away from the base, its line meets "
                "y = 0 behind the fingertip; cables only pull towards the base, so no "
                "tensions render it."
            )
        elif not check.projection_feasible:
            why = (
                f"Its line meets y = 0 at P_int = ({check.x0:+.3f}, 0, {check.z0:+.3f}) m, "
                "outside the base triangle (the red point): a cable would have to push."
            )
        else:
            why = (
                f"Its line meets y = 0 at P_int = ({check.x0:+.3f}, 0, {check.z0:+.3f}) m, "
                "inside the base triangle (the green point): all three cables pull."
            )
            weakest = float(min(check.tensions))
            if weakest < 0.22:
                why += (
                    f" With the experiment's t_min = 0.22 N it would still fail: a cable "
                    f"would carry only {weakest:.3f} N."
                )
        return head + why

    # ------------------------------------------------------------- the design study
    def design_study(self) -> DesignFigures | None:
        """The design study of the device as it stands (base, pulley, t_min) on a push of
        `DESIGN_PUSH_N` along the back's skin normal at every skin point; None without a
        back. Kept until a setting changes."""
        anatomy = self.scene.anatomy
        if anatomy is None:
            return None
        with self.lock:
            g, hw, t_min = self.scene.geometry, self.scene.hardware, self.scene.limits.t_min
        key = (g, hw, t_min)
        if self._design is None or self._design[0] != key:
            design = Design.of(g, hw, name="this device").but(t_min=t_min)
            skin = anatomy.skin
            task = Task.push(skin.triangles_center, skin.face_normals, DESIGN_PUSH_N)
            self._design = (key, evaluate(design, task))
        return self._design[1]

    # ------------------------------------------------------------- the workspace
    def workspace_slice(
        self,
        direction: np.ndarray,
        y: float,
        quantity: str,
        progress: Callable[[float], None] = lambda fraction: None,
    ) -> WorkspaceSlice:
        """A slice of the workspace at ``y`` (m) for a force along ``direction`` (3,), showing
        one of `QUANTITIES`; ``progress`` gets the fraction done. Sets the legend.

        Raises:
            TchiError: an unknown quantity or a zero direction.
        """
        if quantity not in QUANTITIES:
            raise TchiError(f"quantity must be one of {', '.join(QUANTITIES)}, got {quantity!r}")
        norm = float(np.linalg.norm(direction))
        if not (np.all(np.isfinite(direction)) and norm > 0):
            raise TchiError("the direction must not be zero")
        with self.lock:
            g, limits = self.scene.geometry, self.scene.limits
        m, n = WORKSPACE_MARGIN_M, WORKSPACE_GRID
        xs = np.linspace(-g.lx - m, m, n)
        zs = np.linspace(-g.lz - m, m, n)
        points = grid_points(xs, [y], zs)
        parts = []
        chunks = np.array_split(points, 10)
        for k, chunk in enumerate(chunks):
            parts.append(evaluate_workspace(g, chunk, direction, limits))
            progress((k + 1) / len(chunks))
        values = {
            "feasible": np.concatenate([p.feasible for p in parts]).astype(float),
            "largest force": np.concatenate([p.max_force for p in parts]),
            "inscribed radius": np.concatenate([p.inscribed_radius for p in parts]),
            "condition number": np.log10(np.concatenate([p.condition for p in parts])),
        }[quantity]
        finite = np.where(np.isfinite(values), values, np.nan)
        lo, hi = float(np.nanmin(finite)), float(np.nanmax(finite))
        s = np.nan_to_num((finite - lo) / (hi - lo if hi > lo else 1.0))
        colours = np.column_stack([255 * s, 80 + 100 * (1 - s), 255 * (1 - s)]).astype(np.uint8)
        d = direction / norm
        where = f"at y = {y:g} m for a force along ({d[0]:+.2f}, {d[1]:+.2f}, {d[2]:+.2f})"
        if quantity == "feasible":
            legend = (
                f"Slice {where}: **red** where some force along it can be rendered "
                "within the limits, **blue** where none can."
            )
        else:
            unit = {"largest force": " N", "inscribed radius": " N", "condition number": " (log10)"}
            legend = (
                f"Slice {where}: {quantity} from **blue** {lo:.3g}{unit[quantity]} to **red** "
                f"{hi:.3g}{unit[quantity]}."
            )
        with self.lock:
            self.workspace_legend = legend
        self._tell("settings")
        summary = f"{quantity} at y = {y:g} m: from {lo:.3g} to {hi:.3g}"
        return WorkspaceSlice(points, colours, legend, summary)

    def clear_workspace_legend(self) -> None:
        """The workspace slice is gone: so is its legend."""
        with self.lock:
            self.workspace_legend = ""
        self._tell("settings")

    # ------------------------------------------------------------- what is shown
    def compute_display(self) -> Display:
        """What the 3D scene shows now: the loop's latest tick, or the typed force mapped at
        the fingertip (Examples 1-3), with its feasibility check and force set. Positions and
        forces are the world's; the check and the force set are in the device's frame {0}
        (`SceneView` turns them into the world's for a placed device)."""
        st = self.loop.state
        scene = self.scene
        placement = scene.placement
        step = None if st is None else st.step
        p = np.asarray(step.position if step is not None else scene.start, dtype=float)
        at = placement.to_device(p)
        g, limits = scene.geometry, scene.limits
        if self.force_source == "typed":
            desired = self.typed_force.copy()
            try:
                mapped = map_force(
                    g, at, placement.to_device_vector(desired), limits, scene.strategy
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
        with self.lock:
            self.display = d
            self._history.append(
                (time.monotonic(), d.position.copy(), d.rendered.copy(), d.tensions.copy())
            )

    @property
    def history(self) -> History:
        """The last `HISTORY_S` seconds of displayed states."""
        with self.lock:
            rows = list(self._history)
        if rows:  # a slow publisher keeps older rows: show the last HISTORY_S seconds only
            rows = [r for r in rows if r[0] >= rows[-1][0] - HISTORY_S]
        if not rows:
            empty = np.zeros((0, 3))
            return History(np.zeros(0), empty, empty, empty)
        return History(*(np.array([r[k] for r in rows]) for k in range(4)))
