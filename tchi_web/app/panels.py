"""The GUI panels of the app: one class per folder of a browser's control panel.

Every browser gets its own instance of each panel class in `DEFAULT_PANELS` (or the ``panels``
given to `TchiApp`), all of them showing the device that browser picked (`Browser.device`: the
View panel's selector, where the scene has several). A panel is typed against `Host` (what it
needs of the app: the station, the 3D scene and the viser-side actions), never the app itself.
It holds its typed viser handles and answers four calls:

- `Panel.add` builds its widgets inside its folder; the widgets that change shared state go in
  ``self.controls`` (disabled until the browser unlocks the instructor role);
- `Panel.sync` puts the station's state back into its widgets (after any change, after a
  viewer's refused edit, and when its browser picks another device); it reads the station
  only, never a file or the results store;
- `Panel.update` shows a `Readout` (read-outs at 5 Hz);
- `Panel.plot` redraws plots from the station's history (2 Hz).

A new panel is one subclass of `Panel` added to the app's panels, or, from an installed
package, named by a ``tchi_web.panels`` entry point (`extension_panels`).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np
import viser
import viser.uplot

from tchi_web.app.station import (
    QUANTITIES,
    DeviceState,
    Display,
    History,
    Station,
)
from tchi_web.app.view import VIEWS, SceneView, View, camera_pose, tension_bar, tour_caption
from tchi_web.core import STRATEGIES, SingularPoseError, Strategy, TchiError, VecLike, map_force
from tchi_web.core.extensions import load_entry_points
from tchi_web.design.judge import Judgement
from tchi_web.design.report import report_html
from tchi_web.haptics.scene import DeviceSlot

__all__ = [
    "DEFAULT_PANELS",
    "Browser",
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


def verdict_text(d: Display, slot: DeviceSlot) -> str:
    """The force read-out of a device's display state (``slot``: its settings): both verdicts
    and why they differ, L/x0/z0 (eqs. 16-17), each tension against the limits, the capacity
    margin, the mapping."""
    check = d.check
    assert check is not None
    limits = slot.limits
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
            asked = slot.placement.to_device_vector(d.desired)
            where = f"capacity margin {d.force_set.margin(asked):+.3f} N"
        else:  # outside: the true distance, to the nearest renderable force (a facet's plane
            # can understate it many times over near an edge or vertex of the set)
            try:
                pl = slot.placement
                at, asked = pl.to_device(d.position), pl.to_device_vector(d.desired)
                gap = map_force(slot.geometry, at, asked, limits, "nearest").error
                where = f"outside the force set by {gap:.3f} N (to the nearest renderable force)"
            except SingularPoseError:
                where = "on the base plane: no force is renderable"
        lines.append(f"{where}, inscribed ball {d.force_set.inscribed_radius:.2f} N")
    lines.append(
        f"rendered ({slot.strategy}): "
        + ", ".join(f"{f:+.2f}" for f in d.rendered)
        + " N; cables "
        + ", ".join(f"{t:.2f}" for t in d.tensions)
        + " N"
    )
    return "  \n".join(lines)


@dataclass
class Browser:
    """One browser's GUI: its client, the device its panels show (its pick among the scene's
    devices, the View panel's selector) and its panels."""

    client: viser.ClientHandle
    device: int = 0
    panels: list[Panel] = field(default_factory=list)


class Overlays(Protocol):
    """What an instructor draws over the scene in every browser (`tchi_web.app.server` has
    the implementation): a workspace slice and its legend, and the skin coloured by a device's
    design study margin."""

    legend: str
    margin: int | None

    def compute_slice(
        self, device: int, direction: np.ndarray, y: float, quantity: str, progress: Any, done: Any
    ) -> None:
        """Draw a workspace slice of device number ``device`` (on a worker thread)."""
        ...

    def clear_slice(self) -> None: ...

    def show_margin(self, device: int | None) -> None:
        """Colour the skin by device number ``device``'s design study margin (None: stop)."""
        ...


class Host(Protocol):
    """What a panel needs of the app (`tchi_web.app.server.TchiApp` is one): the station, the
    3D scene, and the actions that touch viser."""

    station: Station
    view: SceneView

    @property
    def overlays(self) -> Overlays:
        """The workspace slice and the design margin drawn over the scene."""
        ...

    def refuse(self, event: viser.GuiEvent) -> bool:
        """True (and the widgets put back) when the edit is not an instructor's."""
        ...

    def sync_widgets(self) -> None:
        """Every browser's widgets show the station's state."""
        ...

    def pick(self, browser: Browser, device: int) -> None:
        """``browser``'s panels show device number ``device`` from now on."""
        ...

    def is_instructor(self, client: viser.ClientHandle | None) -> bool: ...

    def unlock(self, client: viser.ClientHandle, token: str) -> bool:
        """Unlock the instructor role for ``client`` if ``token`` is right."""
        ...

    def set_fingertip(self, device: int, position: VecLike) -> None: ...

    def set_arrow_scale(self, m_per_n: float) -> None: ...

    def open_in_viewer(self, path: str | Path) -> str: ...


class Readout:
    """What the panels show of one device at one read-out instant; each text is computed once
    per read-out, however many browsers show it."""

    def __init__(self, device: DeviceState, display: Display):
        self.device, self.display = device, display

    @cached_property
    def force_text(self) -> str:
        """The force panel's read-out: both verdicts and why they differ, L/x0/z0, each
        tension against the limits, the mapping, the reason. While palpating, between
        touches it holds the last contact's verdict (for `VERDICT_HOLD_S`) instead of
        flickering to "no force"."""
        d, device = self.display, self.device
        if d.check is None:
            return "The fingertip is on the base plane y = 0: no force can be rendered."
        now = time.monotonic()
        if np.any(d.desired):
            text = verdict_text(d, device.slot)
            device.last_verdict = (now, text)
            return text
        held = device.last_verdict
        if device.force_source == "contact" and held and now - held[0] < VERDICT_HOLD_S:
            return f"*Last contact, {now - held[0]:.1f} s ago:*  \n{held[1]}"
        return (
            "**No force desired** (free space): taut cables cannot render zero; the finger "
            "feels the bias force A·t_min = " + ", ".join(f"{f:+.2f}" for f in d.rendered) + " N"
        )

    @cached_property
    def loop_text(self) -> str:
        """The loop panel's read-out: the loop's rate and jitter of the last seconds, and the
        device's link, faults and clearance."""
        device = self.device
        process = device.station.process
        periods = process.recent_periods(TIMING_WINDOW_S)
        if len(periods) > 10:
            jitter = np.abs(periods - process.period) * 1e3
            twice = 2 * process.period
            timing = (
                f"{len(periods) / periods.sum():.1f} Hz of the asked {1 / process.period:g}, "
                f"jitter p50 {np.percentile(jitter, 50):.3f} ms, p99 "
                f"{np.percentile(jitter, 99):.3f} ms, {int(np.sum(periods > twice))} periods "
                f"over two ({twice * 1e3:g} ms; last {TIMING_WINDOW_S:g} s)"
            )
        else:
            timing = "starting"
        loop, st = process.stats, device.link.stats
        d, asked = device.link.clearance_m, device.station.scene.clearance_m
        clearance = (
            f"  \ncables {1e3 * d:.1f} mm from the other device's "
            f"({1e3 * asked:g} mm asked{'; TOO CLOSE' if d < asked else ''})"
            if np.isfinite(d)
            else ""
        )
        lost = st.link_lost or loop.link_lost
        return (
            f"{timing}{clearance}  \npriority {loop.priority or '?'}; stale samples "
            f"{st.stale}; link {'LOST' if lost else 'ok'}; faults "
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
        host: the app (see `Host`). browser: its browser (`Browser`). client: the browser's
            viser client. controls: the instructor-only widgets.
    """

    title: ClassVar[str]
    expanded: ClassVar[bool] = True

    def __init__(self, host: Host, browser: Browser):
        self.host, self.browser, self.client = host, browser, browser.client
        self.controls: list[Any] = []

    @property
    def station(self) -> Station:
        return self.host.station

    @property
    def device(self) -> DeviceState:
        """The device the browser's panels show (`Browser.device`)."""
        return self.host.station.devices[self.browser.device]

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
        """Show the station's state (of the browser's device) in the widgets."""

    def update(self, readout: Readout) -> None:  # noqa: B027
        """Show a read-out of the browser's device (5 Hz)."""

    def plot(self, history: History) -> None:  # noqa: B027
        """Redraw plots from the browser's device's recent history (2 Hz)."""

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
    """The device's parameters: base lengths, tension limits, pulley radius, as the servo
    process drives it, and why it took something other than the last edit."""

    title = "Device"

    def add(self, gui: viser.GuiApi) -> None:
        slot = self.device.slot
        g, lim, hw = slot.geometry, slot.limits, slot.hardware
        self.lx = gui.add_number("Lx (m)", g.lx, min=0.1, max=5.0, step=0.01)
        self.lz = gui.add_number("Lz (m)", g.lz, min=0.1, max=5.0, step=0.01)
        self.t_min = gui.add_number("t_min (N)", lim.t_min, min=0.0, max=50.0, step=0.01)
        self.t_max = gui.add_number(
            "t_max (N)", round(lim.t_max, 3), min=0.1, max=100.0, step=0.001
        )
        self.pulley = gui.add_number(
            "Pulley radius (m)", hw.pulley_radius_m, min=0.002, max=0.1, step=0.001
        )
        self.answer = gui.add_markdown("")
        self.controls = [self.lx, self.lz, self.t_min, self.t_max, self.pulley]
        for control in self.controls:
            control.on_update(self._changed)

    def _changed(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        try:
            if event.target in (self.lx, self.lz):
                self.device.set_geometry(self.lx.value, self.lz.value)
            else:
                self.device.set_limits(self.t_min.value, self.t_max.value, self.pulley.value)
        except ValueError as exc:  # a TensionLimits, HardwareSpec or Geometry that cannot be
            self.client.add_notification("Invalid value", str(exc), color="red")
            self.host.sync_widgets()

    def sync(self) -> None:
        device = self.device
        slot = device.slot
        g, lim, hw = slot.geometry, slot.limits, slot.hardware
        self.lx.value, self.lz.value = g.lx, g.lz
        self.t_min.value, self.t_max.value = round(lim.t_min, 3), round(lim.t_max, 3)
        self.pulley.value = hw.pulley_radius_m
        said = f"*The device's answer: {device.note}.*" if device.note else ""
        if self.answer.content != said:
            self.answer.content = said


class FingertipPanel(Panel):
    """Where the fingertip is and what drives it; the instructor moves the hand."""

    title = "Fingertip"

    def add(self, gui: viser.GuiApi) -> None:
        self.source = gui.add_markdown("")
        self.position = gui.add_vector3("Position (m)", _mm(self.device.slot.start), step=0.001)
        self.position.on_update(self._moved)
        self.resume = gui.add_button("Resume the scripted session")
        self.resume.on_click(self._resume)
        self.controls = [self.position, self.resume]
        self.sync()

    def _moved(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.host.set_fingertip(self.browser.device, self.position.value)

    def _resume(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.device.resume_script()

    def sync(self) -> None:
        script = self.device.script
        self.source.content = f"Source: {SOURCES.get(script or '', '**device**')}"
        self.resume.visible = script in ("push", "palpate")

    def update(self, readout: Readout) -> None:
        """The fields follow the fingertip, unless an instructor is typing a point."""
        if not self.host.is_instructor(self.client) or not self.device.hand_held:
            self.position.value = _mm(readout.display.position)


class ForcePanel(Panel):
    """The desired force (contact or typed), the strategy, and the feasibility read-out."""

    title = "Force"

    def add(self, gui: viser.GuiApi) -> None:
        device = self.device
        self.source = gui.add_dropdown(
            "Desired force", ("contact", "typed"), initial_value=device.force_source
        )
        typed = device.typed_force
        self.typed = gui.add_vector3(
            "Typed force (N)", (float(typed[0]), float(typed[1]), float(typed[2])), step=0.05
        )
        self.strategy = gui.add_dropdown("Strategy", STRATEGIES, initial_value=device.slot.strategy)
        self.force_set = gui.add_checkbox("Show force set", device.show_force_set)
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
        check = self.device.set_force(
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
        device = self.device
        self.source.value = device.force_source
        self.typed.value = _mm(device.typed_force)
        self.strategy.value = device.slot.strategy
        self.force_set.value = device.show_force_set

    def update(self, readout: Readout) -> None:
        if self.readout.content != readout.force_text:
            self.readout.content = readout.force_text


class ExamplesPanel(Panel):
    """The guided tour of the paper's three examples on the browser's device, each explained,
    and the way back."""

    title = "Paper examples"

    def add(self, gui: viser.GuiApi) -> None:
        self.caption = gui.add_markdown(tour_caption(self.station))
        self.buttons = [gui.add_button(f"Example {k}") for k in (1, 2, 3)]
        for k, button in enumerate(self.buttons, start=1):
            button.on_click(lambda event, k=k: self._example(event, k))
        self.back = gui.add_button("Back to the scene")
        self.back.on_click(self._back)
        self.controls = [*self.buttons, self.back]

    def _example(self, event: viser.GuiEvent, k: int) -> None:
        if self.refused(event):
            return
        self.station.show_paper_example(k, self.browser.device)

    def _back(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.station.back_to_the_scene()

    def sync(self) -> None:
        caption = tour_caption(self.station)
        if self.caption.content != caption:
            self.caption.content = caption


class PlotsPanel(Panel):
    """The paper's Figure 7 panels, live: position, rendered force and tensions."""

    title = "Plots (last 5 s)"  # open: a chart laid out in a closed folder stays empty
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
    """A workspace slice of the browser's device: feasibility or force capacity over a plane
    of fingertip positions."""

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
        self.host.overlays.clear_slice()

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
        self.host.overlays.compute_slice(
            self.browser.device,
            direction,
            float(self.y.value),
            self.quantity.value,
            self._progress,
            self._done,
        )

    def _progress(self, fraction: float) -> None:
        self.progress.value = 100.0 * fraction

    def _done(self, message: str) -> None:
        self.progress.visible = False
        self.go.disabled = not self.host.is_instructor(self.client)
        self.client.add_notification("Workspace", message, color="blue", auto_close_seconds=5.0)

    def sync(self) -> None:
        legend = self.host.overlays.legend
        self.legend.visible = self.clear.visible = bool(legend)
        self.legend.content = legend


class DesignPanel(Panel):
    """The design study of the browser's device as it stands: a push of `DESIGN_PUSH_N` along
    the skin normal at every skin point of the back, beside the PHANToM Premium 3.0; the skin
    coloured by its margin; the whole report, with its sensitivity table, to save."""

    title = "Design"
    expanded = False
    TABLES: ClassVar[dict[int, tuple[Any, str]]] = {}
    """Each device's (by its number) newest study and its table, made once for every
    browser."""
    HIDDEN = ("workspace radius", "cost")
    """Rows the panel leaves to the report (unknown for the TCHI, or a bill to fill in)."""

    def add(self, gui: viser.GuiApi) -> None:
        self.table = gui.add_markdown("")
        self.show = gui.add_checkbox("Colour the skin by the margin", False)
        self.show.on_update(self._show)
        self.save = gui.add_button("Save the report")
        self.save.on_click(self._save)
        self.controls = [self.show]
        self.sync()

    def _show(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.host.overlays.show_margin(self.browser.device if self.show.value else None)
        self.host.sync_widgets()

    def _save(self, event: viser.GuiEvent) -> None:
        """The report of the device as it stands, with the sensitivity table (a few seconds
        more than the panel's study)."""
        device, client = self.device, event.client
        if client is None or self.station.scene.anatomy is None:
            return
        client.add_notification("Design", "Computing the report...", auto_close_seconds=3.0)
        study = device.judged(with_sensitivity=True)
        label = f" ({device.label})" if device.label else ""
        page = report_html(study, title=f"TCHI design report: {self.station.scene.title}{label}")
        client.send_file_download("tchi-design-report.html", page.encode())

    def sync(self) -> None:
        """The study of the device as it stands, once computed (the app computes it on its
        worker when a setting changes, `TchiApp.study`); meanwhile a note that it is."""
        self.show.value = self.host.overlays.margin == self.browser.device
        if self.station.scene.anatomy is None:
            self.table.content = "The design study needs a scene with the back."
            self.show.visible = self.save.visible = False
            return
        study = self.device.design_known()
        table = self._table(study) if study is not None else None
        if table is None:
            table = "*The study of the device as it stands is being computed...*"
        if self.table.content != table:
            self.table.content = table

    def _table(self, study: Judgement) -> str:
        kept = DesignPanel.TABLES.get(self.browser.device)
        if kept is not None and kept[0] is study:
            return kept[1]
        label = self.device.label or "this device"
        lines = [
            f"{study.task.name.capitalize()}, {len(study.task.points)} points.",
            "",
            f"| | {label} | PHANToM 3.0 |",
            "| --- | --- | --- |",
        ]
        for row in study.rows:
            if row.figure not in self.HIDDEN:
                tchi, phantom = row.cells()
                lines.append(f"| {row.figure} | {tchi} | {phantom} |")
        lines += ["", *(f"**{o.name}**: {o.verdict}." for o in study.objects)]
        DesignPanel.TABLES[self.browser.device] = (study, "\n".join(lines))
        return DesignPanel.TABLES[self.browser.device][1]


class ViewPanel(Panel):
    """The device this browser's panels show (a selector where the scene has several), camera
    presets for this browser, labels, and the arrows' scale (a view, not a change: anyone may
    use it)."""

    title = "View"

    def add(self, gui: viser.GuiApi) -> None:
        self.view: View = self.host.view.default_view
        names = self.station.scene.device_names
        self.pick = gui.add_dropdown(
            "Device", names, initial_value=names[self.browser.device], visible=any(
                d.label for d in self.station.devices
            )
        )  # fmt: skip
        self.pick.on_update(self._picked)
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

    def _picked(self, event: viser.GuiEvent) -> None:
        if event.client is not None:
            self.host.pick(self.browser, self.station.scene.device_names.index(self.pick.value))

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
        shown = [self.device] if view == "Close-up" else self.station.devices
        tips = [d.slot.start if d.display is None else d.display.position for d in shown]
        pose = camera_pose(
            view, self.station.scene, np.array(tips), width_px=width, height_px=height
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
        self.pick.value = self.device.name


class LegendPanel(Panel):
    """What the colours and shapes of the 3D scene mean."""

    title = "Legend"

    def add(self, gui: viser.GuiApi) -> None:
        self.bar = gui.add_image(tension_bar(self.device.limits), label="Cable tension")
        self.text = gui.add_markdown("")
        self.limits = self.device.limits
        self.sync()

    def sync(self) -> None:
        lim = self.device.limits
        if lim != self.limits:
            self.bar.image = tension_bar(lim)
            self.limits = lim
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
    """The servo loop's health: rate, jitter, and the device's stale samples, link, faults."""

    title = "Loop"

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
        self.pick = gui.add_dropdown("Recording", self._names())
        self.open = gui.add_button("Open in the viewer")
        self.open.on_click(self._open)
        self.link = gui.add_markdown("")
        self.controls = [self.record]
        self.sync()

    def _names(self) -> tuple[str, ...]:
        """The folder's recordings as the station last listed them (no I/O here)."""
        return self.station.recording_names or ("(none yet)",)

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
        names = self._names()
        if tuple(self.pick.options) != names:
            self.pick.options = names


DEFAULT_PANELS: tuple[type[Panel], ...] = (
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
