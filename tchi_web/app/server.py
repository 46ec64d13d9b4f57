"""The tchi-web browser app: a viser server over the servo loop.

`TchiApp` runs the servo loop (1 kHz, in a process of its own: `LoopProcess`) and a viser
server; a publisher thread draws the loop's latest state into the shared 3D scene at
``update_hz`` (40 Hz, so that browsers get over 30 distinct updates a second). Every browser
sees the same live device, and nothing here touches the loop's timing or shares its GIL.

Every browser gets its own GUI. Changing anything needs the instructor role, unlocked by typing
the token printed at start (or given with ``--instructor-token``); other browsers are viewers,
whose controls are disabled, and whose edits (if forced) are undone with a notification.
"""

from __future__ import annotations

import os
import secrets
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import viser

from tchi_web.app.panels import DEFAULT_PANELS, Frame, Panel, ViewPanel
from tchi_web.app.training import Trainer
from tchi_web.app.view import Display, SceneView, View
from tchi_web.core import (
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
from tchi_web.devices.process import (
    LoopProcess,
    PlaceFinger,
    Record,
    SetGeometry,
    SetLimits,
    SetStrategy,
)
from tchi_web.devices.recording import Mode, add_note, recordings_dir, scene_meta
from tchi_web.devices.registry import parse_device_uri
from tchi_web.haptics.scene import Scene, load_scene
from tchi_web.training.adaptive import Method
from tchi_web.training.store import Store

if TYPE_CHECKING:
    from tchi_web.app.viewer import SessionViewer

__all__ = ["PAPER_POSE_LENGTHS", "History", "TchiApp"]

PAPER_POSE_LENGTHS = (0.4, 0.6, 1.0)
"""The paper's example pose: cable lengths, m (eq. 4 gives P = (-0.525, 0.2747, -0.0944) m)."""
PAPER_FORCES = ((0.1, 1.0, 0.2), (-0.5, -1.0, -0.5), (-0.3, -0.9, -0.2))
"""The paper's Examples 1-3: desired forces, N."""
HISTORY_S = 5.0
"""The live plots show the last this many seconds."""
READOUT_HZ = 5.0
PLOT_HZ = 2.0
WORKSPACE_GRID = 120
"""Points per side of a workspace slice."""
WORKSPACE_MARGIN_M = 0.1
"""A workspace slice reaches this far past the base triangle, m."""


@dataclass(frozen=True)
class History:
    """The recent displayed states, oldest first: times (N,) s (monotonic), positions (N, 3) m,
    rendered forces (N, 3) N and tensions (N, 3) N."""

    t: np.ndarray
    position: np.ndarray
    rendered: np.ndarray
    tensions: np.ndarray


class TchiApp:
    """The app: scene, device, servo loop, viser server, roles, GUI panels and publisher.

    Args:
        scene_path: scene file.
        device: device URI (see `tchi_web.devices.registry`); by default the simulated
            fingertip, running the scripted palpation session on a scene with the back.
        host, port: where to serve (127.0.0.1 unless told otherwise).
        instructor_token: the token that unlocks the instructor role (random if None).
        update_hz: scene updates per second sent to browsers.
        mode: servo control mode.
        panels: the GUI panel classes of every browser, top to bottom.
        store: a training results store: the app then runs palpation training (`Trainer`;
            give ``panels=TRAINING_PANELS`` for the training page), its practice's adaptive
            ``method`` ("staircase" or "quest").
        record: record the session from the start into ``recordings`` (default
            `recordings_dir`); the instructor can stop and restart it.
    """

    def __init__(
        self,
        scene_path: str | Path,
        *,
        device: str | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        instructor_token: str | None = None,
        update_hz: float = 40.0,
        mode: Mode = "force",
        panels: Sequence[type[Panel]] = DEFAULT_PANELS,
        store: Store | None = None,
        method: Method = "staircase",
        record: bool = True,
        recordings: str | Path | None = None,
    ):
        self.scene: Scene = load_scene(scene_path)
        self.recordings = Path(recordings) if recordings is not None else recordings_dir()
        self.recording: Path | None = None  # the file being recorded
        self.viewer: SessionViewer | None = None  # started by the Sessions panel
        self._record_at_start = record
        self.token = instructor_token or secrets.token_urlsafe(9)
        self.update_hz = update_hz
        if device is None:  # live from the start: the simulated student palpates the back
            device = "sim?script=palpate" if self.scene.anatomy is not None else "sim"
        uri = parse_device_uri(device)
        self.device = device
        self.simulated = uri.scheme == "sim"
        self.script = uri.options.get("script", "hold") if self.simulated else None
        self.loop_mode: Mode = mode
        self.loop = LoopProcess(
            self.scene.path or scene_path,
            device,
            mode=mode,
            start=self.scene.start,
            objects=[o.name for o in self.scene.objects],
        )
        self.lock = threading.RLock()  # guards the shared state below and the 3D scene
        demo = self.scene.demo_force
        self.force_source: Literal["contact", "typed"] = "typed" if demo is not None else "contact"
        self.typed_force = np.zeros(3) if demo is None else np.asarray(demo, dtype=float)
        self.show_force_set = demo is not None  # shown for the paper's demos; a toggle else
        self.last_verdict: tuple[float, str] | None = None  # (monotonic s, the read-out)
        self.hand_held = False  # an instructor holds the simulated hand at a point
        self.workspace_legend = ""
        self.tour_step = 0  # the paper example shown by the tour (0: the scene's own)
        self._own = self._settings()
        self.instructors: set[int] = set()
        self._history: deque = deque(maxlen=int(HISTORY_S * update_hz))
        self.display: Display | None = None
        self.published = 0
        self.panel_classes = tuple(panels)
        self.panels: dict[int, list[Panel]] = {}
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(titlebar_content=None, control_width="large")
        self.view = SceneView(
            self.server, self.scene, draggable=self.simulated, show_force_set=self.show_force_set
        )
        if self.view.target is not None:
            self.view.target.on_update(self._target_moved)
        self.trainer = None if store is None else Trainer(self, store, method=method)
        self.server.on_client_connect(self._client_connected)
        self.server.on_client_disconnect(self._client_left)
        self._workers = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tchi-workspace")
        self._stop = threading.Event()
        self._publisher = threading.Thread(
            target=self._publish_forever, name="tchi-publish", daemon=True
        )
        self._last_faults = ""
        self._errors: set[str] = set()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def start(self) -> None:
        """Start the servo loop and the scene publisher; a device that cannot be opened
        stops the server too and raises `DeviceError`."""
        try:
            self.loop.start()
        except Exception:  # whatever stopped the loop, do not leave the server running
            self.server.stop()
            raise
        if self._record_at_start:
            try:
                self.start_recording()
            except TchiError as exc:  # serve on, unrecorded, and say why
                print(f"tchi-web: not recording: {exc}", file=sys.stderr)
        self._publisher.start()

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
        meta = scene_meta(
            self.scene, device=self.device, mode=self.loop_mode, rate_hz=1.0 / self.loop.period
        )
        with self.lock:
            self.loop.send(Record(str(path), meta))
            self.recording = path
        self.sync_widgets()
        return path

    def stop_recording(self) -> None:
        """End the recording under way (the file is complete once the loop has taken it)."""
        with self.lock:
            if self.recording is not None:
                self.loop.send(Record(None))
                self.recording = None
        self.sync_widgets()

    def open_in_viewer(self, path: str | Path) -> str:
        """Open a recording in the session viewer (started on first use, on the next free
        port after the app's); returns the viewer's address."""
        from tchi_web.app.viewer import SessionViewer

        with self.lock:
            if self.viewer is None:
                host = self.server.get_host()
                self.viewer = SessionViewer(
                    [path],
                    recordings=self.recordings,
                    host=host,
                    port=self.server.get_port() + 1,
                    instructor_token=self.token,
                )
            else:
                self.viewer.open(path)
            return self.viewer.url

    def note(self, kind: str, text: str, **fields: Any) -> None:
        """Add a note to the recording under way at the loop's current time (see
        `tchi_web.devices.recording.add_note`)."""
        state = self.loop.state
        if self.recording is not None and state is not None:
            add_note(self.recording, state.step.t, kind, text, **fields)

    def stop(self) -> None:
        """Cables to t_min (the loop's last command), then stop serving."""
        self._stop.set()
        self.loop.stop()
        self._publisher.join(2.0)
        self._workers.shutdown(wait=True, cancel_futures=True)
        if self.viewer is not None:
            self.viewer.stop()
        self.server.stop()

    # ----------------------------------------------------------------- state
    def set_geometry(self, lx: float, lz: float) -> None:
        """New base lengths, m: the model, the simulated device and the drawing follow."""
        g = Geometry(lx=lx, lz=lz)
        with self.lock:
            self.scene.geometry = g
            self.loop.send(SetGeometry(g))
            self.view.set_geometry(g)

    def set_limits(self, t_min: float, t_max: float, pulley_radius_m: float) -> None:
        """New tension limits (N) and pulley radius (m); t_max is capped by the motors."""
        hw = replace(self.scene.hardware, pulley_radius_m=pulley_radius_m)
        limits = TensionLimits(t_min=t_min, t_max=min(t_max, hw.t_max))
        with self.lock:
            self.scene.hardware, self.scene.limits = hw, limits
            self.loop.send(SetLimits(limits, hw))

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

    def set_fingertip(self, position: VecLike) -> None:
        """Where the simulated user's hand takes the finger, m."""
        self.hand_held = True
        self.loop.set_target(position)
        if self.view.target is not None:
            self.view.target.position = (float(position[0]), float(position[1]), float(position[2]))

    def resume_script(self) -> None:
        """Give the simulated hand back to its script after a drag."""
        self.hand_held = False
        self.loop.release_hand()

    def set_arrow_scale(self, m_per_n: float) -> None:
        """Draw forces ``m_per_n`` metres per newton in every browser."""
        with self.lock:
            self.view.set_arrow_scale(m_per_n)
        self.sync_widgets()

    def back_to_the_scene(self) -> None:
        """Undo the tour: the scene's own base, limits, hardware, strategy and forces, the hand
        given back to its script (or the finger put back at the start), the default view."""
        geometry, limits, hardware, strategy, source, typed, force_set = self._own
        with self.lock:
            self.scene.geometry, self.scene.strategy = geometry, strategy
            self.scene.hardware, self.scene.limits = hardware, limits
            self.force_source, self.typed_force, self.show_force_set = (
                source,
                typed.copy(),
                force_set,
            )
            self.view.set_geometry(geometry)
            self.view.show_force_set(force_set)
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
        if self.view.target is not None:
            self.view.target.position = start
        self.sync_widgets()
        self.look_everywhere(self.view.default_view)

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

    def look_everywhere(self, view: View) -> None:
        """Frame every browser's camera on a preset view (the tour does, for the class)."""
        for panel in self._all_panels():
            if isinstance(panel, ViewPanel):
                panel.look(view)

    def set_force(
        self,
        *,
        source: Literal["contact", "typed"],
        typed: VecLike,
        strategy: Strategy,
        show_force_set: bool,
        notify: viser.ClientHandle | None = None,
    ) -> None:
        """The force panel's settings; a typed infeasible force is explained to ``notify``."""
        with self.lock:
            self.force_source = source
            self.typed_force = np.array(typed, dtype=float)
            if strategy != self.scene.strategy:
                self.scene.strategy = strategy
                self.loop.send(SetStrategy(strategy))
            self.show_force_set = bool(show_force_set)
            self.view.show_force_set(self.show_force_set)
            d = self._compute_display()
        self.sync_widgets()
        check = d.check
        if notify is not None and source == "typed" and check is not None and not check.feasible:
            notify.add_notification(
                "Infeasible force", check.reason, color="yellow", auto_close_seconds=5.0
            )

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
        self.sync_widgets()
        self.look_everywhere("Device")

    def compute_workspace(
        self,
        direction: np.ndarray,
        y: float,
        quantity: str,
        progress: Callable[[float], None],
        done: Callable[[str], None],
    ) -> None:
        """Draw a workspace slice at ``y`` (m) as ``/tchi/workspace``, on a worker thread.

        ``progress`` gets the fraction done; ``done`` gets a one-line summary.
        """
        with self.lock:
            g, limits = self.scene.geometry, self.scene.limits

        def work() -> None:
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
            with self.lock:
                self.server.scene.add_point_cloud(
                    "/tchi/workspace", points, colours, point_size=0.008
                )
                d = direction / np.linalg.norm(direction)
                where = f"at y = {y:g} m for a force along ({d[0]:+.2f}, {d[1]:+.2f}, {d[2]:+.2f})"
                if quantity == "feasible":
                    self.workspace_legend = (
                        f"Slice {where}: **red** where some force along it can be rendered "
                        "within the limits, **blue** where none can."
                    )
                else:
                    unit = {
                        "largest force": " N",
                        "inscribed radius": " N",
                        "condition number": " (log10)",
                    }[quantity]
                    self.workspace_legend = (
                        f"Slice {where}: {quantity} from **blue** {lo:.3g}{unit} to **red** "
                        f"{hi:.3g}{unit}."
                    )
            self.sync_widgets()
            done(f"{quantity} at y = {y:g} m: from {lo:.3g} to {hi:.3g}")

        self._workers.submit(self._guarded, work)

    def clear_workspace(self) -> None:
        """Remove the workspace slice and its legend."""
        with self.lock:
            self.server.scene.remove_by_name("/tchi/workspace")
            self.workspace_legend = ""
        self.sync_widgets()

    def _guarded(self, work: Callable[[], None]) -> None:
        """Run background work; an error is printed once, and the app keeps serving."""
        try:
            work()
        except Exception as exc:  # a bug in one frame or job must not stop the server
            key = f"{type(exc).__name__}: {exc}"
            if key not in self._errors:
                self._errors.add(key)
                traceback.print_exc(file=sys.stderr)

    def _compute_display(self) -> Display:
        st = self.loop.state
        scene = self.scene
        step = None if st is None else st.step
        p = np.asarray(step.position if step is not None else scene.start, dtype=float)
        g, limits = scene.geometry, scene.limits
        if self.force_source == "typed":
            desired = self.typed_force.copy()
            try:
                mapped = map_force(g, p, desired, limits, scene.strategy)
                rendered, tensions = mapped.force, mapped.tensions
            except TchiError:  # on the base plane
                rendered, tensions = np.zeros(3), np.full(3, limits.t_min)
        elif step is not None:
            desired, rendered = np.asarray(step.desired), np.asarray(step.rendered)
            tensions = np.asarray(step.tensions)
        else:
            desired, rendered, tensions = np.zeros(3), np.zeros(3), np.full(3, limits.t_min)
        try:
            check = check_force(g, p, desired, limits)
            force_set = available_force_set(g, p, limits) if self.show_force_set else None
        except TchiError:  # on the base plane
            check, force_set = None, None
        return Display(p, desired, rendered, tensions, check, force_set)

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

    def _publish_forever(self) -> None:
        period = 1.0 / self.update_hz
        next_time = time.monotonic()
        k = 0
        while not self._stop.is_set():
            self._guarded(lambda k=k: self._publish_once(k))
            k += 1
            next_time += period
            delay = next_time - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_time = time.monotonic()

    def _publish_once(self, k: int) -> None:
        with self.lock:
            d = self._compute_display()
            with self.server.atomic():
                self.view.update(d)
            self.display = d
            self.published += 1
            state = self.loop.state
            if self.trainer is not None and state is not None:
                self.trainer.tick(state.step)
            self._history.append(
                (time.monotonic(), d.position.copy(), d.rendered.copy(), d.tensions.copy())
            )
        if k % max(1, round(self.update_hz / READOUT_HZ)) == 0:
            frame = Frame(self, d)
            for panel in self._all_panels():
                panel.update(frame)
        if k % max(1, round(self.update_hz / PLOT_HZ)) == 0:
            history = self.history
            for panel in self._all_panels():
                panel.plot(history)
        self._check_faults()

    def _check_faults(self) -> None:
        """A notification to every page when the device faults, and when the loop has
        recovered from it (ENABLE, then the force ramps in again)."""
        stats = self.loop.stats
        faults = ", ".join(stats.faults) + (" link lost" if stats.link_lost else "")
        note = None
        if faults and faults != self._last_faults:
            note = ("Device fault", f"{faults}: cables at t_min", "red")
        elif not faults and self._last_faults and not stats.link_lost:
            note = (
                "Device recovered",
                f"the force ramps in again (recovery {stats.recoveries} of this session)",
                "green",
            )
        if note is not None:
            for client in list(self.server.get_clients().values()):
                client.add_notification(note[0], note[1], color=note[2], auto_close_seconds=8.0)
        self._last_faults = faults

    # ------------------------------------------------------------------ roles
    def _all_panels(self) -> list[Panel]:
        with self.lock:
            return [panel for panels in self.panels.values() for panel in panels]

    def _client_connected(self, client: viser.ClientHandle) -> None:
        panels = [cls(self, client) for cls in self.panel_classes]
        for panel in panels:
            panel.build()
        with self.lock:
            self.panels[client.client_id] = panels

    def _client_left(self, client: viser.ClientHandle) -> None:
        with self.lock:
            self.panels.pop(client.client_id, None)
            self.instructors.discard(client.client_id)
        if self.trainer is not None and self.trainer.is_student(client):
            self.trainer.stop()  # nobody is left to answer: score what was answered

    def is_instructor(self, client: viser.ClientHandle | None) -> bool:
        """Whether ``client`` has unlocked the instructor role."""
        with self.lock:
            return client is not None and client.client_id in self.instructors

    def grant_instructor(self, client: viser.ClientHandle) -> None:
        """Unlock the instructor role for ``client`` (its token was right)."""
        with self.lock:
            self.instructors.add(client.client_id)
            panels = list(self.panels.get(client.client_id, ()))
        for panel in panels:
            panel.set_instructor(True)
        client.add_notification(
            "Instructor", "Controls unlocked.", color="green", auto_close_seconds=3.0
        )

    def refuse(self, event: viser.GuiEvent) -> bool:
        """True (and put the widgets back) when the edit is not an instructor's."""
        if event.client is None:  # our own synchronisation of a widget
            return True
        if self.is_instructor(event.client):
            return False
        event.client.add_notification(
            "Viewer",
            "Unlock the instructor role to change this.",
            color="yellow",
            auto_close_seconds=3.0,
        )
        self.sync_widgets()
        return True

    def sync_widgets(self) -> None:
        """Every browser's widgets show the shared state."""
        for panel in self._all_panels():
            panel.sync()

    def _target_moved(self, event: Any) -> None:
        """The simulated user's hand dragged in a page: instructors only."""
        if event.client is None:
            return
        trainer = self.trainer
        student = trainer is not None and trainer.is_student(event.client)
        if not (self.is_instructor(event.client) or student):
            event.client.add_notification(
                "Viewer",
                "Unlock the instructor role to move the fingertip.",
                color="yellow",
                auto_close_seconds=3.0,
            )
            event.target.position = tuple(self.loop.target)  # put the gizmo back
            return
        self.hand_held = True
        self.loop.set_target(event.target.position)
