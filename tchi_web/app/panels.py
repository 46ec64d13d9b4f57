"""The GUI panels of the app: one class per folder of a browser's control panel.

Every browser gets its own instance of each panel class in `DEFAULT_PANELS` (or the ``panels``
given to `TchiApp`). A panel is typed against `Host` (what it needs of the app: the station,
the 3D scene and the viser-side actions), never the app itself. It holds its typed viser
handles and answers four calls:

- `Panel.add` builds its widgets inside its folder; the widgets that change shared state go in
  ``self.controls`` (disabled until the browser unlocks the instructor role);
- `Panel.sync` puts the station's state back into its widgets (after any change, and after a
  viewer's refused edit);
- `Panel.update` shows a `Readout` (read-outs at 5 Hz);
- `Panel.plot` redraws plots from the station's history (2 Hz).

A new panel is one subclass of `Panel` added to the app's panels, or, from an installed
package, named by a ``tchi_web.panels`` entry point (`extension_panels`).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import viser
import viser.uplot

from tchi_web.app.station import DESIGN_PUSH_N, QUANTITIES, Display, History, Station
from tchi_web.app.view import VIEWS, SceneView, View, camera_pose, tension_bar
from tchi_web.core import STRATEGIES, SingularPoseError, Strategy, TchiError, VecLike, map_force
from tchi_web.core.extensions import load_entry_points
from tchi_web.design.compare import compare, load_device
from tchi_web.design.report import format_value, report_html
from tchi_web.design.study import objects_against
from tchi_web.haptics import Scene

__all__ = [
    "DEFAULT_PANELS",
    "DesignPanel",
    "DevicePanel",
    "ExamplesPanel",
    "FingertipPanel",
    "ForcePanel",
    "Host",
    "LegendPanel",
    "LoopPanel",
    "Panel",
    "PlotsPanel",
    "Readout",
    "RolePanel",
    "SessionsPanel",
    "ViewPanel",
    "WorkspacePanel",
    "extension_panels",
    "verdict_text",
]

SOURCES = {  # what drives the fingertip, by simulated script
    "hold": "**simulated** (drag /tchi/target to move the hand)",
    "push": "**simulated**, the paper's Figure 7 push (drag /tchi/target to take the hand)",
    "palpate": "**simulated student** palpating the 12 sites and the midline, over and over "
    "(drag /tchi/target to take the hand)",
}
VERDICT_HOLD_S = 3.0
"""Between touches the force read-out shows the last contact's verdict for this long, s."""
ARROW_SCALES_M_PER_N = (0.01, 0.02, 0.04, 0.06, 0.1)
PARALLEL_L_M = 1e3
"""Beyond this |L| (m) the read-out says the force runs parallel to the base plane."""
TIMING_WINDOW_S = 2.0
"""The loop panel's timing figures cover the last this many seconds."""
PLOT_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")


def verdict_text(d: Display, scene: Scene) -> str:
    """The force read-out of a display state: both verdicts and why they differ, L/x0/z0
    (eqs. 16-17), each tension against the limits, the capacity margin, the mapping."""
    check = d.check
    assert check is not None
    limits = scene.limits
    lines = []
    if check.feasible:
        lines.append(f"**Feasible**: every tension within {limits.t_min:.2f}..{limits.t_max:.2f} N")
    else:
        lines.append(f"**NOT feasible** with the limits: {check.reason}")
    paper = "feasible" if check.projection_feasible else "NOT feasible"
    note = ""
    if check.projection_feasible and not check.feasible:
        note = (
            " (it asks only t > 0; the device also needs t_min "
            f"{limits.t_min:.2f} N <= t <= t_max {limits.t_max:.2f} N)"
        )
    lines.append(f"Paper's projection test, eq. 20: {paper}{note}")
    if np.isfinite(check.L) and abs(check.L) < PARALLEL_L_M:
        lines.append(
            f"L = {check.L:+.3f} m, x0 = {check.x0:+.3f} m, z0 = {check.z0:+.3f} m (eqs. 16-17)"
        )
    else:
        lines.append("L: the force is parallel to the base plane, its line never meets y = 0")
    for i, t in enumerate(check.tensions, start=1):
        ok = limits.t_min <= t <= limits.t_max
        lines.append(f"t{i} = {t:+.3f} N {'pass' if ok else 'FAIL'}")
    if d.force_set is not None:
        if check.feasible:  # inside: the distance to the nearest facet of the force set
            where = f"capacity margin {d.force_set.margin(d.desired):+.3f} N"
        else:  # outside: the true distance, to the nearest renderable force (a facet's plane
            # can understate it many times over near an edge or vertex of the set)
            try:
                gap = map_force(scene.geometry, d.position, d.desired, limits, "nearest").error
                where = f"outside the force set by {gap:.3f} N (to the nearest renderable force)"
            except SingularPoseError:
                where = "on the base plane: no force is renderable"
        lines.append(f"{where}, inscribed ball {d.force_set.inscribed_radius:.2f} N")
    lines.append(
        f"rendered ({scene.strategy}): "
        + ", ".join(f"{f:+.2f}" for f in d.rendered)
        + " N; cables "
        + ", ".join(f"{t:.2f}" for t in d.tensions)
        + " N"
    )
    return "  \n".join(lines)


class Host(Protocol):
    """What a panel needs of the app (`tchi_web.app.server.TchiApp` is one): the station, the
    3D scene, and the actions that touch viser."""

    station: Station
    fingers: list[Station]
    view: SceneView

    def refuse(self, event: viser.GuiEvent) -> bool:
        """True (and the widgets put back) when the edit is not an instructor's."""
        ...

    def sync_widgets(self) -> None:
        """Every browser's widgets show the station's state."""
        ...

    def is_instructor(self, client: viser.ClientHandle | None) -> bool: ...

    def unlock(self, client: viser.ClientHandle, token: str) -> bool:
        """Unlock the instructor role for ``client`` if ``token`` is right."""
        ...

    def set_fingertip(self, position: VecLike, station: Station | None = None) -> None: ...

    def set_arrow_scale(self, m_per_n: float) -> None: ...

    def compute_workspace(
        self,
        direction: np.ndarray,
        y: float,
        quantity: str,
        progress: Any,
        done: Any,
    ) -> None: ...

    def clear_workspace(self) -> None: ...

    def show_design_margin(self, show: bool) -> None:
        """Colour the back's skin by the design study's margin in every browser (or stop)."""
        ...

    def open_in_viewer(self, path: str | Path) -> str: ...


class Readout:
    """What the panels show at one read-out instant; each text is computed once per
    read-out, however many browsers show it."""

    def __init__(self, station: Station, display: Display, fingers: Sequence[Station] = ()):
        self.station, self.display = station, display
        self.fingers = list(fingers)

    @cached_property
    def force_text(self) -> str:
        """The force panel's read-out: both verdicts and why they differ, L/x0/z0, each
        tension against the limits, the mapping, the reason. While palpating, between
        touches it holds the last contact's verdict (for `VERDICT_HOLD_S`) instead of
        flickering to "no force"."""
        d, station = self.display, self.station
        if d.check is None:
            return "The fingertip is on the base plane y = 0: no force can be rendered."
        now = time.monotonic()
        if np.any(d.desired):
            text = verdict_text(d, station.scene)
            station.last_verdict = (now, text)
            return text
        held = station.last_verdict
        if station.force_source == "contact" and held and now - held[0] < VERDICT_HOLD_S:
            return f"*Last contact, {now - held[0]:.1f} s ago:*  \n{held[1]}"
        return (
            "**No force desired** (free space): taut cables cannot render zero; the finger "
            "feels the bias force A·t_min = " + ", ".join(f"{f:+.2f}" for f in d.rendered) + " N"
        )

    @cached_property
    def loop_text(self) -> str:
        """The loop panel's read-out: rate and jitter of the last seconds, link, faults."""
        loop = self.station.loop
        st = loop.stats
        periods = loop.recent_periods(TIMING_WINDOW_S)
        if len(periods) > 10:
            jitter = np.abs(periods - loop.period) * 1e3
            timing = (
                f"{len(periods) / periods.sum():.1f} Hz, jitter p50 "
                f"{np.percentile(jitter, 50):.3f} ms, p99 {np.percentile(jitter, 99):.3f} ms"
                f", {int(np.sum(periods > 0.002))} periods over 2 ms "
                f"(last {TIMING_WINDOW_S:g} s)"
            )
        else:
            timing = "starting"
        clearance = ""
        if len(self.fingers) > 1:
            d = loop.clearance_m
            asked = self.station.world.clearance_m
            clearance = (
                f"  \ncables {1e3 * d:.1f} mm from the other device's "
                f"({1e3 * asked:g} mm asked{'; TOO CLOSE' if d < asked else ''})"
                if np.isfinite(d)
                else ""
            )
        return (
            f"{timing}{clearance}  \npriority {st.priority or '?'}; stale samples {st.stale}; "
            f"link {'LOST' if st.link_lost else 'ok'}; faults "
            f"{', '.join(st.faults) or 'none'}; recoveries {st.recoveries}"
            + (f"  \n{st.held_off} ({st.held_off_s:.1f} s)" if st.held_off_s > 0 else "")
        )


def _mm(v) -> tuple[float, float, float]:
    """A point rounded to 0.1 mm, for display in a vector field (m)."""
    return (round(float(v[0]), 4), round(float(v[1]), 4), round(float(v[2]), 4))


class Panel(ABC):
    """One folder of one browser's GUI (see the module docstring).

    Attributes:
        title: the folder's title. expanded: open when the page loads.
        host: the app (see `Host`). station: its station. client: the browser.
        controls: the instructor-only widgets.
    """

    title: ClassVar[str]
    expanded: ClassVar[bool] = True
    per_device: ClassVar[bool] = False
    """With several devices, one of these panels per device (titled "Force: left thumb")."""

    def __init__(self, host: Host, client: viser.ClientHandle, station: Station | None = None):
        self.host, self.client = host, client
        self.station = station or host.station
        """The device's station the panel shows (the first device's unless `per_device`)."""
        self.controls: list[Any] = []
        if self.per_device and len(getattr(host, "fingers", ())) > 1:
            self.title = f"{type(self).title}: {self.station.name}"  # type: ignore[misc]

    def build(self) -> None:
        """Add the folder and its widgets; lock the controls until the role is unlocked."""
        gui = self.client.gui
        with gui.add_folder(self.title, expand_by_default=self.expanded):
            self.add(gui)
        self.set_instructor(False)

    @abstractmethod
    def add(self, gui: viser.GuiApi) -> None:
        """Add the widgets (inside the folder)."""

    def set_instructor(self, instructor: bool) -> None:
        """Enable the controls for an instructor, disable them for a viewer."""
        for control in self.controls:
            control.disabled = not instructor

    def sync(self) -> None:  # noqa: B027 - panels without shared state have nothing to sync
        """Show the station's state in the widgets."""

    def update(self, readout: Readout) -> None:  # noqa: B027
        """Show a read-out (5 Hz)."""

    def plot(self, history: History) -> None:  # noqa: B027
        """Redraw plots from the recent history (2 Hz)."""

    def refused(self, event: viser.GuiEvent) -> bool:
        """True when the edit behind ``event`` is not allowed (see `Host.refuse`)."""
        return self.host.refuse(event)


class RolePanel(Panel):
    """Viewer or instructor: the token field and the unlock button."""

    title = "Role"

    def add(self, gui: viser.GuiApi) -> None:
        self.role = gui.add_markdown("**Viewer**: controls are locked.")
        self.token = gui.add_text("Instructor token", "")
        self.unlock = gui.add_button("Unlock instructor controls")
        self.unlock.on_click(self._unlock)

    def _unlock(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        if not self.host.unlock(event.client, self.token.value):
            event.client.add_notification(
                "Wrong token",
                "The instructor token is printed where tchi-web serve was started.",
                color="red",
            )
            return
        self.token.value = ""

    def set_instructor(self, instructor: bool) -> None:
        if instructor:
            self.role.content = "**Instructor**: controls unlocked."


class DevicePanel(Panel):
    """The device's parameters: base lengths, tension limits, pulley radius."""

    title = "Device"
    per_device = True

    def add(self, gui: viser.GuiApi) -> None:
        g, lim, hw = (
            self.station.scene.geometry,
            self.station.scene.limits,
            self.station.scene.hardware,
        )
        self.lx = gui.add_number("Lx (m)", g.lx, min=0.1, max=5.0, step=0.01)
        self.lz = gui.add_number("Lz (m)", g.lz, min=0.1, max=5.0, step=0.01)
        self.t_min = gui.add_number("t_min (N)", lim.t_min, min=0.0, max=50.0, step=0.01)
        self.t_max = gui.add_number(
            "t_max (N)", round(lim.t_max, 3), min=0.1, max=100.0, step=0.001
        )
        self.pulley = gui.add_number(
            "Pulley radius (m)", hw.pulley_radius_m, min=0.002, max=0.1, step=0.001
        )
        self.controls = [self.lx, self.lz, self.t_min, self.t_max, self.pulley]
        for control in self.controls:
            control.on_update(self._changed)

    def _changed(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        try:
            if event.target in (self.lx, self.lz):
                self.station.set_geometry(self.lx.value, self.lz.value)
            else:
                why = self.station.set_limits(self.t_min.value, self.t_max.value, self.pulley.value)
                if why:
                    self.client.add_notification("Device", why, color="yellow")
        except ValueError as exc:  # a TensionLimits or Geometry that cannot be
            self.client.add_notification("Invalid value", str(exc), color="red")
        self.host.sync_widgets()

    def sync(self) -> None:
        g, lim, hw = (
            self.station.scene.geometry,
            self.station.scene.limits,
            self.station.scene.hardware,
        )
        self.lx.value, self.lz.value = g.lx, g.lz
        self.t_min.value, self.t_max.value = round(lim.t_min, 3), round(lim.t_max, 3)
        self.pulley.value = hw.pulley_radius_m


class FingertipPanel(Panel):
    """Where the fingertip is and what drives it; the instructor moves the hand."""

    title = "Fingertip"
    per_device = True

    def add(self, gui: viser.GuiApi) -> None:
        script = self.station.script
        self.source = gui.add_markdown(f"Source: {SOURCES.get(script or '', '**device**')}")
        start = self.station.scene.start
        self.position = gui.add_vector3("Position (m)", _mm(start), step=0.001)
        self.position.on_update(self._moved)
        self.controls = [self.position]
        if script in ("push", "palpate"):
            self.resume = gui.add_button("Resume the scripted session")
            self.resume.on_click(self._resume)
            self.controls.append(self.resume)

    def _moved(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.host.set_fingertip(self.position.value, self.station)

    def _resume(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.station.resume_script()

    def update(self, readout: Readout) -> None:
        """The fields follow the fingertip, unless an instructor is typing a point."""
        if not self.host.is_instructor(self.client) or not self.station.hand_held:
            self.position.value = _mm(readout.display.position)


class ForcePanel(Panel):
    """The desired force (contact or typed), the strategy, and the feasibility read-out."""

    title = "Force"
    per_device = True

    def add(self, gui: viser.GuiApi) -> None:
        station = self.station
        self.source = gui.add_dropdown(
            "Desired force", ("contact", "typed"), initial_value=station.force_source
        )
        typed = station.typed_force
        self.typed = gui.add_vector3(
            "Typed force (N)", (float(typed[0]), float(typed[1]), float(typed[2])), step=0.05
        )
        self.strategy = gui.add_dropdown(
            "Strategy", STRATEGIES, initial_value=station.scene.strategy
        )
        self.force_set = gui.add_checkbox("Show force set", station.show_force_set)
        self.controls = [self.source, self.typed, self.strategy, self.force_set]
        for control in self.controls:
            control.on_update(self._changed)
        self.xray = None
        if self.host.view.skin is not None:
            self.xray = gui.add_checkbox("See-through skin", False)
            self.xray.on_update(self._xray)
        self.readout = gui.add_markdown("")

    def _changed(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        strategy: Strategy = self.strategy.value  # type: ignore[assignment]
        check = self.station.set_force(
            source="typed" if self.source.value == "typed" else "contact",
            typed=self.typed.value,
            strategy=strategy,
            show_force_set=self.force_set.value,
        )
        if check is not None and not check.feasible:
            self.client.add_notification(
                "Infeasible force", check.reason, color="yellow", auto_close_seconds=5.0
            )

    def _xray(self, event: viser.GuiEvent) -> None:
        """Anyone may look through the skin at the spine (a view, not a change)."""
        if event.client is not None and self.xray is not None:
            self.host.view.see_through(bool(self.xray.value))

    def sync(self) -> None:
        station = self.station
        self.source.value = station.force_source
        self.typed.value = _mm(station.typed_force)
        self.strategy.value = station.scene.strategy
        self.force_set.value = station.show_force_set

    def update(self, readout: Readout) -> None:
        if self.readout.content != readout.force_text:
            self.readout.content = readout.force_text


class ExamplesPanel(Panel):
    """The guided tour of the paper's three examples, each explained, and the way back."""

    title = "Paper examples"

    def add(self, gui: viser.GuiApi) -> None:
        self.caption = gui.add_markdown(self.station.tour_caption())
        self.buttons = [gui.add_button(f"Example {k}") for k in (1, 2, 3)]
        for k, button in enumerate(self.buttons, start=1):
            button.on_click(lambda event, k=k: self._example(event, k))
        self.back = gui.add_button("Back to the scene")
        self.back.on_click(self._back)
        self.controls = [*self.buttons, self.back]

    def _example(self, event: viser.GuiEvent, k: int) -> None:
        if self.refused(event):
            return
        self.station.show_paper_example(k)

    def _back(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.station.back_to_the_scene()

    def sync(self) -> None:
        self.caption.content = self.station.tour_caption()


class PlotsPanel(Panel):
    """The paper's Figure 7 panels, live: position, rendered force and tensions."""

    title = "Plots (last 5 s)"  # open: a chart laid out in a closed folder stays empty
    per_device = True
    SERIES: ClassVar[tuple[tuple[str, tuple[str, str, str]], ...]] = (
        ("Fingertip position (m)", ("x", "y", "z")),
        ("Rendered force (N)", ("fx", "fy", "fz")),
        ("Cable tensions (N)", ("t1", "t2", "t3")),
    )

    def add(self, gui: viser.GuiApi) -> None:
        self.plots, self.now = [], []
        for title, labels in self.SERIES:
            series = (
                viser.uplot.Series(label="t (s)"),
                *(
                    viser.uplot.Series(label=label, stroke=colour, width=2)
                    for label, colour in zip(labels, PLOT_COLOURS, strict=True)
                ),
            )
            self.plots.append(
                gui.add_uplot(
                    tuple(np.zeros(2) for _ in range(4)),
                    series,
                    title=title,
                    aspect=1.6,
                    scales={"x": {"time": False}},  # seconds, not dates
                    axes=({"label": "t (s), 0 = now"}, {}),
                    legend={"live": False},
                )
            )
            self.now.append(gui.add_markdown(""))

    def plot(self, history: History) -> None:
        if len(history.t) < 2:
            return
        t = history.t - history.t[-1]
        blocks = (history.position, history.rendered, history.tensions)
        for handle, now, block, (title, labels) in zip(
            self.plots, self.now, blocks, self.SERIES, strict=True
        ):
            handle.data = (t, block[:, 0], block[:, 1], block[:, 2])
            unit = title[title.rindex("(") + 1 : -1]
            values = ", ".join(f"{k} {v:+.3f}" for k, v in zip(labels, block[-1], strict=True))
            now.content = f"now: {values} {unit}"


class WorkspacePanel(Panel):
    """A workspace slice: feasibility or force capacity over a plane of fingertip positions."""

    title = "Workspace"
    expanded = False

    def add(self, gui: viser.GuiApi) -> None:
        self.direction = gui.add_vector3("Force direction", (0.0, -1.0, 0.0), step=0.1)
        self.y = gui.add_number("Slice y (m)", 0.3, min=0.02, max=1.5, step=0.01)
        self.quantity = gui.add_dropdown("Show", QUANTITIES)
        self.go = gui.add_button("Compute slice")
        self.progress = gui.add_progress_bar(0.0, visible=False)
        self.legend = gui.add_markdown("", visible=False)
        self.clear = gui.add_button("Clear the slice", visible=False)
        self.controls = [self.direction, self.y, self.quantity, self.go, self.clear]
        self.go.on_click(self._compute)
        self.clear.on_click(self._clear)

    def _clear(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.host.clear_workspace()

    def _compute(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        direction = np.array(self.direction.value, dtype=float)
        if not np.all(np.isfinite(direction)) or np.linalg.norm(direction) == 0:
            self.client.add_notification(
                "Workspace", "The direction must not be zero.", color="red"
            )
            return
        self.go.disabled = True
        self.progress.visible = True
        self.host.compute_workspace(
            direction, float(self.y.value), self.quantity.value, self._progress, self._done
        )

    def _progress(self, fraction: float) -> None:
        self.progress.value = 100.0 * fraction

    def _done(self, message: str) -> None:
        self.progress.visible = False
        self.go.disabled = not self.host.is_instructor(self.client)
        self.client.add_notification("Workspace", message, color="blue", auto_close_seconds=5.0)

    def sync(self) -> None:
        legend = self.station.workspace_legend
        self.legend.visible = self.clear.visible = bool(legend)
        self.legend.content = legend


class DesignPanel(Panel):
    """The design study of the device as it stands: a push of `DESIGN_PUSH_N` along the skin
    normal at every skin point of the back, beside the PHANToM Premium 3.0; the skin coloured
    by the margin; the whole report to save."""

    title = "Design"
    expanded = False

    def add(self, gui: viser.GuiApi) -> None:
        self.table = gui.add_markdown("")
        self.show = gui.add_checkbox("Colour the skin by the margin", False)
        self.show.on_update(self._show)
        self.save = gui.add_button("Save the report")
        self.save.on_click(self._save)
        self.controls = [self.show]
        self.records = [load_device("phantom-premium-3.0")]  # what the table compares with
        self.sync()

    def _show(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.host.show_design_margin(bool(self.show.value))
        self.host.sync_widgets()

    def _save(self, event: viser.GuiEvent) -> None:
        fig = self.station.design_study()
        if fig is None or event.client is None:
            return
        page = report_html(
            fig,
            compare(fig, self.records),
            self.records,
            objects=objects_against(self.station.scene, fig.summary["stable_stiffness_n_per_m"]),
            title=f"TCHI design report: {self.station.scene.title}",
        )
        event.client.send_file_download("tchi-design-report.html", page.encode())

    def sync(self) -> None:
        self.show.value = self.station.show_design_margin
        fig = self.station.design_study()
        if fig is None:
            self.table.content = "The design study needs a scene with the back."
            self.show.visible = self.save.visible = False
            return
        rows = compare(fig, self.records)
        lines = [
            f"A push of {DESIGN_PUSH_N:g} N along the skin normal, {len(fig.task.points)} points.",
            "",
            "| | this device | PHANToM 3.0 |",
            "| --- | --- | --- |",
        ]
        for row in rows[:1] + rows[2:-1]:
            tchi = format_value(row.tchi, row.unit).replace("; the task", "<br>the task")
            lines.append(f"| {row.figure} | {tchi} | {format_value(row.devices[0], row.unit)} |")
        self.table.content = "\n".join(lines)


class ViewPanel(Panel):
    """Camera presets for this browser, labels, and the arrows' scale (a view, not a change:
    anyone may use it)."""

    title = "View"

    def add(self, gui: viser.GuiApi) -> None:
        self.view: View = self.host.view.default_view
        buttons = gui.add_button_group("Camera", VIEWS)
        buttons.on_click(lambda event: self.look(event.target.value))  # type: ignore[arg-type]
        self.labels = None
        if self.station.scene.anatomy is not None:
            self.labels = gui.add_checkbox("Landmarks and sites", True)
            self.labels.on_update(
                lambda _: self.host.view.show_labels(bool(self.labels and self.labels.value))
            )
        self.scale = gui.add_dropdown(
            "Arrows: 1 N =",
            tuple(f"{100 * m:g} cm" for m in ARROW_SCALES_M_PER_N),
            initial_value=f"{100 * self.host.view.arrow_m_per_n:g} cm",
        )
        self.scale.on_update(self._scale)

    def _scale(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.host.set_arrow_scale(float(self.scale.value.removesuffix(" cm")) / 100)

    def look(self, view: View) -> None:
        """Frame this browser's camera on a preset view."""
        self.view = view
        camera = self.client.camera
        width, height = 1280, 800
        if camera.update_timestamp != 0.0:
            width, height = camera.image_width, camera.image_height
        display = self.station.display
        fingertip = display.position if display is not None else self.station.scene.start
        pose = camera_pose(
            view, self.station.scene, np.asarray(fingertip), width_px=width, height_px=height
        )
        with self.client.atomic():
            camera.fov = pose.fov
            camera.position = pose.position  # first: viser moves look_at along with it
            camera.look_at = pose.look_at
            camera.up_direction = pose.up

    def update(self, readout: Readout) -> None:
        if self.view == "Close-up":  # the close-up follows the fingertip
            self.look("Close-up")

    def sync(self) -> None:
        self.scale.value = f"{100 * self.host.view.arrow_m_per_n:g} cm"


class LegendPanel(Panel):
    """What the colours and shapes of the 3D scene mean."""

    title = "Legend"

    def add(self, gui: viser.GuiApi) -> None:
        self.bar = gui.add_image(tension_bar(self.station.scene.limits), label="Cable tension")
        self.text = gui.add_markdown("")
        self.sync()

    def sync(self) -> None:
        lim = self.station.scene.limits
        self.bar.image = tension_bar(lim)
        self.text.content = (
            f"Cables: blue at t_min {lim.t_min:.2f} N to red at t_max {lim.t_max:.2f} N; "
            "**grey** at t_min (slack), **magenta** at t_max (saturated).  \n"
            f"Arrows: **orange** desired, **green** rendered force; 1 N = "
            f"{100 * self.host.view.arrow_m_per_n:g} cm.  \n"
            "Blue **tetrahedron** B1B2B3P: only forces pointing into it can be rendered.  \n"
            "**Projection** (Figs. 4-5): from P along the desired force to y = 0; its point "
            "is **green** inside the base triangle (renderable), **red** outside."
        )


class LoopPanel(Panel):
    """The servo loop's health: rate, jitter, stale samples, link, faults."""

    title = "Loop"
    per_device = True

    def add(self, gui: viser.GuiApi) -> None:
        self.text = gui.add_markdown("starting...")

    def update(self, readout: Readout) -> None:
        if self.text.content != readout.loop_text:
            self.text.content = readout.loop_text


class SessionsPanel(Panel):
    """The recordings: this session's (an instructor starts and stops it) and the earlier
    ones, each opened in the session viewer (`tchi_web.app.viewer`) in a new tab."""

    title = "Sessions"
    expanded = False

    def add(self, gui: viser.GuiApi) -> None:
        self.status = gui.add_markdown("")
        self.record = gui.add_checkbox("Record this session", self.station.recording is not None)
        self.record.on_update(self._toggle)
        self.pick = gui.add_dropdown("Recording", self._names() or ("(none yet)",))
        self.open = gui.add_button("Open in the viewer")
        self.open.on_click(self._open)
        self.link = gui.add_markdown("")
        self.controls = [self.record]
        self.sync()

    def _names(self) -> tuple[str, ...]:
        folder = self.station.recordings
        if not folder.is_dir():
            return ()
        files = sorted(folder.glob("*.tchi"), key=lambda p: -p.stat().st_mtime)
        return tuple(p.name for p in files)

    def _toggle(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        try:
            if self.record.value:
                self.station.start_recording()
            else:
                self.station.stop_recording()
        except TchiError as exc:
            self.client.add_notification("Cannot record", str(exc), color="red")
            self.host.sync_widgets()

    def _open(self, event: viser.GuiEvent) -> None:
        name = self.pick.value
        try:
            url = self.host.open_in_viewer(self.station.recordings / name)
        except TchiError as exc:
            self.client.add_notification("Cannot open", str(exc), color="red")
            return
        self.link.content = f"**[Open {name} in the viewer]({url})** (a new tab)"

    def sync(self) -> None:
        rec = self.station.recording
        self.record.value = rec is not None
        if rec is not None:
            self.status.content = f"Recording to `{rec.name}` in {self.station.recordings}"
        elif self.station.record_error:
            self.status.content = f"Not recording: {self.station.record_error}"
        else:
            self.status.content = (
                f"Not recording. Recordings are kept in {self.station.recordings}."
            )
        names = self._names() or ("(none yet)",)
        if tuple(self.pick.options) != names:
            self.pick.options = names


DEFAULT_PANELS: Sequence[type[Panel]] = (
    ViewPanel,
    ForcePanel,
    LegendPanel,
    PlotsPanel,
    FingertipPanel,
    RolePanel,
    DevicePanel,
    ExamplesPanel,
    WorkspacePanel,
    DesignPanel,
    LoopPanel,
    SessionsPanel,
)
"""The panels of every browser, top to bottom."""


def extension_panels() -> tuple[type[Panel], ...]:
    """The panel classes that installed packages name in the ``tchi_web.panels`` entry point
    group, in the order of the packages (``tchi-web serve`` and ``train`` add them below their
    own panels).

    Raises:
        TchiError: an entry point that does not name a `Panel` subclass.
    """
    panels = []
    for found in load_entry_points("tchi_web.panels"):
        if not (isinstance(found, type) and issubclass(found, Panel)):
            raise TchiError(f"the tchi_web.panels entry point {found!r} is not a Panel subclass")
        panels.append(found)
    return tuple(panels)
