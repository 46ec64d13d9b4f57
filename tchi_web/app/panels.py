"""The GUI panels of the app: one class per folder of a browser's control panel.

Every browser gets its own instance of each panel class in `DEFAULT_PANELS` (or the ``panels``
given to `TchiApp`). A panel holds its typed viser handles and answers four calls:

- `Panel.add` builds its widgets inside its folder; the widgets that change shared state go in
  ``self.controls`` (disabled until the browser unlocks the instructor role);
- `Panel.sync` puts the app's shared state back into its widgets (after any change, and after a
  viewer's refused edit);
- `Panel.update` shows a `Frame` (read-outs at 5 Hz);
- `Panel.plot` redraws plots from the app's history (2 Hz).

A new panel is one subclass of `Panel` added to the app's panels.
"""

from __future__ import annotations

import secrets
from abc import ABC, abstractmethod
from collections.abc import Sequence
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import viser
import viser.uplot

from tchi_web.app.view import FORCE_SCALE_M_PER_N, Display
from tchi_web.core import STRATEGIES, Strategy

if TYPE_CHECKING:
    from tchi_web.app.server import History, TchiApp

__all__ = [
    "DEFAULT_PANELS",
    "DevicePanel",
    "ExamplesPanel",
    "FingertipPanel",
    "ForcePanel",
    "Frame",
    "LoopPanel",
    "Panel",
    "PlotsPanel",
    "RolePanel",
    "WorkspacePanel",
]

SOURCES = {  # what drives the fingertip, by simulated script
    "hold": "**simulated** (drag /tchi/target to move the hand)",
    "push": "**simulated**, the paper's Figure 7 push (drag /tchi/target to take the hand)",
    "palpate": "**simulated student** palpating the 12 sites and the midline, over and over "
    "(drag /tchi/target to take the hand)",
}
QUANTITIES = ("feasible", "largest force", "inscribed radius", "condition number")
TIMING_WINDOW_S = 2.0
"""The loop panel's timing figures cover the last this many seconds."""
PLOT_COLOURS = ("#d62728", "#2ca02c", "#1f77b4")


class Frame:
    """What the panels show at one read-out instant; each text is computed once per frame,
    however many browsers show it."""

    def __init__(self, app: TchiApp, display: Display):
        self.app, self.display = app, display

    @cached_property
    def force_text(self) -> str:
        """The force panel's read-out: verdicts, L/x0/z0, tensions, mapping, the reason."""
        d, scene = self.display, self.app.scene
        check, limits = d.check, scene.limits
        if check is None:
            return "The fingertip is on the base plane y = 0: no force can be rendered."
        desired = bool(np.any(d.desired))
        if not desired:
            head = (
                "**No force desired** (free space): taut cables cannot render zero; "
                "the finger feels the bias force A·t_min"
            )
        else:
            verdict = "feasible" if check.projection_feasible else "NOT feasible"
            head = (
                f"**{'Feasible' if check.feasible else 'NOT feasible'}** "
                f"(paper's projection test, eq. 20: {verdict})"
            )
        lines = [head]
        if np.isfinite(check.L):
            lines.append(
                f"L = {check.L:+.3f} m, x0 = {check.x0:+.3f} m, z0 = {check.z0:+.3f} m (eqs. 16-17)"
            )
        if desired:
            for i, t in enumerate(check.tensions, start=1):
                ok = limits.t_min <= t <= limits.t_max
                lines.append(f"t{i} = {t:+.3f} N {'pass' if ok else 'FAIL'}")
        if d.force_set is not None:
            lines.append(
                f"capacity margin {d.force_set.margin(d.desired):+.3f} N, "
                f"inscribed ball {d.force_set.inscribed_radius:.2f} N"
            )
        lines.append(
            f"rendered ({scene.strategy}): "
            + ", ".join(f"{f:+.2f}" for f in d.rendered)
            + " N; cables "
            + ", ".join(f"{t:.2f}" for t in d.tensions)
            + " N"
        )
        if check.reason and desired:
            lines.append(f"Why: {check.reason}")
        lines.append(
            f"Arrows: {1 / FORCE_SCALE_M_PER_N:.0f} N per m (orange desired, green rendered)"
        )
        return "  \n".join(lines)

    @cached_property
    def loop_text(self) -> str:
        """The loop panel's read-out: rate and jitter of the last seconds, link, faults."""
        loop = self.app.loop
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
        return (
            f"{timing}  \npriority {st.priority or '?'}; stale samples {st.stale}; "
            f"link {'LOST' if st.link_lost else 'ok'}; faults "
            f"{', '.join(st.faults) or 'none'}"
        )


class Panel(ABC):
    """One folder of one browser's GUI (see the module docstring).

    Attributes:
        title: the folder's title. expanded: open when the page loads.
        app: the app. client: the browser. controls: the instructor-only widgets.
    """

    title: ClassVar[str]
    expanded: ClassVar[bool] = True

    def __init__(self, app: TchiApp, client: viser.ClientHandle):
        self.app, self.client = app, client
        self.controls: list[Any] = []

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
        """Show the app's shared state in the widgets."""

    def update(self, frame: Frame) -> None:  # noqa: B027
        """Show a read-out frame (5 Hz)."""

    def plot(self, history: History) -> None:  # noqa: B027
        """Redraw plots from the recent history (2 Hz)."""

    def refused(self, event: viser.GuiEvent) -> bool:
        """True when the edit behind ``event`` is not allowed (see `TchiApp.refuse`)."""
        return self.app.refuse(event)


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
        if not secrets.compare_digest(self.token.value.strip(), self.app.token):
            event.client.add_notification(
                "Wrong token",
                "The instructor token is printed where tchi-web serve was started.",
                color="red",
            )
            return
        self.token.value = ""
        self.app.grant_instructor(event.client)

    def set_instructor(self, instructor: bool) -> None:
        if instructor:
            self.role.content = "**Instructor**: controls unlocked."


class DevicePanel(Panel):
    """The device's parameters: base lengths, tension limits, pulley radius."""

    title = "Device"

    def add(self, gui: viser.GuiApi) -> None:
        g, lim, hw = self.app.scene.geometry, self.app.scene.limits, self.app.scene.hardware
        self.lx = gui.add_number("Lx (m)", g.lx, min=0.1, max=5.0, step=0.01)
        self.lz = gui.add_number("Lz (m)", g.lz, min=0.1, max=5.0, step=0.01)
        self.t_min = gui.add_number("t_min (N)", lim.t_min, min=0.0, max=50.0, step=0.01)
        self.t_max = gui.add_number("t_max (N)", lim.t_max, min=0.1, max=100.0, step=0.1)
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
                self.app.set_geometry(self.lx.value, self.lz.value)
            else:
                self.app.set_limits(self.t_min.value, self.t_max.value, self.pulley.value)
        except ValueError as exc:  # a TensionLimits or Geometry that cannot be
            self.client.add_notification("Invalid value", str(exc), color="red")
        self.app.sync_widgets()

    def sync(self) -> None:
        g, lim, hw = self.app.scene.geometry, self.app.scene.limits, self.app.scene.hardware
        self.lx.value, self.lz.value = g.lx, g.lz
        self.t_min.value, self.t_max.value = lim.t_min, lim.t_max
        self.pulley.value = hw.pulley_radius_m


class FingertipPanel(Panel):
    """Where the fingertip is and what drives it; the instructor moves the hand."""

    title = "Fingertip"

    def add(self, gui: viser.GuiApi) -> None:
        script = self.app.script
        self.source = gui.add_markdown(f"Source: {SOURCES.get(script or '', '**device**')}")
        start = self.app.scene.start
        self.position = gui.add_vector3(
            "Position (m)", (float(start[0]), float(start[1]), float(start[2])), step=0.001
        )
        self.position.on_update(self._moved)
        self.controls = [self.position]
        if script in ("push", "palpate"):
            self.resume = gui.add_button("Resume the scripted session")
            self.resume.on_click(self._resume)
            self.controls.append(self.resume)

    def _moved(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.app.set_fingertip(self.position.value)

    def _resume(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        self.app.resume_script()

    def update(self, frame: Frame) -> None:
        if not self.app.is_instructor(self.client):
            p = frame.display.position
            self.position.value = (float(p[0]), float(p[1]), float(p[2]))


class ForcePanel(Panel):
    """The desired force (contact or typed), the strategy, and the feasibility read-out."""

    title = "Force"

    def add(self, gui: viser.GuiApi) -> None:
        app = self.app
        self.source = gui.add_dropdown(
            "Desired force", ("contact", "typed"), initial_value=app.force_source
        )
        typed = app.typed_force
        self.typed = gui.add_vector3(
            "Typed force (N)", (float(typed[0]), float(typed[1]), float(typed[2])), step=0.05
        )
        self.strategy = gui.add_dropdown("Strategy", STRATEGIES, initial_value=app.scene.strategy)
        self.force_set = gui.add_checkbox("Show force set", app.show_force_set)
        self.controls = [self.source, self.typed, self.strategy, self.force_set]
        for control in self.controls:
            control.on_update(self._changed)
        self.xray = None
        if app.view.skin is not None:
            self.xray = gui.add_checkbox("See-through skin", False)
            self.xray.on_update(self._xray)
        self.readout = gui.add_markdown("")

    def _changed(self, event: viser.GuiEvent) -> None:
        if self.refused(event):
            return
        strategy: Strategy = self.strategy.value  # type: ignore[assignment]
        self.app.set_force(
            source=self.source.value,
            typed=self.typed.value,
            strategy=strategy,
            show_force_set=self.force_set.value,
            notify=self.client,
        )

    def _xray(self, event: viser.GuiEvent) -> None:
        """Anyone may look through the skin at the spine (a view, not a change)."""
        if event.client is not None and self.xray is not None:
            self.app.view.see_through(bool(self.xray.value))

    def sync(self) -> None:
        app = self.app
        self.source.value = app.force_source
        t = app.typed_force
        self.typed.value = (float(t[0]), float(t[1]), float(t[2]))
        self.strategy.value = app.scene.strategy
        self.force_set.value = app.show_force_set

    def update(self, frame: Frame) -> None:
        if self.readout.content != frame.force_text:
            self.readout.content = frame.force_text


class ExamplesPanel(Panel):
    """The guided tour of the paper's three examples."""

    title = "Paper examples"

    def add(self, gui: viser.GuiApi) -> None:
        self.caption = gui.add_markdown(
            self.app.scene.caption
            or "A guided tour of the paper's three examples at L = (0.4, 0.6, 1.0) m."
        )
        self.buttons = [gui.add_button(f"Example {k}") for k in (1, 2, 3)]
        for k, button in enumerate(self.buttons, start=1):
            button.on_click(lambda event, k=k: self._example(event, k))
        self.controls = list(self.buttons)

    def _example(self, event: viser.GuiEvent, k: int) -> None:
        if self.refused(event):
            return
        self.app.show_paper_example(k)


class PlotsPanel(Panel):
    """The paper's Figure 7 panels, live: position, rendered force and tensions."""

    title = "Plots (last 5 s)"
    expanded = False
    SERIES: ClassVar[tuple[tuple[str, tuple[str, str, str]], ...]] = (
        ("Fingertip position (m)", ("x", "y", "z")),
        ("Rendered force (N)", ("fx", "fy", "fz")),
        ("Cable tensions (N)", ("t1", "t2", "t3")),
    )

    def add(self, gui: viser.GuiApi) -> None:
        self.plots = []
        for title, labels in self.SERIES:
            series = (
                viser.uplot.Series(label="t (s)"),
                *(
                    viser.uplot.Series(label=label, stroke=colour, width=2)
                    for label, colour in zip(labels, PLOT_COLOURS, strict=True)
                ),
            )
            data = tuple(np.zeros(2) for _ in range(4))
            self.plots.append(gui.add_uplot(data, series, title=title, aspect=2.0))

    def plot(self, history: History) -> None:
        if len(history.t) < 2:
            return
        t = history.t - history.t[-1]
        for handle, block in zip(
            self.plots, (history.position, history.rendered, history.tensions), strict=True
        ):
            handle.data = (t, block[:, 0], block[:, 1], block[:, 2])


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
        self.controls = [self.direction, self.y, self.quantity, self.go]
        self.go.on_click(self._compute)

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
        self.app.compute_workspace(
            direction, float(self.y.value), self.quantity.value, self._progress, self._done
        )

    def _progress(self, fraction: float) -> None:
        self.progress.value = 100.0 * fraction

    def _done(self, message: str) -> None:
        self.progress.visible = False
        self.go.disabled = not self.app.is_instructor(self.client)
        self.client.add_notification("Workspace", message, color="blue", auto_close_seconds=5.0)


class LoopPanel(Panel):
    """The servo loop's health: rate, jitter, stale samples, link, faults."""

    title = "Loop"

    def add(self, gui: viser.GuiApi) -> None:
        self.text = gui.add_markdown("starting...")

    def update(self, frame: Frame) -> None:
        if self.text.content != frame.loop_text:
            self.text.content = frame.loop_text


DEFAULT_PANELS: Sequence[type[Panel]] = (
    RolePanel,
    DevicePanel,
    FingertipPanel,
    ForcePanel,
    ExamplesPanel,
    PlotsPanel,
    WorkspacePanel,
    LoopPanel,
)
"""The panels of every browser, top to bottom."""
