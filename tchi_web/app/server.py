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

import secrets
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import replace
from pathlib import Path

import numpy as np
import viser
import viser.uplot

from tchi_web.app.view import FORCE_SCALE_M_PER_N, Display, SceneView
from tchi_web.core import (
    STRATEGIES,
    Geometry,
    TensionLimits,
    available_force_set,
    check_force,
    evaluate_workspace,
    forward_kinematics,
    grid_points,
    map_force,
)
from tchi_web.devices.device import parse_device_uri
from tchi_web.devices.process import LoopProcess
from tchi_web.haptics.scene import Scene, load_scene

__all__ = ["PAPER_POSE_LENGTHS", "TchiApp"]

PAPER_POSE_LENGTHS = (0.4, 0.6, 1.0)
PAPER_FORCES = ((0.1, 1.0, 0.2), (-0.5, -1.0, -0.5), (-0.3, -0.9, -0.2))
QUANTITIES = ("feasible", "largest force", "inscribed radius", "condition number")
SOURCES = {  # what drives the fingertip, by simulated script
    "hold": "**simulated** (drag /tchi/target to move the hand)",
    "push": "**simulated**, the paper's Figure 7 push (drag /tchi/target to take the hand)",
    "palpate": "**simulated student** palpating the 12 sites and the midline, over and over "
    "(drag /tchi/target to take the hand)",
}


class TchiApp:
    """The app: scene, device, servo loop, viser server, roles, GUI and publisher.

    Args:
        scene_path: scene file.
        device: device URI (see `tchi_web.devices.device`); by default the simulated
            fingertip, running the scripted palpation session on a scene with the back.
        host, port: where to serve (127.0.0.1 unless told otherwise).
        instructor_token: the token that unlocks the instructor role (random if None).
        update_hz: scene updates per second sent to browsers.
        mode: servo control mode.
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
        mode: str = "force",
    ):
        self.scene: Scene = load_scene(scene_path)
        self.token = instructor_token or secrets.token_urlsafe(9)
        self.update_hz = update_hz
        if device is None:  # live from the start: the simulated student palpates the back
            device = "sim?script=palpate" if self.scene.anatomy is not None else "sim"
        kind, _, options = parse_device_uri(device)
        self.device = device
        self.simulated = kind == "sim"
        self.script = options.get("script", "hold") if self.simulated else None
        self.loop = LoopProcess(
            scene_path,
            device,
            mode=mode,
            start=self.scene.start,
            objects=[o.name for o in self.scene.objects],
        )
        self.lock = threading.RLock()
        demo = self.scene.demo_force
        self.force_source = "typed" if demo is not None else "contact"
        self.typed_force = np.zeros(3) if demo is None else np.asarray(demo, dtype=float)
        self.show_force_set = demo is not None  # shown for the paper's demos; a toggle else
        self.instructors: set[int] = set()
        self.history: deque = deque(maxlen=int(5 * update_hz))
        self.display: Display | None = None
        self.published = 0
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.gui.configure_theme(titlebar_content=None, control_width="large")
        self.view = SceneView(
            self.server, self.scene, draggable=self.simulated, show_force_set=self.show_force_set
        )
        if self.view.target is not None:
            self.view.target.on_update(self._target_moved)
        self.clients: dict[int, dict] = {}
        self.server.on_client_connect(self._client_connected)
        self.server.on_client_disconnect(lambda c: self.clients.pop(c.client_id, None))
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
        except Exception:
            self.server.stop()
            raise
        self._publisher.start()

    def stop(self) -> None:
        """Cables to t_min (the loop's last command), then stop serving."""
        self._stop.set()
        self.loop.stop()
        self._publisher.join(2.0)
        self.server.stop()

    # ----------------------------------------------------------------- state
    def set_geometry(self, lx: float, lz: float) -> None:
        """New base lengths, m: the model, the simulated device and the drawing follow."""
        g = Geometry(lx=lx, lz=lz)
        with self.lock:
            self.scene.geometry = g
            self.loop.command("geometry", lx, lz)
            self.view.set_geometry(g)

    def set_limits(self, t_min: float, t_max: float, pulley_radius_m: float) -> None:
        """New tension limits (N) and pulley radius (m); t_max is capped by the motors."""
        hw = replace(self.scene.hardware, pulley_radius_m=pulley_radius_m)
        limits = TensionLimits(t_min=t_min, t_max=min(t_max, hw.t_max))
        with self.lock:
            self.scene.hardware, self.scene.limits = hw, limits
            self.loop.command("limits", limits.t_min, limits.t_max, hw)

    def set_fingertip(self, position) -> None:
        """Where the simulated user's hand takes the finger, m."""
        self.loop.set_target(position)

    def resume_script(self) -> None:
        """Give the simulated hand back to its script after a drag."""
        self.loop.release_hand()

    def show_paper_example(self, k: int) -> None:
        """The paper's example k (1-3): Lx 0.8, Lz 0.9, t_min 0, its pose and force."""
        self.set_geometry(0.8, 0.9)
        self.set_limits(0.0, self.scene.limits.t_max, self.scene.hardware.pulley_radius_m)
        pose = forward_kinematics(self.scene.geometry, PAPER_POSE_LENGTHS)
        self.loop.command("pose", tuple(pose.tolist()))
        self.set_fingertip(pose)
        self.force_source = "typed"
        self.typed_force = np.array(PAPER_FORCES[k - 1])
        self._sync_widgets()

    def _compute_display(self) -> Display:
        st = self.loop.state
        scene = self.scene
        p = np.asarray(st.position if st is not None else scene.start, dtype=float)
        g, limits = scene.geometry, scene.limits
        if self.force_source == "typed":
            desired = self.typed_force.copy()
            try:
                mapped = map_force(g, p, desired, limits, scene.strategy)
                rendered, tensions = mapped.force, mapped.tensions
            except ValueError:
                rendered, tensions = np.zeros(3), np.full(3, limits.t_min)
        elif st is not None:
            desired, rendered = np.asarray(st.desired), np.asarray(st.rendered)
            tensions = np.asarray(st.tensions)
        else:
            desired, rendered, tensions = np.zeros(3), np.zeros(3), np.full(3, limits.t_min)
        try:
            check = check_force(g, p, desired, limits)
            force_set = available_force_set(g, p, limits) if self.show_force_set else None
        except ValueError:  # on the base plane
            check, force_set = None, None
        return Display(p, desired, rendered, tensions, check, force_set)

    def _publish_forever(self) -> None:
        period = 1.0 / self.update_hz
        next_time = time.monotonic()
        k = 0
        while not self._stop.is_set():
            try:
                self._publish_once(k)
            except Exception as exc:  # the app keeps serving whatever one frame did
                key = f"{type(exc).__name__}: {exc}"
                if key not in self._errors:
                    self._errors.add(key)
                    traceback.print_exc(file=sys.stderr)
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
            self.history.append(
                (time.monotonic(), d.position.copy(), d.rendered.copy(), d.tensions.copy())
            )
        if k % max(1, round(self.update_hz / 5)) == 0:  # read-outs at 5 Hz
            self._update_readouts(d)
        if k % max(1, round(self.update_hz / 2)) == 0:  # plots at 2 Hz
            self._update_plots()
        self._check_faults()

    def _check_faults(self) -> None:
        stats = self.loop.stats
        faults = ", ".join(stats.faults) + (" link lost" if stats.link_lost else "")
        if faults and faults != self._last_faults:
            for client in list(self.server.get_clients().values()):
                client.add_notification(
                    "Device fault",
                    f"{faults}: cables at t_min",
                    color="red",
                    auto_close_seconds=8.0,
                )
        self._last_faults = faults

    # ------------------------------------------------------------------- GUI
    def _is_instructor(self, client) -> bool:
        return client is not None and client.client_id in self.instructors

    def _client_connected(self, client: viser.ClientHandle) -> None:
        gui = client.gui
        h: dict = {"client": client}
        with gui.add_folder("Role"):
            h["role"] = gui.add_markdown("**Viewer**: controls are locked.")
            h["token"] = gui.add_text("Instructor token", "")
            h["unlock"] = gui.add_button("Unlock instructor controls")
        h["unlock"].on_click(lambda e: self._unlock(e.client, h))
        controls = []
        with gui.add_folder("Device"):
            g, lim, hw = self.scene.geometry, self.scene.limits, self.scene.hardware
            h["lx"] = gui.add_number("Lx (m)", g.lx, min=0.1, max=5.0, step=0.01)
            h["lz"] = gui.add_number("Lz (m)", g.lz, min=0.1, max=5.0, step=0.01)
            h["t_min"] = gui.add_number("t_min (N)", lim.t_min, min=0.0, max=50.0, step=0.01)
            h["t_max"] = gui.add_number("t_max (N)", lim.t_max, min=0.1, max=100.0, step=0.1)
            h["pulley"] = gui.add_number(
                "Pulley radius (m)", hw.pulley_radius_m, min=0.002, max=0.1, step=0.001
            )
            controls += [h["lx"], h["lz"], h["t_min"], h["t_max"], h["pulley"]]
        for key in ("lx", "lz", "t_min", "t_max", "pulley"):
            h[key].on_update(lambda e, key=key: self._device_changed(e, key))
        with gui.add_folder("Fingertip"):
            h["source"] = gui.add_markdown(f"Source: {SOURCES.get(self.script, '**device**')}")
            h["position"] = gui.add_vector3("Position (m)", tuple(self.scene.start), step=0.001)
            controls.append(h["position"])
            if self.script in ("push", "palpate"):
                h["resume"] = gui.add_button("Resume the scripted session")
                h["resume"].on_click(self._resume)
                controls.append(h["resume"])
        h["position"].on_update(self._position_changed)
        with gui.add_folder("Force"):
            h["force_source"] = gui.add_dropdown(
                "Desired force", ("contact", "typed"), initial_value=self.force_source
            )
            h["typed"] = gui.add_vector3("Typed force (N)", tuple(self.typed_force), step=0.05)
            h["strategy"] = gui.add_dropdown(
                "Strategy", STRATEGIES, initial_value=self.scene.strategy
            )
            h["force_set"] = gui.add_checkbox("Show force set", self.show_force_set)
            if self.view.skin is not None:
                h["xray"] = gui.add_checkbox("See-through skin", False)
                h["xray"].on_update(lambda e: self._xray(e))
            h["readout"] = gui.add_markdown("")
            controls += [h["force_source"], h["typed"], h["strategy"], h["force_set"]]
        for key in ("force_source", "typed", "strategy", "force_set"):
            h[key].on_update(lambda e, key=key: self._force_changed(e, key))
        with gui.add_folder("Paper examples"):
            h["caption"] = gui.add_markdown(
                self.scene.caption
                or "A guided tour of the paper's three examples at L = (0.4, 0.6, 1.0) m."
            )
            buttons = [gui.add_button(f"Example {k}") for k in (1, 2, 3)]
            controls += buttons
        for k, button in enumerate(buttons, start=1):
            button.on_click(lambda e, k=k: self._example(e, k))
        with gui.add_folder("Plots (last 5 s)", expand_by_default=False):
            h["plots"] = self._add_plots(gui)
        with gui.add_folder("Workspace", expand_by_default=False):
            h["ws_direction"] = gui.add_vector3("Force direction", (0.0, -1.0, 0.0), step=0.1)
            h["ws_y"] = gui.add_number("Slice y (m)", 0.3, min=0.02, max=1.5, step=0.01)
            h["ws_quantity"] = gui.add_dropdown("Show", QUANTITIES)
            h["ws_go"] = gui.add_button("Compute slice")
            h["ws_progress"] = gui.add_progress_bar(0.0, visible=False)
            controls += [h["ws_direction"], h["ws_y"], h["ws_quantity"], h["ws_go"]]
        h["ws_go"].on_click(lambda e: self._workspace(e, h))
        with gui.add_folder("Loop"):
            h["loop"] = gui.add_markdown("starting...")
        h["controls"] = controls
        for c in controls:
            c.disabled = True
        self.clients[client.client_id] = h

    def _unlock(self, client, h: dict) -> None:
        if client is None:
            return
        if not secrets.compare_digest(h["token"].value.strip(), self.token):
            client.add_notification(
                "Wrong token",
                "The instructor token is printed where tchi-web serve was started.",
                color="red",
            )
            return
        self.instructors.add(client.client_id)
        h["role"].content = "**Instructor**: controls unlocked."
        h["token"].value = ""
        for c in h["controls"]:
            c.disabled = False
        client.add_notification(
            "Instructor", "Controls unlocked.", color="green", auto_close_seconds=3.0
        )

    def _refuse(self, event) -> bool:
        """True (and undo the edit) when a viewer tries to change something."""
        if event.client is None:  # our own synchronisation of a widget
            return True
        if self._is_instructor(event.client):
            return False
        event.client.add_notification(
            "Viewer",
            "Unlock the instructor role to change this.",
            color="yellow",
            auto_close_seconds=3.0,
        )
        self._sync_widgets()
        return True

    def _device_changed(self, event, key: str) -> None:
        if self._refuse(event):
            return
        h = self.clients[event.client.client_id]
        try:
            if key in ("lx", "lz"):
                self.set_geometry(h["lx"].value, h["lz"].value)
            else:
                self.set_limits(h["t_min"].value, h["t_max"].value, h["pulley"].value)
        except ValueError as exc:
            event.client.add_notification("Invalid value", str(exc), color="red")
        self._sync_widgets()

    def _position_changed(self, event) -> None:
        if self._refuse(event):
            return
        self.set_fingertip(event.target.value)
        if self.view.target is not None:
            self.view.target.position = event.target.value

    def _resume(self, event) -> None:
        if self._refuse(event):
            return
        self.resume_script()

    def _target_moved(self, event) -> None:
        """The simulated user's hand dragged in a page: instructors only."""
        if event.client is None:
            return
        if not self._is_instructor(event.client):
            event.client.add_notification(
                "Viewer",
                "Unlock the instructor role to move the fingertip.",
                color="yellow",
                auto_close_seconds=3.0,
            )
            event.target.position = tuple(self.loop.target)  # put the gizmo back
            return
        self.set_fingertip(event.target.position)

    def _force_changed(self, event, key: str) -> None:
        if self._refuse(event):
            return
        value = event.target.value
        if key == "force_source":
            self.force_source = value
        elif key == "typed":
            self.typed_force = np.array(value, dtype=float)
        elif key == "strategy":
            self.scene.strategy = value
            self.loop.command("strategy", value)
        else:
            self.show_force_set = bool(value)
            self.view.force_set_edges.visible = self.view.force_set_ball.visible = bool(value)
        self._sync_widgets()
        d = self._compute_display()
        if self.force_source == "typed" and d.check is not None and not d.check.feasible:
            event.client.add_notification(
                "Infeasible force", d.check.reason, color="yellow", auto_close_seconds=5.0
            )

    def _xray(self, event) -> None:
        """Anyone may look through the skin at the spine (a view, not a change)."""
        if event.client is not None:
            see_through = bool(event.target.value)
            self.view.skin.opacity = 0.35 if see_through else None
            for mesh in self.view.extras.values():
                mesh.visible = see_through

    def _example(self, event, k: int) -> None:
        if self._refuse(event):
            return
        self.show_paper_example(k)

    def _sync_widgets(self) -> None:
        """Every browser's widgets show the shared state."""
        g, lim, hw = self.scene.geometry, self.scene.limits, self.scene.hardware
        values = {
            "lx": g.lx,
            "lz": g.lz,
            "t_min": lim.t_min,
            "t_max": lim.t_max,
            "pulley": hw.pulley_radius_m,
            "force_source": self.force_source,
            "typed": tuple(float(f) for f in self.typed_force),
            "strategy": self.scene.strategy,
            "force_set": self.show_force_set,
        }
        for h in list(self.clients.values()):
            for key, value in values.items():
                h[key].value = value

    def _update_readouts(self, d: Display) -> None:
        check = d.check
        limits = self.scene.limits
        if check is None:
            text = "The fingertip is on the base plane y = 0: no force can be rendered."
        else:
            verdict = "feasible" if check.projection_feasible else "NOT feasible"
            if not np.any(d.desired):
                head = (
                    "**No force desired** (free space): taut cables cannot render zero; "
                    "the finger feels the bias force A·t_min"
                )
            else:
                head = (
                    f"**{'Feasible' if check.feasible else 'NOT feasible'}** "
                    f"(paper's projection test, eq. 20: {verdict})"
                )
            lines = [head]
            if np.isfinite(check.L):
                lines.append(
                    f"L = {check.L:+.3f} m, x0 = {check.x0:+.3f} m, "
                    f"z0 = {check.z0:+.3f} m (eqs. 16-17)"
                )
            for i, t in enumerate(check.tensions, start=1):
                if np.any(d.desired):
                    ok = limits.t_min <= t <= limits.t_max
                    lines.append(f"t{i} = {t:+.3f} N {'pass' if ok else 'FAIL'}")
            if d.force_set is not None:
                lines.append(
                    f"capacity margin {d.force_set.margin(d.desired):+.3f} N, "
                    f"inscribed ball {d.force_set.inscribed_radius:.2f} N"
                )
            lines.append(
                f"rendered ({self.scene.strategy}): "
                + ", ".join(f"{f:+.2f}" for f in d.rendered)
                + " N; cables "
                + ", ".join(f"{t:.2f}" for t in d.tensions)
                + " N"
            )
            if check.reason and np.any(d.desired):
                lines.append(f"Why: {check.reason}")
            lines.append(
                f"Arrows: {1 / FORCE_SCALE_M_PER_N:.0f} N per m (orange desired, green rendered)"
            )
            text = "  \n".join(lines)
        st = self.loop.stats
        periods = self.loop.recent_periods(2.0)
        if len(periods) > 10:
            jitter = np.abs(periods - self.loop.period) * 1e3
            timing = (
                f"{len(periods) / periods.sum():.1f} Hz, jitter p50 "
                f"{np.percentile(jitter, 50):.3f} ms, p99 {np.percentile(jitter, 99):.3f} ms"
                f", {int(np.sum(periods > 0.002))} periods over 2 ms (last 2 s)"
            )
        else:
            timing = "starting"
        loop_text = (
            f"{timing}  \npriority {st.priority or '?'}; stale samples {st.stale}; "
            f"link {'LOST' if st.link_lost else 'ok'}; faults "
            f"{', '.join(st.faults) or 'none'}"
        )
        position = tuple(float(c) for c in d.position)
        for h in list(self.clients.values()):
            if h["readout"].content != text:
                h["readout"].content = text
            if h["loop"].content != loop_text:
                h["loop"].content = loop_text
            if not self._is_instructor(h["client"]):
                h["position"].value = position

    def _add_plots(self, gui) -> list:
        plots = []
        for title, labels in (
            ("Fingertip position (m)", ("x", "y", "z")),
            ("Rendered force (N)", ("fx", "fy", "fz")),
            ("Cable tensions (N)", ("t1", "t2", "t3")),
        ):
            colours = ("#d62728", "#2ca02c", "#1f77b4")
            series = (
                viser.uplot.Series(label="t (s)"),
                *(
                    viser.uplot.Series(label=label, stroke=colour, width=2)
                    for label, colour in zip(labels, colours, strict=True)
                ),
            )
            data = tuple(np.zeros(2) for _ in range(4))
            plots.append(gui.add_uplot(data, series, title=title, aspect=2.0))
        return plots

    def _update_plots(self) -> None:
        if len(self.history) < 2:
            return
        rows = list(self.history)
        t = np.array([r[0] for r in rows])
        t = t - t[-1]
        blocks = [np.array([r[k] for r in rows]) for k in (1, 2, 3)]
        for h in list(self.clients.values()):
            for plot, block in zip(h["plots"], blocks, strict=True):
                plot.data = (t, block[:, 0], block[:, 1], block[:, 2])

    def _workspace(self, event, h: dict) -> None:
        if self._refuse(event):
            return
        g, limits = self.scene.geometry, self.scene.limits
        direction = np.array(h["ws_direction"].value, dtype=float)
        if not np.all(np.isfinite(direction)) or np.linalg.norm(direction) == 0:
            event.client.add_notification(
                "Workspace", "The direction must not be zero.", color="red"
            )
            return
        y = float(h["ws_y"].value)
        xs = np.linspace(-g.lx - 0.1, 0.1, 120)
        zs = np.linspace(-g.lz - 0.1, 0.1, 120)
        points = grid_points(xs, [y], zs)
        bar = h["ws_progress"]
        bar.visible = True
        parts = []
        for k, chunk in enumerate(np.array_split(points, 10)):
            parts.append(evaluate_workspace(g, chunk, direction, limits))
            bar.value = 10.0 * (k + 1)
        quantity = h["ws_quantity"].value
        values = {
            "feasible": np.concatenate([m.feasible for m in parts]).astype(float),
            "largest force": np.concatenate([m.max_force for m in parts]),
            "inscribed radius": np.concatenate([m.inscribed_radius for m in parts]),
            "condition number": np.log10(np.concatenate([m.condition for m in parts])),
        }[quantity]
        finite = np.where(np.isfinite(values), values, np.nan)
        lo, hi = np.nanmin(finite), np.nanmax(finite)
        s = np.nan_to_num((finite - lo) / (hi - lo if hi > lo else 1.0))
        colours = np.column_stack([255 * s, 80 + 100 * (1 - s), 255 * (1 - s)]).astype(np.uint8)
        self.server.scene.add_point_cloud("/tchi/workspace", points, colours, point_size=0.008)
        bar.visible = False
        event.client.add_notification(
            "Workspace",
            f"{quantity} at y = {y:g} m: from {lo:.3g} to {hi:.3g}",
            color="blue",
            auto_close_seconds=5.0,
        )
