"""The tchi-web browser app: a viser server over a station.

`TchiApp` wires three things: the `Station` (`tchi_web.app.station`: the state, its changes
and the servo loop, 1 kHz in a process of its own), a viser server with its 3D scene
(`SceneView`), and each browser's GUI panels (`Browser`: the device it picked, its panels). A
publisher thread draws every device's latest state into the shared 3D scene at ``update_hz``
(40 Hz, so that browsers get over 30 distinct updates a second); a station change redraws what
it touches and puts every browser's widgets in step, through one dispatcher (`_changed`).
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
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import viser

from tchi_web.app.exam import Examiner
from tchi_web.app.follow import Follower
from tchi_web.app.panels import DEFAULT_PANELS, Browser, Panel, Readout, ViewPanel
from tchi_web.app.station import HISTORY_S, Change, DeviceState, Station
from tchi_web.app.training import Trainer
from tchi_web.app.view import (
    Lighting,
    SceneView,
    View,
    check_lighting,
    slice_colours,
    slice_legend,
)
from tchi_web.core import VecLike
from tchi_web.design.report import margin_rgb
from tchi_web.devices import Mode, Retention
from tchi_web.devices.recording import DEFAULT_RETENTION
from tchi_web.devices.servo import fault_names
from tchi_web.training.adaptive import Method
from tchi_web.training.cases import Case
from tchi_web.training.course import COURSE, Course, load_course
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
class _Told:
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
        device: each device's URI (the scene's device name -> URI) or one for every device
            (see `tchi_web.devices.registry`); by default the simulated fingertip, running the
            scripted palpation session on a scene with the back.
        host, port: where to serve (127.0.0.1 unless told otherwise).
        instructor_token: the token that unlocks the instructor role (random if None).
        update_hz: scene updates per second sent to browsers.
        mode: servo control mode.
        panels: the GUI panel classes of every browser, top to bottom.
        store: a training results store: the app then runs palpation training (`Trainer`;
            give ``panels=TRAINING_PANELS`` for the training page), its practice's adaptive
            ``method`` ("staircase" or "quest"), and the diagnostic exam (`Examiner`) on the
            ``course``'s cases (default the bundled course) and ``case``.
        record: record the session from the start into ``recordings`` (default
            `recordings_dir`); the instructor can stop and restart it.
        retention: how much of ``recordings`` is kept (`Retention`; None keeps all).
        lighting: how the 3D view is lit (`Lighting`: "plain" for computers without a GPU).
        rate_hz: the servo loop's rate, Hz.
    """

    def __init__(
        self,
        scene_path: str | Path,
        *,
        device: str | Mapping[str, str] | None = None,
        host: str = "127.0.0.1",
        port: int = 8080,
        instructor_token: str | None = None,
        update_hz: float = 40.0,
        mode: Mode = "force",
        rate_hz: float = 1000.0,
        panels: Sequence[type[Panel]] = DEFAULT_PANELS,
        store: Store | None = None,
        method: Method = "staircase",
        course: Course | None = None,
        case: Case | None = None,
        record: bool = True,
        recordings: str | Path | None = None,
        retention: Retention | None = DEFAULT_RETENTION,
        lighting: Lighting = "image",
    ):
        check_lighting(lighting)  # before anything starts
        self.station = Station(
            scene_path,
            devices=device,
            mode=mode,
            rate_hz=rate_hz,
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
        self.browsers: dict[int, Browser] = {}
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(titlebar_content=None, control_width="large")
        st = self.station
        self.view = SceneView(
            self.server,
            st.scene,
            draggable=[d.simulated for d in st.devices],
            show_force_set=[d.show_force_set for d in st.devices],
            lighting=lighting,
        )
        for state, nodes in zip(st.devices, self.view.devices, strict=True):
            if nodes.target is not None:
                nodes.target.on_update(lambda event, d=state: self._target_moved(event, d))
        self.overlays = Overlays(self)
        self.trainer: Trainer | None = None
        self.examiner: Examiner | None = None
        self.follower: Follower | None = None
        if store is not None:  # the training page: the compliance task, the exam, following
            course = course or load_course(COURSE)
            self.trainer = Trainer(self, store, method=method, course=course)
            self.examiner = Examiner(self, store, course, case)
            self.follower = Follower(self, store)
        st.subscribe(self._changed)
        self.server.on_client_connect(self._client_connected)
        self.server.on_client_disconnect(self._client_left)
        self._workers = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tchi-workspace")
        self._stop = threading.Event()
        self._publisher = threading.Thread(
            target=self._publish_forever, name="tchi-publish", daemon=True
        )
        self.notices = Notices(self)
        self._errors: set[str] = set()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    @property
    def stopping(self) -> bool:
        """Whether the app is stopping (the pages' connections close: nothing is told)."""
        return self._stop.is_set()

    @property
    def lock(self) -> threading.RLock:
        """The station's lock: it also guards the 3D scene."""
        return self.station.lock

    @property
    def panels(self) -> dict[int, list[Panel]]:
        """Every browser's panels, by client id."""
        with self.lock:
            return {cid: list(b.panels) for cid, b in self.browsers.items()}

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
    def _changed(self, change: Change, k: int | None) -> None:
        """The one dispatcher of the station's changes: redraw what a change of device ``k``
        (None: the station's own) touches, and put every browser's widgets in step (not once
        the app stops: the pages' connections are closing, nothing would arrive)."""
        if self._stop.is_set():
            return
        st = self.station
        if change == "settings" and k is not None:
            with self.lock:
                self.view.devices[k].set_slot(st.scene.devices[k])
            self.study(k)
        elif change == "force_set" and k is not None:
            with self.lock:
                self.view.devices[k].show_force_set(st.devices[k].show_force_set)
        elif change == "tour" and k is not None:
            target = self.view.devices[k].target
            if target is not None:  # the hand's gizmo where the tour put the hand
                target.position = st.devices[k].target
            self.look_everywhere(self.view.default_view if st.tour.step == 0 else "Device")
            return
        self.sync_widgets()

    def set_fingertip(self, device: int, position: VecLike) -> None:
        """Where the simulated user's hand takes device number ``device``'s finger, m (its
        gizmo follows)."""
        self.station.devices[device].set_fingertip(position)
        target = self.view.devices[device].target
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

    def study(self, k: int) -> None:
        """Compute device number ``k``'s design study of its settings now on the worker (one to
        three seconds: never in the way of the answer reaching every page), then show it in
        every Design panel and the skin's colours."""

        def work() -> None:
            if self.station.devices[k].design_study() is None:
                return
            if self.overlays.margin == k:
                self.overlays.draw_margin()
            self.sync_widgets()

        if self.station.scene.anatomy is not None:
            self.submit(work)

    def submit(self, work: Callable[[], None]) -> None:
        """Run ``work`` on the app's worker thread (`_guarded`)."""
        self._workers.submit(self._guarded, work)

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
        devices = self.station.devices
        with self.lock:
            shown = [device.compute_display() for device in devices]
            with self.server.atomic():
                for i, d in enumerate(shown):
                    self.view.update(i, d)
            for device, d in zip(devices, shown, strict=True):
                device.shown(d)
            self.published += 1
            if self.trainer is not None:
                self.trainer.tick()
            if self.examiner is not None:
                self.examiner.tick()
            if self.follower is not None:
                self.follower.tick()
        if k % max(1, round(self.update_hz / READOUT_HZ)) == 0:
            readouts = [Readout(device, d) for device, d in zip(devices, shown, strict=True)]
            for browser in self._browsers():
                for panel in browser.panels:
                    panel.update(readouts[browser.device])
        if k % max(1, round(self.update_hz / PLOT_HZ)) == 0:
            histories = [device.history for device in devices]
            for browser in self._browsers():
                for panel in browser.panels:
                    panel.plot(histories[browser.device])
        self.notices.check()
        if k % max(1, round(self.update_hz)) == 0:  # once a second, for every browser
            self.station.list_recordings()
            if self.trainer is not None:
                self.trainer.results.refresh()

    def notify_all(self, title: str, body: str, colour: str = "red") -> None:
        """A notification in every browser."""
        for client in list(self.server.get_clients().values()):
            client.add_notification(title, body, color=colour, auto_close_seconds=8.0)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ browsers and roles
    def _browsers(self) -> list[Browser]:
        with self.lock:
            return list(self.browsers.values())

    def _all_panels(self) -> list[Panel]:
        return [panel for browser in self._browsers() for panel in browser.panels]

    def _client_connected(self, client: viser.ClientHandle) -> None:
        browser = Browser(client)
        browser.panels = [cls(self, browser) for cls in self.panel_classes]
        for panel in browser.panels:
            panel.build()
        with self.lock:
            self.browsers[client.client_id] = browser

    def _client_left(self, client: viser.ClientHandle) -> None:
        with self.lock:
            self.browsers.pop(client.client_id, None)
        self.station.forget(client.client_id)
        if self.trainer is not None and self.trainer.is_student(client):
            self.trainer.stop()  # nobody is left to answer: score what was answered
        if self.examiner is not None and self.examiner.is_student(client):
            self.examiner.end(force=True)  # nobody is left to submit: nothing is stored
        if self.follower is not None and self.follower.client_id == client.client_id:
            self.follower.stop()

    def pick(self, browser: Browser, device: int) -> None:
        """``browser``'s panels show device number ``device`` from now on."""
        browser.device = device
        display = self.station.devices[device].display
        for panel in browser.panels:
            panel.sync()
            if display is not None:
                panel.update(Readout(self.station.devices[device], display))

    def is_instructor(self, client: viser.ClientHandle | None) -> bool:
        """Whether ``client`` has unlocked the instructor role."""
        return client is not None and self.station.is_instructor(client.client_id)

    def unlock(self, client: viser.ClientHandle, token: str) -> bool:
        """Unlock the instructor role for ``client`` if its token is right."""
        if not self.station.unlock(client.client_id, token):
            return False
        with self.lock:
            browser = self.browsers.get(client.client_id)
        for panel in browser.panels if browser is not None else ():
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

    def _target_moved(self, event: Any, device: DeviceState) -> None:
        """A simulated user's hand dragged in a page: instructors (or the student) only."""
        if event.client is None:
            return
        trainer, examiner = self.trainer, self.examiner
        student = (trainer is not None and trainer.is_student(event.client)) or (
            examiner is not None and examiner.is_student(event.client)
        )
        if not (self.is_instructor(event.client) or student):
            event.client.add_notification(
                "Viewer",
                "Unlock the instructor role to move the fingertip.",
                color="yellow",
                auto_close_seconds=3.0,
            )
            event.target.position = device.target  # put the gizmo back
            return
        device.set_fingertip(event.target.position)


class Notices:
    """What every page is told as it happens, once each (and noted in the recording where
    it matters): a device's fault and its recovery, the loop's end, a force held off, two
    devices' cables too close, a recording that stopped, the retention's deletions."""

    def __init__(self, app: TchiApp):
        self.app = app
        self.told = [_Told() for _ in app.station.devices]  # what each device last told
        self.too_close = False  # the devices' cables closer than the scene's clearance
        self.retained_at = time.monotonic()  # when the retention was last checked, s

    def check(self) -> None:
        """Tell the pages what changed since the last call (the publisher's every frame)."""
        for device, told in zip(self.app.station.devices, self.told, strict=True):
            self.faults(device, told)
        self.clearance()
        self.recording()

    def clearance(self) -> None:
        """When two devices' cables come closer than the scene's clearance: a notification in
        every page and a note in the recording, once per approach."""
        if self.app.stopping:
            return
        asked = self.app.station.scene.clearance_m
        near = [d.link.clearance_m for d in self.app.station.devices]
        d = min((c for c in near if np.isfinite(c)), default=np.inf)
        close = d < asked
        if close and not self.too_close:
            names = " and ".join(
                x.name for x, c in zip(self.app.station.devices, near, strict=True) if c == d
            )
            text = f"the cables of {names} are {1e3 * d:.1f} mm apart ({1e3 * asked:g} mm asked)"
            self.app.notify_all("Cables too close", text, "yellow")
            self.app.station.note("too close", text)
        self.too_close = close

    def faults(self, device: DeviceState, told: _Told) -> None:
        """A notification to every page when a device faults, and when the loop has
        recovered from it (ENABLE, then the force ramps in again); the title names the device
        where there are several. A lost link (the whole loop's end) is told once."""
        if self.app.stopping:  # the app stops the loop itself: nothing to tell
            return
        stats, loop = device.link.stats, self.app.station.process.stats
        faults = ", ".join(fault_names(stats.fault)) + (" link lost" if loop.link_lost else "")
        whose = f" ({device.label})" if device.label else ""
        note = None
        if loop.link_lost and faults != told.faults:
            told.faults = faults
            if device.index == 0:  # the loop's end, said once
                self.app.notify_all("Device stopped", f"{loop.message}: cables at t_min", "red")
            return
        if faults and faults != told.faults:
            note = (f"Device fault{whose}", f"{faults}: cables at t_min", "red")
        elif not faults and told.faults:
            note = (
                f"Device recovered{whose}",
                f"the force ramps in again (recovery {stats.recoveries} of this session)",
                "green",
            )
        if note is not None:
            self.app.notify_all(*note)
        told.faults = faults
        held = stats.held_off_s
        state = device.link.state
        holding = held > told.held_off_s and state is not None and state.gain == 0.0
        if holding and not told.holding and held >= HELD_OFF_NOTE_S:
            self.app.notify_all(f"Force held off{whose}", stats.held_off, "yellow")
            self.app.station.note("held off", f"{device.label}: {stats.held_off}" if whose else
                              stats.held_off)  # fmt: skip
        told.holding = holding and (told.holding or held >= HELD_OFF_NOTE_S)
        told.held_off_s = held

    def recording(self) -> None:
        """The recording's failure and the retention, said in every page."""
        if self.app.stopping:
            return
        failed = self.app.station.check_recording()
        if not failed and time.monotonic() - self.retained_at >= RETENTION_CHECK_S:
            self.retained_at = time.monotonic()
            failed = self.app.station.check_retention()
        if failed:
            self.app.notify_all("Recording stopped", f"{failed}; the servo loop runs on")


class Overlays:
    """What an instructor draws over the scene, in every browser: a workspace slice of a
    device (``/tchi/workspace``, its `legend`) and the back's skin coloured by a device's
    design study margin (``/design/margin``, the device `margin`)."""

    def __init__(self, app: TchiApp):
        self.app = app
        self.legend = ""
        """What the workspace slice shows ("" when none is drawn)."""
        self.margin: int | None = None
        """The device whose design study's margin colours the skin (None: not shown)."""

    def compute_slice(
        self,
        device: int,
        direction: np.ndarray,
        y: float,
        quantity: str,
        progress: Callable[[float], None],
        done: Callable[[str], None],
    ) -> None:
        """Draw a workspace slice of device number ``device`` at ``y`` (m) as
        ``/tchi/workspace``, on a worker thread. ``progress`` gets the fraction done; ``done``
        gets a one-line summary."""

        def work() -> None:
            d = self.app.station.devices[device]
            piece = d.workspace_slice(direction, y, quantity, progress)
            with self.app.lock:
                self.app.server.scene.add_point_cloud(
                    "/tchi/workspace", piece.points, slice_colours(piece), point_size=0.008
                )
                self.legend = slice_legend(piece)
            self.app.sync_widgets()
            of = f" of {piece.device}" if piece.device else ""
            done(f"{quantity}{of} at y = {y:g} m: from {piece.low:.3g} to {piece.high:.3g}")

        self.app.submit(work)

    def clear_slice(self) -> None:
        """Remove the workspace slice and its legend."""
        with self.app.lock:
            self.app.server.scene.remove_by_name("/tchi/workspace")
            self.legend = ""
        self.app.sync_widgets()

    def show_margin(self, device: int | None) -> None:
        """Colour the back's skin by device number ``device``'s design study margin
        (``/design/margin``, a point per skin triangle), in every browser, redrawn when its
        settings change; None stops."""
        self.margin = device
        self.draw_margin()

    def draw_margin(self) -> None:
        k = self.margin
        device = None if k is None else self.app.station.devices[k]
        study = None if device is None else device.design_study()
        with self.app.lock:
            if device is None or study is None:
                self.app.server.scene.remove_by_name("/design/margin")
                return
            pl, fig = device.slot.placement, study.figures
            normals = fig.task.forces / np.linalg.norm(fig.task.forces, axis=1, keepdims=True)
            colours, _ = margin_rgb(fig.margin_n)
            points = pl.to_world(fig.task.points + 0.002 * normals)  # off the skin, outwards
            self.app.server.scene.add_point_cloud(
                "/design/margin", points, colours, point_size=0.004
            )
