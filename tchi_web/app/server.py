"""The tchi-web browser app: a viser server over a station.

`TchiApp` wires three things: the `Station` (`tchi_web.app.station`: the state, its changes
and the servo loop, 1 kHz in a process of its own), a viser server with its 3D scene
(`SceneView`), and each browser's GUI panels. A publisher thread draws the loop's latest state
into the shared 3D scene at ``update_hz`` (40 Hz, so that browsers get over 30 distinct updates
a second); a station change redraws what it touches and puts every browser's widgets in step.
Nothing here touches the loop's timing or shares its GIL.

Every browser gets its own GUI. Changing anything needs the instructor role, unlocked by typing
the token printed at start (or given with ``--instructor-token``); other browsers are viewers,
whose controls are disabled, and whose edits (if forced) are undone with a notification.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from tchi_web.app.panels import DEFAULT_PANELS, Panel, Readout, ViewPanel
from tchi_web.app.station import HISTORY_S, Change, Station
from tchi_web.app.training import Trainer
from tchi_web.app.view import Lighting, SceneView, View, check_lighting
from tchi_web.core import VecLike
from tchi_web.design.report import margin_rgb
from tchi_web.devices import Mode, Retention
from tchi_web.devices.recording import DEFAULT_RETENTION
from tchi_web.training.adaptive import Method
from tchi_web.training.store import Store

if TYPE_CHECKING:
    from tchi_web.app.viewer import RecordingViewer

__all__ = ["TchiApp"]

READOUT_HZ = 5.0
HELD_OFF_NOTE_S = 0.25
"""A force held off by the ramp-in this long (s) is said in every browser and noted."""
PLOT_HZ = 2.0
FAREWELL_S = 0.3
"""How long a last notification (a lost device) is given to reach the pages before the server
closes their connections, s."""
RETENTION_CHECK_S = 10.0
"""The recordings folder is held to the retention this often, s (`Station.check_retention`)."""


@dataclass
class _FaultWatch:
    """What the pages were last told of one device: its faults, its held-off time (s) and
    whether a hold is under way."""

    faults: str = ""
    held_off_s: float = 0.0
    holding: bool = False


class TchiApp:
    """The app: a `Station`, a viser server, its 3D scene, every browser's panels and the
    publisher.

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
        retention: how much of ``recordings`` is kept (`Retention`; None keeps all).
        lighting: how the 3D view is lit (`Lighting`: "plain" for computers without a GPU).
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
        retention: Retention | None = DEFAULT_RETENTION,
        lighting: Lighting = "image",
    ):
        check_lighting(lighting)  # before anything starts
        self.station = Station(
            scene_path,
            device=device,
            mode=mode,
            instructor_token=instructor_token,
            record=record,
            recordings=recordings,
            retention=retention,
            history_rows=int(HISTORY_S * update_hz),
        )
        self.update_hz = update_hz
        self.lighting: Lighting = lighting
        self.viewer: RecordingViewer | None = None  # started by the Sessions panel
        self.published = 0
        self.panel_classes = tuple(panels)
        self.panels: dict[int, list[Panel]] = {}
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(titlebar_content=None, control_width="large")
        st = self.station
        self.fingers = st.fingers
        """Every device's station, the lead's (`station`) first: one on most scenes."""
        several = len(self.fingers) > 1
        self.view = SceneView(
            self.server,
            st.world if several else st.scene,
            draggable=st.simulated,
            show_force_set=st.show_force_set,
            lighting=lighting,
            devices=[f.scene for f in self.fingers] if several else None,
        )
        for finger, nodes in zip(self.fingers, self.view.devices, strict=True):
            if nodes.target is not None:
                nodes.target.on_update(lambda event, f=finger: self._target_moved(event, f))
        for k, finger in enumerate(self.fingers[1:], start=1):
            finger.subscribe(lambda change, k=k: self._finger_changed(k, change))
        self.trainer = None if store is None else Trainer(self, store, method=method)
        st.subscribe(self._changed)
        self.server.on_client_connect(self._client_connected)
        self.server.on_client_disconnect(self._client_left)
        self._workers = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tchi-workspace")
        self._stop = threading.Event()
        self._publisher = threading.Thread(
            target=self._publish_forever, name="tchi-publish", daemon=True
        )
        self._watch = [_FaultWatch() for _ in self.fingers]  # what each device last told
        self._too_close = False  # the devices' cables closer than the scene's clearance
        self._retained_at = time.monotonic()  # when the retention was last checked, s
        self._errors: set[str] = set()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    @property
    def lock(self) -> threading.RLock:
        """The station's lock: it also guards the 3D scene."""
        return self.station.lock

    def start(self, *, cancelled: Callable[[], bool] | None = None) -> None:
        """Start the servo loop and the scene publisher; a device that cannot be opened
        stops the server too and raises `DeviceError`. ``cancelled`` (a signal came) ends a
        start under way (`Station.start`)."""
        try:
            unrecorded = self.station.start(cancelled=cancelled)
        except Exception:  # whatever stopped the loop, do not leave the server running
            self.server.stop()
            raise
        if unrecorded:
            print(f"tchi-web: not recording: {unrecorded}", file=sys.stderr)
        self._publisher.start()

    def stop(self, *, farewell: tuple[str, str] | None = None) -> None:
        """Cables to t_min (the loop's last command), then stop serving; ``farewell`` (a
        title and a line) is said in every browser first, and given `FAREWELL_S` to arrive.

        A widget that a thread still updates while the pages' connections close is not worth
        a warning on stderr (a CLI's one line): viser's notice of an update nobody receives is
        silenced."""
        if farewell is not None:
            self.notify_all(*farewell)
            self.server.flush()
            for client in list(self.server.get_clients().values()):
                client.flush()
            time.sleep(FAREWELL_S)
        warnings.filterwarnings("ignore", message=r"Queued a \w+ on a closed connection")
        self._stop.set()
        self.station.stop()
        if self._publisher.is_alive():  # an app stopped before it started has none
            self._publisher.join(2.0)
        self._workers.shutdown(wait=True, cancel_futures=True)
        if self.viewer is not None:
            self.viewer.stop()
        self.server.stop()

    def open_in_viewer(self, path: str | Path) -> str:
        """Open a recording in the recording viewer (started on first use, on the next free
        port after the app's); returns the viewer's address."""
        from tchi_web.app.viewer import RecordingViewer

        with self.lock:
            if self.viewer is None:
                self.viewer = RecordingViewer(
                    [path],
                    recordings=self.station.recordings,
                    host=self.server.get_host(),
                    port=self.server.get_port() + 1,
                    instructor_token=self.station.token,
                    lighting=self.lighting,
                )
            else:
                self.viewer.open(path)
            return self.viewer.url

    # ----------------------------------------------------------- station changes
    def _changed(self, change: Change) -> None:
        """Redraw what a station change touches; put every browser's widgets in step (not
        once the app stops: the pages' connections are closing, nothing would arrive)."""
        if self._stop.is_set():
            return
        st = self.station
        if change in ("geometry", "settings") and st.show_design_margin:
            self._draw_design_margin()
        if change == "geometry":
            with self.lock:
                self.view.set_geometry(st.scene.geometry)
        elif change == "force_set":
            with self.lock:
                self.view.show_force_set(st.show_force_set)
        elif change == "tour":
            if self.view.target is not None:  # the hand's gizmo where the tour put the hand
                self.view.target.position = st.loop.target
            self.look_everywhere(self.view.default_view if st.tour_step == 0 else "Device")
        else:
            self.sync_widgets()

    def _finger_changed(self, k: int, change: Change) -> None:
        """A change of another device's station: its own nodes, and the widgets."""
        if self._stop.is_set():
            return
        finger, nodes = self.fingers[k], self.view.devices[k]
        with self.lock:
            if change == "geometry":
                nodes.set_geometry(finger.scene.geometry)
            elif change == "force_set":
                nodes.show_force_set(finger.show_force_set)
        if change == "settings":
            self.sync_widgets()

    def set_fingertip(self, position: VecLike, station: Station | None = None) -> None:
        """Where the simulated user's hand takes a finger (the first device's unless
        ``station`` says), m (its gizmo follows)."""
        station = station or self.station
        station.set_fingertip(position)
        target = self.view.devices[self.fingers.index(station)].target
        if target is not None:
            target.position = (float(position[0]), float(position[1]), float(position[2]))

    def set_arrow_scale(self, m_per_n: float) -> None:
        """Draw forces ``m_per_n`` metres per newton in every browser."""
        with self.lock:
            self.view.set_arrow_scale(m_per_n)
        self.sync_widgets()

    def look_everywhere(self, view: View) -> None:
        """Frame every browser's camera on a preset view (the tour does, for the class)."""
        for panel in self._all_panels():
            if isinstance(panel, ViewPanel):
                panel.look(view)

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

        def work() -> None:
            piece = self.station.workspace_slice(direction, y, quantity, progress)
            with self.lock:
                self.server.scene.add_point_cloud(
                    "/tchi/workspace", piece.points, piece.colours, point_size=0.008
                )
            done(piece.summary)

        self._workers.submit(self._guarded, work)

    def show_design_margin(self, show: bool) -> None:
        """Colour the back's skin by the design study's margin (``/design/margin``, a point
        per skin triangle), in every browser; redrawn when the device's settings change."""
        self.station.show_design_margin = show
        self._draw_design_margin()

    def _draw_design_margin(self) -> None:
        fig = self.station.design_study() if self.station.show_design_margin else None
        with self.lock:
            if fig is None:
                self.server.scene.remove_by_name("/design/margin")
                return
            normals = fig.task.forces / np.linalg.norm(fig.task.forces, axis=1, keepdims=True)
            colours, _ = margin_rgb(fig.margin_n)
            self.server.scene.add_point_cloud(  # just off the skin, towards the base
                "/design/margin", fig.task.points + 0.002 * normals, colours, point_size=0.004
            )

    def clear_workspace(self) -> None:
        """Remove the workspace slice and its legend."""
        with self.lock:
            self.server.scene.remove_by_name("/tchi/workspace")
        self.station.clear_workspace_legend()

    def _guarded(self, work: Callable[[], None]) -> None:
        """Run background work; an error is printed once, and the app keeps serving."""
        try:
            work()
        except Exception as exc:  # a bug in one frame or job must not stop the server
            key = f"{type(exc).__name__}: {exc}"
            if key not in self._errors:
                self._errors.add(key)
                traceback.print_exc(file=sys.stderr)

    # ----------------------------------------------------------- publisher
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
        st = self.station
        with self.lock:
            shown = [finger.compute_display() for finger in self.fingers]
            with self.server.atomic():
                for device, d in enumerate(shown):
                    self.view.update(d, device)
            for finger, d in zip(self.fingers, shown, strict=True):
                finger.shown(d)
            self.published += 1
            state = st.loop.state
            if self.trainer is not None and state is not None:
                self.trainer.tick(state.step)
        if k % max(1, round(self.update_hz / READOUT_HZ)) == 0:
            readouts = {
                id(f): Readout(f, d, self.fingers) for f, d in zip(self.fingers, shown, strict=True)
            }
            for panel in self._all_panels():
                panel.update(readouts[id(panel.station)])
        if k % max(1, round(self.update_hz / PLOT_HZ)) == 0:
            histories = {id(f): f.history for f in self.fingers}
            for panel in self._all_panels():
                panel.plot(histories[id(panel.station)])
        for finger, watch in zip(self.fingers, self._watch, strict=True):
            self._check_faults(finger, watch)
        self._check_clearance()
        self._check_recording()

    def _check_clearance(self) -> None:
        """With several devices: when their cables come closer than the scene's clearance, a
        notification in every page and a note in the recording, once per approach."""
        if len(self.fingers) < 2 or self._stop.is_set():
            return
        d = self.station.loop.clearance_m
        asked = self.station.world.clearance_m
        close = bool(np.isfinite(d) and d < asked)
        if close and not self._too_close:
            names = " and ".join(f.name for f in self.fingers)
            text = f"the cables of {names} are {1e3 * d:.1f} mm apart ({1e3 * asked:g} mm asked)"
            self.notify_all("Cables too close", text, "yellow")
            self.station.note("too close", text)
        self._too_close = close

    def _check_faults(self, finger: Station, watch: _FaultWatch) -> None:
        """A notification to every page when a device faults, and when the loop has
        recovered from it (ENABLE, then the force ramps in again); with several devices the
        title names the device."""
        if self._stop.is_set():  # the app stops the loop itself: nothing to tell
            return
        stats = finger.loop.stats
        faults = ", ".join(stats.faults) + (" link lost" if stats.link_lost else "")
        whose = f" ({finger.name})" if len(self.fingers) > 1 else ""
        note = None
        if faults and faults != watch.faults:
            note = (f"Device fault{whose}", f"{faults}: cables at t_min", "red")
        elif not faults and watch.faults and not stats.link_lost:
            note = (
                f"Device recovered{whose}",
                f"the force ramps in again (recovery {stats.recoveries} of this session)",
                "green",
            )
        if stats.link_lost and faults != watch.faults:
            if finger is not self.station:  # the first device's watch says it, once
                watch.faults = faults
                return
            note = ("Device stopped", f"{stats.message}: cables at t_min", "red")
        if note is not None:
            self.notify_all(*note)
        watch.faults = faults
        held = stats.held_off_s
        state = finger.loop.state
        holding = held > watch.held_off_s and state is not None and state.gain == 0.0
        if holding and not watch.holding and held >= HELD_OFF_NOTE_S:
            self.notify_all(f"Force held off{whose}", stats.held_off, "yellow")
            self.station.note(
                "held off", f"{finger.name}: {stats.held_off}" if whose else stats.held_off
            )
        watch.holding = holding and (watch.holding or held >= HELD_OFF_NOTE_S)
        watch.held_off_s = held

    def _check_recording(self) -> None:
        """The recording's failure and the retention, said in every page."""
        if self._stop.is_set():
            return
        failed = self.station.check_recording()
        if not failed and time.monotonic() - self._retained_at >= RETENTION_CHECK_S:
            self._retained_at = time.monotonic()
            failed = self.station.check_retention()
        if failed:
            self.notify_all("Recording stopped", f"{failed}; the servo loop runs on")

    def notify_all(self, title: str, body: str, colour: str = "red") -> None:
        """A notification in every browser."""
        for client in list(self.server.get_clients().values()):
            client.add_notification(title, body, color=colour, auto_close_seconds=8.0)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ roles
    def _all_panels(self) -> list[Panel]:
        with self.lock:
            return [panel for panels in self.panels.values() for panel in panels]

    def _client_connected(self, client: viser.ClientHandle) -> None:
        several = len(self.fingers) > 1
        panels = [
            panel
            for cls in self.panel_classes
            for panel in (
                [cls(self, client, finger) for finger in self.fingers]
                if cls.per_device and several
                else [cls(self, client)]
            )
        ]
        for panel in panels:
            panel.build()
        with self.lock:
            self.panels[client.client_id] = panels

    def _client_left(self, client: viser.ClientHandle) -> None:
        with self.lock:
            self.panels.pop(client.client_id, None)
        self.station.forget(client.client_id)
        if self.trainer is not None and self.trainer.is_student(client):
            self.trainer.stop()  # nobody is left to answer: score what was answered

    def is_instructor(self, client: viser.ClientHandle | None) -> bool:
        """Whether ``client`` has unlocked the instructor role."""
        return client is not None and self.station.is_instructor(client.client_id)

    def unlock(self, client: viser.ClientHandle, token: str) -> bool:
        """Unlock the instructor role for ``client`` if its token is right."""
        if not self.station.unlock(client.client_id, token):
            return False
        with self.lock:
            panels = list(self.panels.get(client.client_id, ()))
        for panel in panels:
            panel.set_instructor(True)
        client.add_notification(
            "Instructor", "Controls unlocked.", color="green", auto_close_seconds=3.0
        )
        return True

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

    def _target_moved(self, event: Any, finger: Station | None = None) -> None:
        """A simulated user's hand dragged in a page: instructors (or the student) only."""
        finger = finger or self.station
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
            event.target.position = tuple(finger.loop.target)  # put the gizmo back
            return
        finger.set_fingertip(event.target.position)
