"""The session viewer: a recording in the browser, scrubbed, played, compared, exported.

`RecordingViewer` is a viser server over recordings (``.tchi``). Each browser plays its own copy:
its own 3D scene, drawn by the live app's `SceneView` (the same ``/tchi/...`` and
``/scene/...`` nodes), and its own timeline, so a class can each review a session at their own
pace. Every browser can view; deleting a recording needs the instructor token.

What a browser gets:

- **Timeline**: play and pause, speed 0.1x to 10x, a time slider marked with the events, a step
  of one tick either way, the previous or next event, and a range (it loops when asked; the
  trail, the plots and the exports follow it).
- **Events**: contact start and end, infeasible desired forces, saturated cables, faults, stale
  samples, mode changes, training trials and answers (`tchi_web.devices.review.find_events`).
- ``/viewer/trail``: the fingertip's path over the range where it touched, on the skin,
  coloured by normal force from blue (0 N) through green to red (`TRAIL_MAX_N`).
- **Plots**: the paper's Figure 7 panels (position, rendered force, tensions) over the range,
  min/max per pixel (`envelope`), with a cursor at the timeline's time.
- **At the cursor**: the live app's force read-out (tensions with pass or fail, L, x0, z0, the
  reason when infeasible) and the recorded row's own flags.
- **Compare**: a second recording, its fingertip (``/compare/fingertip``, purple), its trail and
  its curves (dashed), aligned at the start, at the first contact or at the first trial.
- **Technique**: the first device's press forces, pressing speed and segment-sides pressed
  (`tchi_web.training.technique`); with a comparison, this recording against it as an expert's
  reference (coverage, force error after dynamic time warping, peak ratio, order agreement) and
  the two force profiles aligned, in one plot.
- **Export** the range as CSV, MCAP or one self-contained HTML file of the 3D replay
  (`export_html`).
"""

from __future__ import annotations

import contextlib
import io
import secrets
import socket
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Literal, cast

import numpy as np
import viser
import viser.uplot

from tchi_web.app.panels import PLOT_COLOURS, verdict_text
from tchi_web.app.view import Display, Lighting, SceneView, camera_pose, check_lighting
from tchi_web.core import TchiError, check_force
from tchi_web.devices.recording import (
    Recording,
    RecordingError,
    device_labels,
    device_paths,
    notes_path,
    read_recording,
    recorded_scene,
    recordings_dir,
    tick_of,
)
from tchi_web.devices.review import (
    EVENT_KINDS,
    NOTED,
    Event,
    column_envelopes,
    columns,
    export_mcap,
    find_events,
    normal_force,
)
from tchi_web.haptics.objects import SceneError
from tchi_web.haptics.scene import DeviceSlot, Scene
from tchi_web.training.cases import CASES, load_case
from tchi_web.training.exam import UNITS, unit_name
from tchi_web.training.store import Store, open_store
from tchi_web.training.technique import Trace, compare, technique

__all__ = [
    "EXPORT_FORMATS",
    "SPEEDS",
    "ClientPlayer",
    "ExportFormat",
    "RecordingViewer",
    "Review",
    "export_html",
    "export_recording",
    "plot_curves",
    "trail",
    "trail_paths",
]

SPEEDS = (0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)
"""Playback speeds, times real time."""
UPDATE_HZ = 30.0
"""A playing browser's scene is moved this many times a second."""
PLOT_BUCKETS = 400
"""Buckets (about one per pixel) of a plot's min/max decimation."""
PLOT_PLAYING_HZ = 4.0
"""While playing, the plots' cursor moves this many times a second."""
TRAIL_SEGMENTS = 20_000
"""At most this many segments of trail are drawn (the range's rows, evenly thinned)."""
TRAIL_LIFT_M = 0.0015
"""The trail is drawn this far off the skin, m, so that the skin does not hide it."""
TRAIL_MAX_N = 2.0
"""The trail's colour ramp ends (red) at this normal force, N."""
TRAIL_RAMP = ((0, 70, 230), (0, 170, 70), (230, 20, 20))
"""The trail's colours at 0 N, half `TRAIL_MAX_N` and `TRAIL_MAX_N`: blue, green, red."""
MARKED_EVENTS = 60
"""The time slider marks at most this many events (the rarer kinds first)."""
LISTED_EVENTS = 500
MAX_HTML_S = 120.0
"""The viewer's HTML export covers at most this much of a review, s (one update per frame)."""
COMPARE_COLOUR = (150, 60, 220)
Align = Literal["start", "first contact", "first trial"]
ALIGNS: tuple[Align, ...] = ("start", "first contact", "first trial")
SERIES = (
    ("Fingertip position (m)", ("x", "y", "z")),
    ("Rendered force (N)", ("fr_x", "fr_y", "fr_z")),
    ("Cable tensions (N)", ("t1", "t2", "t3")),
)


@dataclass
class Review:
    """One device's rows of an opened recording: its rows (mapped from the file), times from
    their first row (s), the scene it was run on with every device as recorded
    (`recorded_scene`), and the device's number in it. A recording's first device's review
    holds the others' (`fingers`). Its `events` are found on first use, so that the first
    frame can be drawn before the whole file is scanned."""

    recording: Recording
    scene: Scene
    t: np.ndarray
    index: int = 0
    scene_note: str = ""
    others: list[Review] = field(default_factory=list)
    """The other devices' reviews (the recording's rows of each, `Recording.finger`)."""
    whole: Recording | None = None
    """Every device's rows, as the file holds them (what the exports write)."""

    @property
    def source(self) -> Recording:
        """The recording as read, every device's rows (what the exports write)."""
        return self.whole if self.whole is not None else self.recording

    @property
    def slot(self) -> DeviceSlot:
        """The device's settings as recorded."""
        return self.scene.devices[self.index]

    @property
    def device(self) -> str:
        """How the pages name the device: "" when the recording has one, else its name."""
        return device_labels(self.scene.device_names)[self.index]

    @classmethod
    def open(cls, path: str | Path) -> Review:
        """Open ``path``; raises `RecordingError` (one line) when it is not a readable
        recording or has no rows. It is the first device's review, the others in `others`."""
        recording = read_recording(path)
        if len(recording) == 0:
            raise RecordingError(f"{path}: the recording has no rows")
        scene, note = recorded_scene(recording.meta)
        reviews = []
        for k, slot in enumerate(scene.devices):
            finger = recording.finger(k)
            if len(finger) == 0:
                raise RecordingError(f"{path}: the recording has no rows of {slot.name}")
            t = np.asarray(finger.data["t"], dtype=float) - float(finger.data["t"][0])
            reviews.append(cls(finger, scene, t, k, note, whole=recording))
        reviews[0].others = reviews[1:]
        return reviews[0]

    @property
    def fingers(self) -> list[Review]:
        """Every device's review, this one first."""
        return [self, *self.others]

    @cached_property
    def events(self) -> list[Event]:
        """The events (`find_events`) of every device, their times from the first row, s (a
        device's own named first in the text where there are several; the notes once)."""
        t0 = float(self.recording.data["t"][0])
        found = []
        for k, review in enumerate(self.fingers):
            for e in find_events(review.recording, t_max=review.slot.limits.t_max):
                if k and e.kind in NOTED:
                    continue  # the notes are the session's, read with the first device
                if review.device and e.kind not in NOTED:
                    e = replace(e, text=f"{review.device}: {e.text}")
                found.append(e)
        found.sort(key=lambda e: (e.t, EVENT_KINDS.index(e.kind)))
        return [
            replace(e, t=e.t - t0, end_t=None if e.end_t is None else e.end_t - t0) for e in found
        ]

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    @property
    def name(self) -> str:
        return self.recording.name

    def row_at(self, t: float) -> int:
        """The last row at or before ``t`` (s from the start)."""
        return int(np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 1))

    def rows(self, t_from: float, t_to: float) -> slice:
        lo = int(np.searchsorted(self.t, t_from, side="left"))
        return slice(lo, max(lo + 1, int(np.searchsorted(self.t, t_to, side="right"))))

    def position(self, k: int) -> np.ndarray:
        r = self.recording.data[k]
        return np.array([r["x"], r["y"], r["z"]], dtype=float)

    def display(self, k: int) -> Display:
        """The 3D scene's state at row ``k`` (as the live app computes it, from the row's
        tick: `tick_of`)."""
        step = tick_of(self.recording.data[k], self.recording.meta.get("objects", [""])).step
        p, desired = np.array(step.position), np.array(step.desired)
        slot = self.slot
        pl = slot.placement
        try:
            check = check_force(
                slot.geometry, pl.to_device(p), pl.to_device_vector(desired), slot.limits
            )
        except TchiError:  # on the base plane
            check = None
        return Display(p, desired, np.array(step.rendered), np.array(step.tensions), check, None)

    def first(self, align: Align) -> float:
        """When the alignment event happens, s from the start (0 when it never does)."""
        kind = {"first contact": "contact start", "first trial": "trial"}.get(align)
        return next((e.t for e in self.events if e.kind == kind), 0.0) if kind else 0.0

    def readout(self, k: int) -> str:
        """The read-out at row ``k``: the recorded row's flags, then the force panel's text."""
        tick = tick_of(self.recording.data[k], self.recording.meta.get("objects", [""]))
        s = tick.step
        contact = (
            f"touching {s.object or '?'} ({s.layer or '?'}), {1e3 * s.depth:.1f} mm deep"
            if s.in_contact
            else "free"
        )
        flags = [
            f"**t = {self.t[k]:.3f} s** (row {k + 1:,} of {len(self.t):,}); {contact}; mode "
            f"{tick.mode}",
            (
                "recorded: free space, no force desired; "
                if not any(s.desired)
                else f"recorded: {'feasible' if s.feasible else 'NOT feasible'} as desired; "
            )
            + f"faults 0x{tick.faults:x}; "
            + ("no fresh sample (t_min commanded)" if tick.seq == 0 else f"sample {tick.seq}"),
        ]
        d = self.display(k)
        if not np.any(d.desired):
            force = "No force desired (free space)."
        elif d.check is None:
            force = "The fingertip is on the base plane y = 0: no force can be rendered."
        else:
            force = verdict_text(d, self.slot)
        return "  \n".join(flags) + "  \n" + force


def trail_paths(scene: Scene) -> list[str]:
    """Where each device's trail is drawn: ``/viewer/trail`` under its `device_paths` name
    (``/viewer/trail`` alone, ``/viewer/trail/left_thumb`` among several)."""
    return ["/viewer/trail" + path[len("/tchi") :] for path in device_paths(scene.device_names)]


def trail(review: Review, rows: slice, colour: tuple[int, int, int] | None = None):
    """Segments (M, 2, 3) m and colours (M, 2, 3) of the path where it touched, on the skin
    (the proxy, lifted `TRAIL_LIFT_M`), thinned to `TRAIL_SEGMENTS`; by normal force from
    blue to red, or all ``colour``."""
    d = review.recording.data
    n = rows.stop - rows.start
    stride = max(1, -(-n // TRAIL_SEGMENTS))
    picked = np.arange(rows.start, rows.stop, stride)
    if len(picked) < 2:
        return np.zeros((0, 2, 3)), np.zeros((0, 2, 3), dtype=np.uint8)
    p = columns(review.recording, ("x", "y", "z"), picked)
    proxy = columns(review.recording, ("proxy_x", "proxy_y", "proxy_z"), picked)
    out = proxy - p  # the skin's outward normal, where the finger sinks in
    depth = np.linalg.norm(out, axis=1, keepdims=True)
    p = proxy + TRAIL_LIFT_M * np.where(depth > 1e-6, out / np.maximum(depth, 1e-12), 0.0)
    touching = np.asarray(d[picked]["in_contact"]).astype(bool)
    keep = touching[:-1] & touching[1:]
    segments = np.stack([p[:-1], p[1:]], axis=1)[keep]
    if colour is not None:
        colours = np.broadcast_to(np.array(colour, dtype=np.uint8), (len(segments), 2, 3))
        return segments, np.ascontiguousarray(colours)
    force = normal_force(review.recording, picked[:-1][keep])
    s = np.clip(force / TRAIL_MAX_N, 0.0, 1.0)[:, None]
    low, mid, high = (np.array(c, dtype=float) for c in TRAIL_RAMP)
    rgb = np.where(s < 0.5, low + 2 * s * (mid - low), mid + (2 * s - 1) * (high - mid))
    colours = np.repeat(rgb.astype(np.uint8)[:, None, :], 2, axis=1)
    return segments, colours


def plot_curves(
    review: Review,
    t_from: float,
    t_to: float,
    *,
    compare: Review | None = None,
    offset: float = 0.0,
    buckets: int = PLOT_BUCKETS,
) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """Each Figure 7 plot's times (s) and series over ``t_from``..``t_to`` (s from the start),
    min/max per bucket (`column_envelopes`); a comparison's three series follow, sampled at
    ``t + offset``."""
    rows = review.rows(t_from, t_to)
    t0 = float(review.recording.data["t"][0])
    names = [n for _, group in SERIES for n in group]
    x, values = column_envelopes(review.recording, names, buckets, rows)
    x = x - t0  # s from the start
    picked = None
    if compare is not None:  # the comparison's rows at the same instants (2 x buckets rows)
        at = np.searchsorted(compare.t, x + offset, side="right") - 1
        picked = compare.recording.data[np.clip(at, 0, len(compare.t) - 1)]
    out = []
    for _, group in SERIES:
        ys = [values[n] for n in group]
        if picked is not None:
            ys += [np.asarray(picked[n], dtype=float) for n in group]
        out.append((x, ys))
    return out


class ClientPlayer:
    """One browser's playback: its scene, its timeline and panels (see the module docstring)."""

    def __init__(
        self,
        viewer: RecordingViewer,
        client: viser.ClientHandle,
        review: Review,
        compare: Review | None = None,
    ):
        self.viewer, self.client, self.review = viewer, client, review
        self.cursor = 0.0  # s from the start
        self.playing = False
        self.speed = 1.0
        self.range = (0.0, review.duration_s)
        self.looping = False
        self.compare = compare
        self.offset = 0.0  # compare time - our time, s (aligned at the start)
        self.instructor = False
        self._last_plot = 0.0
        self.lock = threading.RLock()  # the GUI's callbacks and the play thread both move it
        self._build()

    # ---------------------------------------------------------------- build
    def _build(self) -> None:
        s, client = self.review, self.client
        self.view = SceneView(
            client, s.scene, draggable=False, show_force_set=False, lighting=self.viewer.lighting
        )
        for k, review in enumerate(s.fingers):  # the first frame, before the events are found
            self.view.update(k, review.display(0))
        self.compare_tip = client.scene.add_icosphere(
            "/compare/fingertip", radius=0.009, color=COMPARE_COLOUR, visible=False
        )
        gui = client.gui
        gui.configure_theme(titlebar_content=None, control_width="large")
        meta = s.recording.meta
        notes = [n for n in (s.recording.warning, s.scene_note) if n]
        gui.add_markdown(
            f"**{s.name}**: {s.duration_s:.3f} s, {len(s.t):,} rows, "
            f"{len(s.events)} events  \nscene {meta.get('title', '?')}, device "
            f"{meta.get('device', '?')}" + "".join(f"  \n*{n}*" for n in notes)
        )
        with gui.add_folder("Timeline"):
            self._add_timeline(gui)
        with gui.add_folder("At the cursor"):
            self.readout = gui.add_markdown("")
        self.plot_folders = [
            gui.add_folder(f"Plots: {r.device}" if r.device else "Plots") for r in s.fingers
        ]
        """Each device's plots' folder; the first device's plots carry a comparison's."""
        self.plots: list[list[viser.GuiUplotHandle]] = [[] for _ in s.fingers]
        with gui.add_folder("Recordings"):
            self._add_recordings(gui)
        self.technique_folder = gui.add_folder(
            "Technique", expand_by_default=self.compare is not None
        )
        with self.technique_folder:
            self.technique_text = gui.add_markdown("")
            self.aligned: viser.GuiUplotHandle | None = None
            ReferenceMarker(self, gui)
        with gui.add_folder("Export the range", expand_by_default=False):
            for label, kind in (("CSV", "csv"), ("MCAP", "mcap"), ("HTML replay", "html")):
                button = gui.add_button(f"Export {label}")
                button.on_click(lambda event, kind=kind: self._export(event, kind))
        self._add_plots()
        self._draw_trails()
        self._show_technique()
        self.seek(0.0)

    def _show_technique(self) -> None:
        """The Technique folder anew (`technique_view`): the figures, and with a comparison
        the two force profiles aligned by the warping."""
        text, aligned = technique_view(self.review, self.compare)
        if self.aligned is not None:
            self.aligned.remove()
            self.aligned = None
        if aligned is not None:
            with self.technique_folder:
                self.aligned = self.client.gui.add_uplot(
                    aligned,
                    (
                        viser.uplot.Series(label="warping step"),
                        viser.uplot.Series(label="reference (N)", stroke="#7b3294", width=1.5),
                        viser.uplot.Series(label="this recording (N)", stroke="#0072B2", width=1.5),
                    ),
                    scales={"x": viser.uplot.Scale(time=False, auto=True)},
                    title="Force profiles aligned by dynamic time warping",
                    aspect=2.0,
                )
        self.technique_text.content = text

    def _add_timeline(self, gui: viser.GuiApi) -> None:
        s = self.review
        self.clock = gui.add_markdown("")
        step = float(np.median(np.diff(s.t))) if len(s.t) > 1 else 0.001
        self.tick_s = step
        end = max(s.duration_s, step)
        self.slider = gui.add_slider(
            "Time (s)", min=0.0, max=end, step=step, initial_value=0.0, marks=self._marks()
        )
        self.slider.on_update(self._scrubbed)
        self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
        self.play.on_click(lambda _: self.set_playing(not self.playing))
        self.steps = gui.add_button_group("Step", ("◀ tick", "tick ▶", "◀ event", "event ▶"))
        self.steps.on_click(self._step)
        labels = tuple(f"{v:g}x" for v in SPEEDS)
        self.speed_pick = gui.add_dropdown("Speed", labels, initial_value="1x")
        self.speed_pick.on_update(lambda _: self._set_speed())
        self.range_slider = gui.add_multi_slider(
            "Range (s)", min=0.0, max=end, step=step, initial_value=(0.0, end)
        )
        self.range_slider.on_update(self._range_changed)
        self.loop_box = gui.add_checkbox("Loop the range", False)
        self.loop_box.on_update(lambda e: setattr(self, "looping", self.loop_box.value))
        listed = s.events[:LISTED_EVENTS]
        self.event_labels = ["(jump to an event)"] + [
            f"{e.t:.3f} s {e.kind}: {e.text}" for e in listed
        ]
        self.event_pick = gui.add_dropdown("Events", self.event_labels)
        self.event_pick.on_update(self._event_picked)
        counts: dict[str, int] = {}
        for e in s.events:
            counts[e.kind] = counts.get(e.kind, 0) + 1
        gui.add_markdown(", ".join(f"{k} {v}" for k, v in counts.items()) or "no events")

    def _add_recordings(self, gui: viser.GuiApi) -> None:
        s = self.review
        names = [p.name for p in self.viewer.files()] or [s.name]
        self.pick = gui.add_dropdown(
            "Recording", names, initial_value=s.name if s.name in names else names[0]
        )
        self.open_button = gui.add_button("Open")
        self.open_button.on_click(self._open)
        self.compare_pick = gui.add_dropdown(
            "Compare with",
            ("none", *names),
            initial_value=compare.name if (compare := self.compare) else "none",
        )
        self.align = gui.add_dropdown("Align", ALIGNS)
        self.compare_pick.on_update(self._compare_changed)
        self.align.on_update(self._compare_changed)
        self.token = gui.add_text("Instructor token", "")
        self.unlock = gui.add_button("Unlock instructor actions")
        self.unlock.on_click(self._unlock)
        self.delete = gui.add_button("Delete this recording", color="red", disabled=True)
        self.delete.on_click(self._delete)

    def _add_plots(self) -> None:
        """Every device's plots, anew: a comparison adds its series to the first device's."""
        gui = self.client.gui
        for k, folder in enumerate(self.plot_folders):
            for handle in self.plots[k]:
                handle.remove()
            compared = self.compare is not None and k == 0
            with folder:
                self.plots[k] = [self._add_plot(gui, title, names, compared)
                                 for title, names in SERIES]  # fmt: skip
        self._plot_data = self._curves()
        self._draw_plots()

    def _add_plot(self, gui: viser.GuiApi, title: str, names, compared: bool):
        series = [viser.uplot.Series(label="t (s)")]
        for name, colour in zip(names, PLOT_COLOURS, strict=True):
            series.append(viser.uplot.Series(label=name, stroke=colour, width=1.5))
        if compared:
            for name, colour in zip(names, PLOT_COLOURS, strict=True):
                series.append(
                    viser.uplot.Series(label=f"{name}'", stroke=colour, width=1, dash=(4.0, 3.0))
                )
        series.append(viser.uplot.Series(label="now", stroke="#222222", width=2))
        return gui.add_uplot(
            tuple(np.zeros(2) for _ in series),
            tuple(series),
            title=title,
            aspect=1.8,
            scales={"x": {"time": False}, "y": {"auto": False, "range": [0.0, 1.0]}},
            axes=({"label": "t (s)"}, {}),
            legend={"live": False},
        )

    def _marks(self) -> tuple[tuple[float, str], ...]:
        """The slider's event marks: the rarer kinds first, at most `MARKED_EVENTS`."""
        rare = [e for e in self.review.events if e.kind not in ("contact start", "contact end")]
        common = [e for e in self.review.events if e.kind == "contact start"]
        picked = (rare + common)[:MARKED_EVENTS]
        return tuple((round(e.t, 3), "") for e in sorted(picked, key=lambda e: e.t))

    # ----------------------------------------------------------------- plots
    def _curves(self) -> list[list[tuple[np.ndarray, list[np.ndarray]]]]:
        """Each device's plots' curves over the range (the first device's with the
        comparison's)."""
        return [
            plot_curves(r, *self.range, compare=self.compare if k == 0 else None,
                        offset=self.offset)
            for k, r in enumerate(self.review.fingers)
        ]  # fmt: skip

    def _draw_plots(self) -> None:
        for handles, data in zip(self.plots, self._plot_data, strict=True):
            self._draw_curves(handles, data)

    def _draw_curves(self, plots, curves) -> None:
        """Each plot's curves and the cursor's line."""
        for handle, (x, ys) in zip(plots, curves, strict=True):
            lo = min(float(np.min(y)) for y in ys)
            hi = max(float(np.max(y)) for y in ys)
            pad = 0.05 * (hi - lo) if hi > lo else 0.5
            lo, hi = lo - pad, hi + pad
            k_now = int(np.clip(np.searchsorted(x, self.cursor), 0, len(x) - 1))
            now = np.full(len(x), np.nan)
            now[k_now] = lo
            if k_now + 1 < len(x):
                now[k_now + 1] = hi
            else:
                now[k_now - 1] = hi
            handle.scales = {"x": {"time": False}, "y": {"auto": False, "range": [lo, hi]}}
            handle.data = (x, *ys, now)

    # -------------------------------------------------------------- timeline
    def seek(self, t: float) -> None:
        """Show the recording at ``t`` (s from its start, clamped to the recording)."""
        with self.lock:
            s = self.review
            self.cursor = float(np.clip(t, 0.0, s.duration_s))
            with self.client.atomic():
                for device, review in enumerate(s.fingers):
                    self.view.update(device, review.display(review.row_at(self.cursor)))
                if self.compare is not None:
                    j = self.compare.row_at(self.cursor + self.offset)
                    self.compare_tip.position = tuple(self.compare.position(j))
            self.slider.value = round(self.cursor, 6)
            self.clock.content = (
                f"**{self.cursor:.3f} s** of {s.duration_s:.3f} s"
                f" · {'playing' if self.playing else 'paused'} at {self.speed:g}x"
            )
            self.readout.content = "  \n".join(
                (f"**{r.device}**  \n" if r.device else "") + r.readout(r.row_at(self.cursor))
                for r in s.fingers
            )
            now = time.monotonic()
            if not self.playing or now - self._last_plot >= 1.0 / PLOT_PLAYING_HZ:
                self._last_plot = now
                self._draw_plots()

    def set_playing(self, playing: bool) -> None:
        with self.lock:
            self.playing = playing
            if playing and self.cursor >= self.range[1] - 1e-9:
                self.cursor = self.range[0]  # play again from the range's start
            self._show_playing()
            self.seek(self.cursor)

    def _show_playing(self) -> None:
        self.play.label = "Pause" if self.playing else "Play"
        self.play.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

    def advance(self, dt: float) -> None:
        """Move a playing timeline on by ``dt`` real seconds, times the speed; at the range's
        end it loops (when asked) or stops."""
        with self.lock:
            if not self.playing:
                return
            t = self.cursor + dt * self.speed
            a, b = self.range
            if t > b and self.looping:
                t = a + (t - a) % max(b - a, self.tick_s)
            elif t > b:
                t, self.playing = b, False
                self._show_playing()
            self.seek(t)

    def _set_speed(self) -> None:
        self.speed = float(self.speed_pick.value.rstrip("x"))
        self.seek(self.cursor)

    def _scrubbed(self, event: viser.GuiEvent) -> None:
        if event.client is not None:  # the student dragged it (not our own update)
            self.seek(float(self.slider.value))

    def _step(self, event: viser.GuiEvent) -> None:
        choice = self.steps.value
        if choice == "◀ tick":
            self.seek(self.cursor - self.tick_s)
        elif choice == "tick ▶":
            self.seek(self.cursor + self.tick_s)
        else:
            times = [e.t for e in self.review.events]
            if choice == "event ▶":
                later = [t for t in times if t > self.cursor + 1e-9]
                self.seek(later[0] if later else self.cursor)
            else:
                earlier = [t for t in times if t < self.cursor - 1e-9]
                self.seek(earlier[-1] if earlier else self.cursor)

    def _event_picked(self, event: viser.GuiEvent) -> None:
        k = self.event_labels.index(self.event_pick.value) - 1
        if k >= 0:
            self.seek(self.review.events[k].t)

    def _range_changed(self, event: viser.GuiEvent) -> None:
        a, b = (float(v) for v in self.range_slider.value)
        self.range = (min(a, b), max(a, b))
        self._plot_data = self._curves()
        self._draw_trails()
        if not self.range[0] <= self.cursor <= self.range[1]:
            self.cursor = self.range[0]
        self.seek(self.cursor)

    def _draw_trails(self) -> None:
        """The trails of the range, drawn anew (their number of segments changes)."""
        s, c = self.review, self.compare
        a, b = self.range
        for review, name in zip(s.fingers, trail_paths(s.scene), strict=True):
            self._show_trail(name, trail(review, review.rows(a, b)), 4.0)
        empty = (np.zeros((0, 2, 3)), np.zeros((0, 2, 3), dtype=np.uint8))
        rows = None if c is None else c.rows(a + self.offset, b + self.offset)
        drawn = empty if c is None or rows is None else trail(c, rows, COMPARE_COLOUR)
        self._show_trail("/compare/trail", drawn, 3.0)
        self.compare_tip.visible = c is not None

    def _show_trail(self, name: str, drawn: tuple[np.ndarray, np.ndarray], px: float) -> None:
        segments, colours = drawn
        visible = len(segments) > 0
        if not visible:  # a node of one hidden segment: the name stays in the scene
            segments, colours = np.zeros((1, 2, 3)), np.zeros((1, 2, 3), dtype=np.uint8)
        self.client.scene.add_line_segments(
            name, segments, colours, thickness=px, thickness_units="screen", visible=visible
        )

    # ---------------------------------------------------------------- review
    def set_compare(self, review: Review | None, align: Align = "start") -> None:
        """Overlay ``review`` (None: none), aligned at ``align`` in both."""
        self.compare = review
        self.offset = 0.0 if review is None else review.first(align) - self.review.first(align)
        self._add_plots()
        self._draw_trails()
        self._show_technique()
        self.seek(self.cursor)

    def _compare_changed(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        name = self.compare_pick.value
        if name == "none":
            self.set_compare(None)
            return
        try:
            review = self.viewer.review(self.viewer.path_of(name))
        except RecordingError as exc:
            self._tell("Cannot compare", str(exc))
            return
        self.set_compare(review, cast(Align, self.align.value))

    def _open(self, event: viser.GuiEvent) -> None:
        try:
            review = self.viewer.review(self.viewer.path_of(self.pick.value))
        except RecordingError as exc:
            self._tell("Cannot open", str(exc))
            return
        self.viewer.rebuild(self.client, review)

    def _unlock(self, event: viser.GuiEvent) -> None:
        if not secrets.compare_digest(self.token.value.strip(), self.viewer.token):
            self._tell("Wrong token", "The instructor token is printed where the viewer started.")
            return
        self.instructor, self.token.value = True, ""
        self.delete.disabled = False

    def _delete(self, event: viser.GuiEvent) -> None:
        if not self.instructor:
            self._tell("Instructor only", "Deleting a recording needs the instructor token.")
            return
        path = self.review.recording.path
        if path is None:
            return
        self.viewer.delete(path)
        self._tell("Deleted", f"{path.name} was deleted.", colour="blue")

    def _export(self, event: viser.GuiEvent, kind: str) -> None:
        s = self.review
        a, b = self.range
        if kind == "html" and b - a > MAX_HTML_S:
            self._tell(
                "Range too long",
                f"An HTML replay covers at most {MAX_HTML_S:g} s: narrow the range "
                f"(it is {b - a:.0f} s).",
            )
            return
        name = f"{Path(s.name).stem}_{a:.1f}-{b:.1f}s.{kind}"
        with tempfile.TemporaryDirectory(prefix="tchi-export-") as folder:
            out = Path(folder) / name
            export_recording(s, out, cast(ExportFormat, kind), a, b)
            content = out.read_bytes()
        self.client.send_file_download(name, content, save_immediately=True)

    def _tell(self, title: str, body: str, colour: str = "red") -> None:
        self.client.add_notification(title, body, color=colour, auto_close_seconds=8.0)  # type: ignore[arg-type]


class ReferenceMarker:
    """The Technique folder's "Mark as the case's reference" (instructors): the recording
    becomes the chosen bundled case's expert reference in the viewer's results store (what
    ``tchi-web reference REC --case CASE`` does), for the training page's follow mode and the
    comparisons after exams."""

    def __init__(self, player: ClientPlayer, gui: viser.GuiApi):
        self.player = player
        names = tuple(p.name for p in sorted(CASES.glob("*.toml"))) or ("-",)
        self.case = gui.add_dropdown("Case", names)
        self.by = gui.add_text("Marked by", "")
        self.button = gui.add_button("Mark as the case's reference")
        self.button.on_click(self._mark)

    def _mark(self, event: viser.GuiEvent) -> None:
        player = self.player
        if not player.instructor:
            player._tell("Instructor only", "Marking a reference needs the instructor token.")
            return
        try:
            text = player.viewer.mark_reference(
                player.review, self.case.value, marked_by=self.by.value
            )
        except TchiError as exc:
            player._tell("Not marked", str(exc))
            return
        player._tell("Reference", text, colour="blue")


def _absolute(events: list[Event], t0: float) -> list[Event]:
    return [replace(e, t=e.t + t0) for e in events]


class RecordingViewer:
    """A viser server that plays recorded sessions back in the browser (module docstring).

    Args:
        paths: the recording each new browser opens first, and a second to compare it with.
        recordings: the folder whose recordings the browsers can pick (default
            `recordings_dir`).
        host, port: where to serve (127.0.0.1 unless told otherwise).
        instructor_token: the token that allows deleting recordings and marking references
            (random if None).
        lighting: how the 3D view is lit (`Lighting`: "plain" for computers without a GPU).
        store: the results store's URL where references are marked (None: the default
            SQLite store, opened on the first mark).

    Raises:
        RecordingError: a file given is not a readable recording.
    """

    def __init__(
        self,
        paths: list[str | Path] | tuple[str | Path, ...] = (),
        *,
        recordings: str | Path | None = None,
        host: str = "127.0.0.1",
        port: int = 8081,
        instructor_token: str | None = None,
        lighting: Lighting = "image",
        store: str | None = None,
    ):
        check_lighting(lighting)  # before anything starts
        self.lighting: Lighting = lighting
        self.store_url = store
        self._store: Store | None = None
        self.folder = Path(recordings) if recordings is not None else recordings_dir()
        self.token = instructor_token or secrets.token_urlsafe(9)
        self.lock = threading.RLock()
        self._reviews: dict[Path, tuple[tuple[int, int] | None, Review]] = {}
        self.paths = [Path(p).resolve() for p in paths]
        for p in self.paths:
            self.review(p)  # a bad file is an error now, before serving
        self.players: dict[int, ClientPlayer] = {}
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        files = self.files()
        if files:  # where a browser's camera starts: the live app's default view of the scene
            scene = self.review(files[0]).scene
            view = "Student" if scene.anatomy is not None else "Device"
            pose = camera_pose(view, scene, np.array([d.start for d in scene.devices]))
            camera = self.server.initial_camera
            camera.position, camera.look_at = tuple(pose.position), tuple(pose.look_at)
            camera.up, camera.fov = tuple(pose.up), pose.fov
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._left)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play_forever, name="tchi-view", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}"

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.server.stop()

    def files(self) -> list[Path]:
        """The recordings a browser can pick: the ones given and the folder's, newest first."""
        found = []
        for p in self.folder.glob("*.tchi"):
            try:
                found.append((-p.stat().st_mtime, p.resolve()))
            except OSError:  # deleted meanwhile
                continue
        return list(dict.fromkeys([*self.paths, *(p for _, p in sorted(found))]))

    def path_of(self, name: str) -> Path:
        for p in self.files():
            if p.name == name:
                return p
        raise RecordingError(f"{name}: no such recording")

    def review(self, path: str | Path) -> Review:
        """The opened recording at ``path``, shared by the browsers; opened again when the
        file has changed (a session still being recorded has grown)."""
        path = Path(path).resolve()
        try:
            stat = path.stat()
            stamp = (stat.st_size, stat.st_mtime_ns)
        except OSError:
            stamp = None
        with self.lock:
            cached = self._reviews.get(path)
            if cached is None or cached[0] != stamp:
                self._reviews[path] = (stamp, Review.open(path))
            return self._reviews[path][1]

    def mark_reference(self, review: Review, case_name: str, *, marked_by: str = "") -> str:
        """Make ``review``'s recording the expert reference of the bundled case
        ``case_name``; what was done, said in a sentence.

        Raises:
            TchiError: no such case, a case with another number of fingers, no file, or a
                store that cannot be opened.
        """
        path = review.recording.path
        if path is None:
            raise TchiError("the recording has no file to mark")
        try:
            case = load_case(case_name)
        except SceneError as exc:
            raise TchiError(str(exc)) from None
        wanted = len(case.scene().devices)
        if len(review.fingers) != wanted:
            raise TchiError(
                f"{path.name} has {len(review.fingers)} finger(s), the case {case_name} {wanted}"
            )
        with self.lock:
            if self._store is None:
                self._store = open_store(self.store_url)
            self._store.set_reference(
                case_name,
                str(Path(path).resolve()),
                fingers=tuple(d["name"] for d in review.recording.devices),
                duration_s=review.duration_s,
                marked_by=marked_by.strip(),
            )
        return f"{path.name} is the reference of {case_name} now."

    def open(self, path: str | Path) -> Review:
        """Make ``path`` the recording new browsers open first."""
        review = self.review(path)
        self.paths = [Path(path).resolve(), *[p for p in self.paths if p != Path(path).resolve()]]
        return review

    def delete(self, path: Path) -> None:
        """Delete a recording (and its notes); browsers showing it keep their copy."""
        with self.lock:
            self._reviews.pop(path, None)
            self.paths = [p for p in self.paths if p != path]
        path.unlink(missing_ok=True)
        notes_path(path).unlink(missing_ok=True)

    def rebuild(self, client: viser.ClientHandle, review: Review) -> None:
        """Show ``review`` in ``client``'s browser (its scene and panels built anew)."""
        with self.lock:
            self.players.pop(client.client_id, None)
        client.scene.reset()
        client.gui.reset()
        player = ClientPlayer(self, client, review)
        with self.lock:
            self.players[client.client_id] = player

    def _connected(self, client: viser.ClientHandle) -> None:
        files = self.files()
        if not files:
            client.gui.add_markdown(
                f"**No recordings yet.** `tchi-web serve` records each review into "
                f"{self.folder}; `tchi-web simulate --out FILE.tchi` makes one offline."
            )
            return
        try:
            review = self.review(files[0])
        except RecordingError as exc:
            client.add_notification("Cannot open", str(exc), color="red")
            return
        compare = self.review(self.paths[1]) if len(self.paths) > 1 else None
        player = ClientPlayer(self, client, review, compare)
        with self.lock:
            self.players[client.client_id] = player

    def _left(self, client: viser.ClientHandle) -> None:
        with self.lock:
            self.players.pop(client.client_id, None)

    def _play_forever(self) -> None:
        period = 1.0 / UPDATE_HZ
        last = time.monotonic()
        errors: set[str] = set()
        while not self._stop.wait(period):
            now = time.monotonic()
            dt, last = now - last, now
            with self.lock:
                players = list(self.players.values())
            for player in players:
                try:
                    player.advance(dt)
                except Exception as exc:  # one browser's bad frame must not stop the others
                    key = f"{type(exc).__name__}: {exc}"
                    if key not in errors:
                        errors.add(key)
                        traceback.print_exc(file=sys.stderr)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def export_html(
    review: Review,
    path: str | Path,
    t_from: float = 0.0,
    t_to: float | None = None,
    *,
    fps: float = 15.0,
) -> int:
    """Write one self-contained HTML file that replays the range ``t_from``..``t_to`` (s from
    the start) of the session's 3D scene at ``fps`` frames per second, in any browser, with no
    server (viser's scene serializer and its client, inlined). Returns the frames written."""
    t_to = review.duration_s if t_to is None else min(t_to, review.duration_s)
    quiet = contextlib.redirect_stdout(io.StringIO())  # viser's banner: not for an export
    with quiet:
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        fingers = review.fingers
        view = SceneView(server, review.scene, draggable=False, show_force_set=False)
        for r, name in zip(fingers, trail_paths(review.scene), strict=True):
            segments, colours = trail(r, r.rows(t_from, t_to))
            if len(segments):
                server.scene.add_line_segments(
                    name, segments, colours, thickness=3.0, thickness_units="screen"
                )
        for k, r in enumerate(fingers):
            view.update(k, r.display(r.row_at(t_from)))
        serializer = server.get_scene_serializer()
        frames = max(1, round((t_to - t_from) * fps))
        for i in range(frames + 1):
            for k, r in enumerate(fingers):
                view.update(k, r.display(r.row_at(t_from + i / fps)))
            serializer.insert_sleep(1.0 / fps)
        Path(path).write_text(serializer.as_html())
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    return frames + 1


ExportFormat = Literal["csv", "mcap", "html"]
EXPORT_FORMATS: tuple[ExportFormat, ...] = ("csv", "mcap", "html")


def export_recording(
    review: Review,
    path: str | Path,
    kind: ExportFormat,
    t_from: float = 0.0,
    t_to: float | None = None,
    *,
    fps: float = 15.0,
) -> int:
    """Export the range ``t_from``..``t_to`` (s from the recording's start) of an opened
    recording as ``kind``: CSV rows (`Recording.to_csv`), MCAP messages with its events
    (`export_mcap`) or an HTML replay (`export_html`, ``fps`` frames per second). The one export
    of ``tchi-web export`` and the viewer's buttons; returns the rows, messages or frames
    written."""
    t0 = float(review.recording.data["t"][0])
    t_to = review.duration_s if t_to is None else t_to
    if kind == "csv":
        return review.source.to_csv(path, t0 + t_from, t0 + t_to)
    if kind == "mcap":
        events = _absolute(review.events, t0)
        return export_mcap(review.source, path, t0 + t_from, t0 + t_to, events=events)
    return export_html(review, path, t_from, t_to, fps=fps)


def _n(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.0%}"


def technique_view(
    review: Review, compare_with: Review | None
) -> tuple[str, tuple[np.ndarray, ...] | None]:
    """The first device's technique over the back's segment-sides (`technique`), and with a
    comparison this recording against it as the expert's reference (`compare`): the text, and
    the aligned profiles (warping step, reference N, this recording N) or None."""
    anatomy = review.scene.anatomy
    if anatomy is None:
        return "The scene has no back: no technique to measure.", None
    sites = {unit_name(u): anatomy.segment_point(*u)[0] for u in UNITS}
    mine = Trace.from_rows(review.recording.data)
    t = technique([mine], sites)
    lines = [
        f"Press force 10th/median/90th percentile {_n(t.force_p10_n)}/{_n(t.force_p50_n)}"
        f"/{_n(t.force_p90_n)} N, peak {t.peak_force_n:.2f} N; pressing speed (mean going in) "
        f"{_n(t.press_speed_m_s, '.3f')} m/s; {len(t.order)} segment-sides pressed."
    ]
    if compare_with is None:
        return "  \n".join(lines), None
    c = compare(mine, Trace.from_rows(compare_with.recording.data), sites)
    lines.append(
        f"Against **{compare_with.name}** as the reference: coverage {_pct(c.coverage)} "
        f"({c.covered} of {c.expert_points} pressed points within 10 mm), force error after "
        f"warping {c.force_error_rms_n:.2f} N RMS ({_pct(c.force_error_relative)} of its "
        f"peak), peak ratio {_n(c.peak_ratio)}, order agreement (Kendall's tau) "
        f"{_n(c.order_tau)}."
    )
    k = np.arange(len(c.path), dtype=float)
    aligned = (k, c.expert_profile[c.path[:, 0]], c.student_profile[c.path[:, 1]])
    return "  \n".join(lines), aligned
