"""Follow an expert on the training page: the case's reference recording drawn as ghost
fingertips with a trail a second ahead, and optional haptic guidance towards them.

`Follower` (one per station, shared by every browser) reads a case's reference from the results
store (`Store.reference_of`; `tchi-web reference` or the viewer marks one), and for each of the
station's devices sends its finger's path to the servo process (`SetGuide`, 100 samples a
second): the servo process moves the ghost on the expert's clock, or waits for the student
("wait" pace), and adds the guidance pull (gain set by the instructor, 0: ghosts only) to the
contact force before the feasibility filter. The page draws each ghost where the servo process
says it is (`DeviceLink.guidance`) and the share of the guidance's impulse the cables could
render: a cable device only pulls along its cables, so the rest is said, not faked.

The guidance fades over a student's sessions of a case: the instructor sets the first
session's gain and over how many sessions it fades to none (`faded_gain`, counting the student's
stored follow sessions of the case). When the student stops, the followed stretch of the
station's recording is measured (`technique`) and compared with the reference
(`compare_fingers`), shown in the page and stored (`Store.add_follow`) with the gain and the
share of the guidance the cables rendered. `recorded_comparison` is the same comparison for an
exam of a case with a reference (`tchi_web.app.exam.Examiner`).

`FollowPanel` (every browser): the student's name or ID, the case (those with a reference),
the pace, the guidance gain and its fading (instructors), Follow, Feel the expert (the device
leads the finger along the expert's path at the strongest gain and the expert's pace, as the
VHB's playback did), Stop, and the status with the last session's figures.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any, Protocol, cast

import numpy as np
import viser

from tchi_web.app.panels import Host, Panel
from tchi_web.core import TchiError
from tchi_web.devices.guidance import PACES, Pace
from tchi_web.devices.process import SetGuide
from tchi_web.devices.recording import read_recording
from tchi_web.training.exam import UNITS, unit_name
from tchi_web.training.store import Store
from tchi_web.training.technique import (
    FADE_SESSIONS,
    FollowResult,
    Trace,
    compare_fingers,
    comparison_text,
    faded_gain,
    technique,
    technique_text,
)

if TYPE_CHECKING:
    from tchi_web.app.station import Station

__all__ = [
    "GHOST_GREEN",
    "PATH_HZ",
    "TRAIL_S",
    "FollowHost",
    "FollowPanel",
    "Follower",
    "recorded_comparison",
    "recorded_traces",
]

GHOST_GREEN = (40, 190, 120)
PATH_HZ = 100.0
"""The reference path goes to the servo process at this many samples a second."""
TRAIL_S = 1.0
"""The ghost's trail shows this much of the path ahead, s."""
GAIN_MAX_N_PER_M = 300.0


class FollowHost(Host, Protocol):
    server: viser.ViserServer
    follower: Follower | None


def _sites(station: Station) -> dict[str, np.ndarray]:
    anatomy = station.scene.anatomy
    if anatomy is None:
        return {}
    return {unit_name(u): anatomy.segment_point(*u)[0] for u in UNITS}


def recorded_traces(station: Station, since_s: float) -> list[Trace]:
    """Each device's finger from the station's recording under way, from loop time
    ``since_s`` (s) on ([] when not recording, or with under 2 rows since)."""
    if station.recording is None:
        return []
    try:
        recording = read_recording(station.recording)
        traces = []
        for k, device in enumerate(station.devices):
            rows = recording.finger(k).data
            traces.append(Trace.from_rows(rows[rows["t"] >= since_s], device.name))
    except (OSError, TchiError, KeyError, IndexError):
        return []
    return traces


def recorded_comparison(
    station: Station, traces: list[Trace], store: Store, case_name: str
) -> dict[str, Any]:
    """``traces`` (`recorded_traces`) against ``case_name``'s reference (`compare_fingers`,
    with ``reference``: its recording); {} without a reference, traces or back."""
    reference = store.reference_of(case_name)
    sites = _sites(station)
    if reference is None or not traces or not sites:
        return {}
    try:
        recording = read_recording(reference.recording)
        theirs = [Trace.from_rows(recording.finger(k).data) for k in range(len(traces))]
        figures = compare_fingers(traces, theirs, sites)
    except (OSError, TchiError, KeyError, IndexError):
        return {}
    return {**figures, "reference": reference.recording}


class Follower:
    """The station's follow mode (see the module docstring)."""

    def __init__(self, host: FollowHost, store: Store):
        self.host, self.store = host, store
        self.case: str | None = None
        self.client_id: int | None = None
        self.student = ""
        self.pace: Pace = "expert"
        self.gain_n_per_m = 100.0
        """The instructor's gain for a student's first session of a case, N/m."""
        self.fade_sessions = FADE_SESSIONS
        """The guidance fades to none over this many sessions (0: it does not fade)."""
        self.session_gain_n_per_m = 0.0
        """The gain of the session under way (after fading), N/m."""
        self.feel = False
        self.last: FollowResult | None = None
        """The last stopped session's figures."""
        self._since_s = 0.0  # loop time the session began, s
        self._started = 0.0  # s since the epoch
        self.paths: list[tuple[np.ndarray, np.ndarray]] = []
        self.message = ""
        api = host.server.scene
        n = len(host.station.devices)
        self.ghosts = [
            api.add_icosphere(
                f"/follow/ghost{k}", radius=0.009, color=GHOST_GREEN, opacity=0.55, visible=False
            )
            for k in range(n)
        ]
        self.trails = [
            api.add_line_segments(
                f"/follow/trail{k}",
                points=np.zeros((1, 2, 3)),
                colors=GHOST_GREEN,
                thickness=0.003,
                visible=False,
            )
            for k in range(n)
        ]

    def cases(self) -> tuple[str, ...]:
        """The cases with a reference, by name."""
        return tuple(r.case_name for r in self.store.references())

    @property
    def following(self) -> bool:
        return self.case is not None

    def start(
        self,
        client: viser.ClientHandle,
        case: str,
        pace: Pace,
        *,
        feel: bool = False,
        student: str = "",
    ) -> None:
        """``student`` (kept in the store when named) follows ``case``'s reference in
        ``client``'s browser, at ``pace``; ``feel``: "Feel the expert", the device leading the
        finger along the expert's path (the strongest guidance, the expert's pace), as the VHB's
        playback did."""
        station = self.host.station
        reference = self.store.reference_of(case)
        if reference is None:
            raise TchiError(f"{case} has no reference: mark one (tchi-web reference)")
        recording = read_recording(reference.recording)
        devices = station.devices
        if len(recording.devices) != len(devices):
            raise TchiError(
                f"the reference of {case} has {len(recording.devices)} finger(s), this "
                f"station {len(devices)}"
            )
        paths = []
        for k in range(len(devices)):
            rows = recording.finger(k).data
            t = np.asarray(rows["t"], float) - float(rows["t"][0])
            keep = np.searchsorted(t, np.arange(0.0, t[-1], 1.0 / PATH_HZ))
            points = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)[keep].astype(float)
            paths.append((t[keep], points))
        student = student.strip()
        done = self._sessions_done(student, case)  # asked before the lock is taken
        with station.lock:
            self.paths, self.case, self.student = paths, case, student
            self.pace = "expert" if feel else pace
            self.feel = feel
            self.client_id = client.client_id
            self.session_gain_n_per_m = faded_gain(self.gain_n_per_m, done, self.fade_sessions)
            self._since_s = station.process.time_s or 0.0
            self._started = time.time()
            self._send()
            what = "feeling" if feel else "following"
            station.note("follow", f"{what} the reference of {case} ({self.pace})", case=case)
        self.host.sync_widgets()

    @property
    def gain_now(self) -> float:
        """The guidance's gain in use, N/m: the session's (faded), or the strongest to feel."""
        return GAIN_MAX_N_PER_M if self.feel else self.session_gain_n_per_m

    def _send(self) -> None:
        gain = self.gain_now
        for device, (t, points) in zip(self.host.station.devices, self.paths, strict=True):
            device.link.send(
                SetGuide(
                    tuple(float(v) for v in t),
                    tuple((float(p[0]), float(p[1]), float(p[2])) for p in points),
                    gain_n_per_m=gain,
                    damping_ns_per_m=2.0 if gain > 0 else 0.0,
                    pace=self.pace,
                )
            )

    def set_gain(self, gain_n_per_m: float, fade_sessions: int | None = None) -> None:
        """The instructor's guidance gain for a first session, N/m (0: ghosts only), and over
        how many sessions it fades; a session under way takes the new gain at once."""
        if not (math.isfinite(gain_n_per_m) and 0 <= gain_n_per_m <= GAIN_MAX_N_PER_M):
            raise TchiError(f"guidance gain must be 0-{GAIN_MAX_N_PER_M:g} N/m")
        if fade_sessions is not None and not 0 <= fade_sessions <= 20:
            raise TchiError(f"fade sessions must be 0-20, got {fade_sessions}")
        with self.host.station.lock:
            self.gain_n_per_m = float(gain_n_per_m)
            if fade_sessions is not None:
                self.fade_sessions = int(fade_sessions)
            if self.following:
                done = self._sessions_done(self.student, self.case)
                self.session_gain_n_per_m = faded_gain(self.gain_n_per_m, done, self.fade_sessions)
                self._send()  # the ghost starts again from the reference's start
        self.host.sync_widgets()

    def _sessions_done(self, student: str, case: str | None) -> int:
        """The student's stored follow sessions of the case (0 without a name: nothing
        fades)."""
        return len(self.store.follows_of(student, case)) if student else 0

    def stop(self) -> None:
        """End the session: the guidance goes; the followed stretch is measured, compared with
        the reference and (for a named student, not to feel) stored."""
        station = self.host.station
        with station.lock:
            if not self.following:
                return
            share = self._share()  # read before the guide goes: then it is published no more
            for device in station.devices:
                device.link.send(SetGuide((), ()))
            for handle in (*self.ghosts, *self.trails):
                handle.visible = False
            case, since = cast("str", self.case), self._since_s
            self.case, self.client_id, self.message = None, None, ""
        traces = recorded_traces(station, since)
        sites = _sites(station)
        result = FollowResult(
            student=self.student,
            case_name=case,
            started=self._started,
            duration_s=max((tr.duration_s for tr in traces), default=0.0),
            gain_n_per_m=self.gain_now,
            pace=self.pace,
            guidance_share=share,
            technique=technique(traces, sites).figures() if traces and sites else {},
            comparison=recorded_comparison(station, traces, self.store, case),
        )
        if self.student and not self.feel:
            self.store.add_follow(result)
        self.last = result
        self.host.sync_widgets()

    def _share(self) -> float | None:
        """The share of the guidance's impulse the cables rendered, over the devices."""
        asked = rendered = 0.0
        for device in self.host.station.devices:
            g = device.link.guidance()
            if g is not None:
                asked, rendered = asked + g["asked_ns"], rendered + g["rendered_ns"]
        return rendered / asked if asked > 0 else None

    def tick(self) -> None:
        """One published state (under the app's lock): each ghost where the servo process
        has it, its trail, and the guidance's rendered share."""
        if not self.following:
            return
        parts = []
        for k, device in enumerate(self.host.station.devices):
            g = device.link.guidance()
            if g is None:
                continue
            self.ghosts[k].position = g["ghost"]
            self.ghosts[k].visible = True
            t, points = self.paths[k]
            ahead = np.linspace(g["clock_s"], min(g["clock_s"] + TRAIL_S, t[-1]), 12)
            trail = np.stack([np.interp(ahead, t, points[:, i]) for i in range(3)], axis=1)
            self.trails[k].points = np.stack([trail[:-1], trail[1:]], axis=1)
            self.trails[k].visible = True
            share = g["share"]
            rendered = "-" if share is None else f"{share:.0%}"
            parts.append(
                f"ghost at {g['clock_s']:.1f} of {t[-1]:.1f} s; guidance rendered {rendered} "
                f"of its impulse ({g['rendered_ns']:.2f} of {g['asked_ns']:.2f} N·s)"
            )
        self.message = "; ".join(parts)

    def status_text(self) -> str:
        if not self.following:
            if self.last is None:
                return "Choose a case with a reference and press **Follow the expert**."
            return self.last_text()
        if self.feel:
            return f"Feeling **{self.case}**: the device leads the finger. {self.message}"
        gain = self.session_gain_n_per_m
        told = f"guidance {gain:.0f} N/m" if gain > 0 else "ghosts only"
        return f"Following **{self.case}** ({self.pace} pace, {told}): {self.message}"

    def last_text(self) -> str:
        """The last stopped session: its gain, the rendered share, technique and comparison."""
        r = self.last
        assert r is not None
        share = "-" if r.guidance_share is None else f"{r.guidance_share:.0%}"
        kept = f" (kept for {r.student})" if r.student and not self.feel else ""
        lines = [
            f"**Followed {r.case_name}** for {r.duration_s:.1f} s{kept}: guidance "
            f"{r.gain_n_per_m:.0f} N/m, {share} of it rendered.",
            technique_text(r.technique),
            comparison_text(r.comparison) or "No comparison: the station was not recording.",
        ]
        return "  \n".join(lines)


class FollowPanel(Panel):
    """Follow an expert (see the module docstring)."""

    title = "Follow the expert"
    expanded = False
    host: FollowHost

    def add(self, gui: viser.GuiApi) -> None:
        follower = self.host.follower
        assert follower is not None
        self.follower = follower
        self.student = gui.add_text("Follower (name or ID)", "")
        self.case = gui.add_dropdown("Reference", follower.cases() or ("-",))
        self.pace = gui.add_dropdown("Pace", PACES, initial_value="expert")
        self.gain = gui.add_slider(
            "Guidance (N/m)", 0.0, GAIN_MAX_N_PER_M, 10.0, follower.gain_n_per_m
        )
        self.gain.on_update(self._gain)
        self.fade = gui.add_slider("Fades over (sessions)", 0, 20, 1, follower.fade_sessions)
        self.fade.on_update(self._gain)
        self.controls += [self.gain, self.fade]
        self.follow = gui.add_button("Follow the expert")
        self.follow.on_click(self._follow)
        self.feel = gui.add_button("Feel the expert")
        self.feel.on_click(lambda event: self._follow(event, feel=True))
        self.stop = gui.add_button("Stop following")
        self.stop.on_click(lambda _: follower.stop())
        self.status = gui.add_markdown(follower.status_text())
        self.sync()

    def _follow(self, event: viser.GuiEvent, *, feel: bool = False) -> None:
        if event.client is None:
            return
        cases = self.follower.cases()
        if tuple(self.case.options) != (cases or ("-",)):
            self.case.options = cases or ("-",)
        if self.case.value not in cases:
            event.client.add_notification(
                "Follow", "No case has a reference yet (tchi-web reference).", color="yellow"
            )
            return
        try:
            pace = cast("Pace", self.pace.value)
            self.follower.start(
                event.client, self.case.value, pace, feel=feel, student=self.student.value
            )
        except TchiError as exc:
            event.client.add_notification("Follow", str(exc), color="red")

    def _gain(self, event: viser.GuiEvent) -> None:
        if self.host.refuse(event):
            return
        try:
            self.follower.set_gain(float(self.gain.value), int(self.fade.value))
        except TchiError as exc:
            if event.client is not None:
                event.client.add_notification("Follow", str(exc), color="red")

    def sync(self) -> None:
        f = self.follower
        self.follow.disabled = self.feel.disabled = f.following
        self.stop.disabled = not f.following
        if self.gain.value != f.gain_n_per_m:
            self.gain.value = f.gain_n_per_m
        if self.fade.value != f.fade_sessions:
            self.fade.value = f.fade_sessions
        self.status.content = f.status_text()

    def update(self, readout) -> None:
        text = self.follower.status_text()
        if self.status.content != text:
            self.status.content = text
