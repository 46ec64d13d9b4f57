"""Palpation training in the browser: the student's task and the instructor's dashboard.

`Trainer` runs one `TrainingSession` at a time on the station (one student, every device's
finger): it hides each trial's region (sent to the servo loop, which applies it only while a
finger is off the skin, so a region never appears under a pressing finger), times the trial from
the moment every finger is off the skin, follows the fingertips, and takes the answers. What the
pages show of the results store comes from `Results`: each query's answer kept for every
browser, asked again at most once a second. Two panels show it:

- `TrainingPanel` (every browser): name or ID, practice or test, the 12 sites as buttons (and as
  clickable markers on the back), trial, time, feedback, the score, and that student's own
  past results. After a wrong practice answer the true site is highlighted and the next trial
  waits until the student has palpated it or presses Next.
- `DashboardPanel` (instructors only): the class table, one student's learning curves (Weber
  fraction, accuracy, detection time over sessions), a session's trials, CSV export and
  deleting a student's records after a confirmation.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any, Literal, Protocol, cast

import numpy as np
import viser
import viser.uplot

from tchi_web.app.exam import Examiner, ExamPanel
from tchi_web.app.follow import FollowPanel
from tchi_web.app.panels import ForcePanel, Host, Panel, RolePanel, SessionsPanel, ViewPanel
from tchi_web.core import TchiError
from tchi_web.devices.process import LoopCommand, ResetMetrics, SetRegions
from tchi_web.training.adaptive import CRITERION, Method
from tchi_web.training.course import CRITERIA, Course, Standing, standing
from tchi_web.training.session import (
    TOUCH_RADIUS_M,
    Feedback,
    Kind,
    SessionResult,
    TrainingSession,
)
from tchi_web.training.store import Store

__all__ = ["TRAINING_PANELS", "DashboardPanel", "Results", "Trainer", "TrainingPanel"]

Phase = Literal["idle", "waiting", "trial", "feedback", "finished"]
SITE_MARKER_M = 0.009
"""Radius of a site's clickable marker, m."""
PALPATED_S = 0.5
"""After a wrong answer, this long in contact at the true site counts as palpating it, s."""
IDLE_BLUE, TRUTH_GREEN, WRONG_RED = (70, 110, 230), (30, 170, 60), (220, 40, 40)
REFRESH_S = 1.0
"""The results store is asked again at most this often (s), for every browser together."""
WANTED_S = 5.0
"""A store query no page has read for this long (s) is not asked again."""


class Results:
    """The results store as the pages show it: the class table, a student's sessions, a
    session's trials, each answer kept and shared by every browser. A widget's ``sync`` only
    reads what is kept (`class_table`, `sessions_of`, `trials_of`: None until asked); the
    store is asked by `refresh`, on the app's 1 Hz timer (what another station wrote shows
    within it) and on the events that change what it holds (a session finished, a student
    deleted, the dashboard's Refresh), at most once a `REFRESH_S` for every browser together,
    for the answers some page read in the last `WANTED_S`."""

    def __init__(self, store: Store, course: Course | None = None):
        self.store, self.course = store, course
        self._kept: dict[tuple, Any] = {}
        self._wanted: dict[tuple, float] = {}  # key -> when a page last read it, monotonic s
        self._asked_at = -math.inf
        self._lock = threading.Lock()
        self.listeners: list[Callable[[], None]] = []
        """Told after a refresh that changed an answer (the panels sync then)."""

    def _get(self, *key: Any) -> Any:
        with self._lock:
            self._wanted[key] = time.monotonic()
            return self._kept.get(key)

    def class_table(self):
        return self._get("class")

    def sessions_of(self, student: str):
        return self._get("sessions", student)

    def trials_of(self, session_id: int):
        return self._get("trials", session_id)

    def exams_of(self, student: str | None):
        """A student's exams (None: everyone's)."""
        return self._get("exams", student)

    def technique_over_time(self):
        """Everyone's technique over their sessions (`Store.technique_over_time`)."""
        return self._get("technique")

    def standings(self):
        """Every student's `Standing` in the course (None: no course, or not asked yet)."""
        return None if self.course is None else self._get("standings")

    def _standings(self) -> list[Standing]:
        assert self.course is not None
        return [standing(self.store, self.course, s) for s in self.store.students()]

    def refresh(self) -> None:
        """Ask the store again for every answer a page read lately, at most once a
        `REFRESH_S`; the listeners hear of any answer that changed."""
        now = time.monotonic()
        with self._lock:
            if now - self._asked_at < REFRESH_S:
                return
            self._asked_at = now
            keys = [k for k, at in self._wanted.items() if now - at < WANTED_S]
        queries = {"class": self.store.class_table, "sessions": self.store.sessions_of,
                   "trials": self.store.trials_of, "exams": self.store.exams_of,
                   "standings": self._standings,
                   "technique": self.store.technique_over_time}  # fmt: skip
        answers = {key: queries[key[0]](*key[1:]) for key in keys}
        with self._lock:
            news = any(self._kept.get(k) != v for k, v in answers.items())
            self._kept = answers
        if news:
            for listener in list(self.listeners):
                listener()


def _chart(
    gui: viser.GuiApi, x_label: str, *lines: tuple[str, str], title: str | None = None
) -> viser.GuiUplotHandle:
    """A dashboard chart: ``x_label`` along x, one line per (label, colour); the class's lines
    (grey) dashed, so that a student's own line shows where they coincide."""
    return gui.add_uplot(
        title=title,
        data=(np.zeros(1),) * (len(lines) + 1),
        series=(
            viser.uplot.Series(label=x_label),
            *(
                viser.uplot.Series(label=label, stroke=colour, width=2, dash=(6.0, 4.0))
                if label.startswith("class")
                else viser.uplot.Series(label=label, stroke=colour, width=2)
                for label, colour in lines
            ),
        ),
        scales={"x": viser.uplot.Scale(time=False, auto=True)},
        aspect=2.0,
    )


def _node(site: str) -> str:
    return "/training/sites/" + site.replace(" ", "_")


class TrainingHost(Host, Protocol):
    """What the trainer and its panels need of the app: a panel's `Host`, the viser server (for
    the sites' clickable markers) and the trainer itself."""

    server: viser.ViserServer
    trainer: Trainer | None
    examiner: Examiner | None


class Trainer:
    """The station's training state, shared by every browser (see the module docstring)."""

    def __init__(
        self,
        host: TrainingHost,
        store: Store,
        *,
        method: Method = "staircase",
        course: Course | None = None,
    ):
        if host.station.scene.anatomy is None:
            raise TchiError("training needs a scene with the back (scenes/back.toml)")
        self.host, self.store = host, store
        self.results = Results(store, course)
        """The store as the pages show it, asked at most once a second."""
        self.results.listeners.append(host.sync_widgets)
        self.method: Method = method
        self.session: TrainingSession | None = None
        self.client_id: int | None = None  # the browser of the running session's student
        self.phase: Phase = "idle"
        self.feedback: Feedback | None = None
        self.result: SessionResult | None = None
        self.transparent = False
        self.trial_start: float | None = None  # monotonic s, once the finger is off the skin
        self._truth_touched = 0.0
        self._last_t: float | None = None
        api = host.server.scene
        self.markers: dict[str, viser.IcosphereHandle] = {}
        for site, mark in host.station.scene.anatomy.sites.items():
            skin, normal = np.asarray(mark["skin"]), np.asarray(mark["normal"])
            handle = api.add_icosphere(
                _node(site),
                radius=SITE_MARKER_M,
                color=IDLE_BLUE,
                opacity=0.6,
                position=tuple(skin + 0.004 * normal),
                visible=False,
            )
            handle.on_click(lambda event, site=site: self.answer(event.client, site))
            self.markers[site] = handle
        self.region = api.add_icosphere(
            "/training/region", radius=0.02, color=(255, 120, 0), opacity=0.45, visible=False
        )

    # ------------------------------------------------------------------ control
    def start(self, client: viser.ClientHandle, student: str, kind: Kind, method: Method) -> None:
        """``student`` starts a session in ``client``'s browser; the first trial follows."""
        with self.host.station.lock:
            if self.phase not in ("idle", "finished"):
                raise TchiError(f"a session of {self.session.student} runs on this station")  # type: ignore[union-attr]
            examiner = self.host.examiner
            if examiner is not None and examiner.phase != "idle":
                raise TchiError("an exam runs on this station: end it first")
            self.session = TrainingSession(
                self.host.station.scene,
                student=student,
                kind=kind,
                store=self.store,
                method=method,
            )
            self.client_id, self.result = client.client_id, None
            self._next()
        self.host.sync_widgets()

    def set_transparent(self, on: bool) -> None:
        """Transparent practice: the skin see-through and the hidden region shown."""
        with self.host.station.lock:
            self.transparent = bool(on) and self.session is not None and self.session.kind != "test"
            self.host.view.see_through(self.transparent)
            self._show_region()

    def _show_region(self) -> None:
        trial = None if self.session is None else self.session.trial
        if trial is not None and self.transparent:
            self.region.position = tuple(self.session.sites[trial.site])  # type: ignore[union-attr]
            self.region.visible = True
        else:
            self.region.visible = False

    def _next(self) -> None:
        session = self.session
        assert session is not None
        for handle in self.markers.values():
            handle.color, handle.visible = IDLE_BLUE, True
        self.feedback = None
        if session.finished:
            self.result = session.finish()
            self._send(SetRegions(()))
            self.phase = "finished"
            self.results.refresh()
            for handle in self.markers.values():
                handle.visible = False
            self.set_transparent(False)
            return
        trial = session.next_trial()
        self._send(SetRegions(tuple(session.scene.regions)))
        self.host.station.note(
            "trial",
            f"trial {trial.number} of {session.student}: {trial.difference:.0%} softer at "
            f"{trial.site}",
            site=trial.site,
            difference=trial.difference,
        )
        self.phase, self.trial_start = "waiting", None
        self._show_region()

    def next(self, client: viser.ClientHandle | None) -> None:
        """The student's Next after the feedback."""
        with self.host.station.lock:
            if self.phase == "feedback" and self.is_student(client):
                self._next()
        self.host.sync_widgets()

    def is_student(self, client: viser.ClientHandle | None) -> bool:
        """Whether ``client`` is the browser of the running session's student."""
        return client is not None and client.client_id == self.client_id

    def answer(self, client: viser.ClientHandle | None, site: str) -> None:
        """``client`` names ``site`` (a button or a marker)."""
        with self.host.station.lock:
            session = self.session
            if (
                session is None
                or self.phase not in ("waiting", "trial")
                or not self.is_student(client)
            ):
                return
            start = self.trial_start
            elapsed = 0.0 if start is None else time.monotonic() - start
            devices = self.host.station.devices
            metrics = (  # before the fingers have left the skin, the trial has not started
                [d.link.metrics(list(session.sites)) for d in devices]
                if self.phase == "trial"
                else None
            )
            self.feedback = feedback = session.answer(site, elapsed, metrics)
            verdict = "right" if feedback.correct else f"wrong, it was {feedback.true_site}"
            self.host.station.note(
                "answer",
                f"answer {site}: {verdict} ({elapsed:.1f} s)",
                site=site,
                correct=feedback.correct,
            )
            if not feedback.reveal:
                self._next()
            else:
                self.phase = "feedback"
                self._show_region()  # hidden now: the markers say where it was
                self._truth_touched = 0.0
                self.markers[feedback.true_site].color = TRUTH_GREEN
                if not feedback.correct:
                    self.markers[site].color = WRONG_RED
                if feedback.finished:
                    self._next()
        self.host.sync_widgets()

    def stop(self) -> None:
        """End the running session now (its answered trials are kept and scored)."""
        with self.host.station.lock:
            if self.session is not None and self.phase not in ("idle", "finished"):
                self.result = self.session.finish()
                self.phase = "finished"
                self._send(SetRegions(()))
                self.results.refresh()
                for handle in self.markers.values():
                    handle.visible = False
                self.set_transparent(False)
        self.host.sync_widgets()

    def _send(self, command: LoopCommand) -> None:
        """A command to the whole servo loop (every finger's part of it)."""
        self.host.station.process.send(command)

    def tick(self) -> None:
        """One published state (called at the app's update rate, under its lock): the trial
        starts once every finger is off the skin; what the fingers do during it is followed
        by the servo process, from every tick (`ResetMetrics`, `DeviceLink.metrics`); after a
        wrong answer, a finger pressing the true site for `PALPATED_S` moves on."""
        session = self.session
        if session is None:
            return
        now = time.monotonic()
        states = [d.link.state for d in self.host.station.devices]
        steps = [st.step for st in states if st is not None]
        if self.phase == "waiting" and steps and not any(s.in_contact for s in steps):
            self.phase, self.trial_start = "trial", now
            self._send(ResetMetrics())  # the servo process follows the trial, every finger
        if self.phase == "feedback" and self.feedback and not self.feedback.correct:
            dt = 0.0 if self._last_t is None else now - self._last_t
            truth = session.sites[self.feedback.true_site]
            if any(
                s.in_contact and np.linalg.norm(np.asarray(s.proxy) - truth) < TOUCH_RADIUS_M
                for s in steps
            ):
                self._truth_touched += dt
                if self._truth_touched >= PALPATED_S:
                    self._next()
        self._last_t = now

    # ------------------------------------------------------------------ read-outs
    def status_text(self, client: viser.ClientHandle | None = None) -> str:
        """The trial, its time, the feedback and the score, for the student's browser and
        instructors; other browsers see only that the station is busy."""
        s = self.session
        if s is None:
            return "Enter your name or ID, choose practice or test, press **Start**."
        if client is not None and not (self.is_student(client) or self.host.is_instructor(client)):
            if self.phase == "finished":
                return "Enter your name or ID, choose practice or test, press **Start**."
            return f"A session of **{s.student}** runs on this station."
        if self.phase == "finished":
            return self.score_text()
        trial = s.trial
        head = f"**{s.student}**, {s.kind}: trial {len(s.results) + (trial is not None)}"
        if self.phase == "waiting":
            return head + ": lift the finger off the skin to start."
        if self.phase == "trial":
            elapsed = time.monotonic() - (self.trial_start or time.monotonic())
            return head + f", {elapsed:.0f} s: find the stiffer region and name its site."
        fb = self.feedback
        assert fb is not None
        tail = (
            "Press **Next trial**."
            if fb.correct
            else "Palpate it there (green) to go on, or press **Next trial**."
        )
        return f"{head}: {fb.message} {tail}"

    def score_text(self) -> str:
        r = self.result
        if r is None:
            return ""
        lines = [f"**Session finished** ({r.student}, {r.kind}, {len(r.trials)} trials)."]
        if r.weber_fraction is not None and r.weber_ci is not None:
            lines.append(
                f"Weber fraction {r.weber_fraction:.0%} (95% interval {r.weber_ci[0]:.0%} to "
                f"{r.weber_ci[1]:.0%}): the difference you localise {CRITERION:.1%} of the time."
            )
        lines.append(f"Accuracy {r.accuracy:.0%}, mean detection time {r.mean_time_s:.1f} s.")
        return "  \n".join(lines)


def _pct(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.0%}"


def _secs(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} s"


class TrainingPanel(Panel):
    """The student's task (see the module docstring)."""

    title = "Palpation training"
    host: TrainingHost

    def add(self, gui: viser.GuiApi) -> None:
        trainer = self.host.trainer
        assert trainer is not None
        self.trainer = trainer
        self.student = gui.add_text("Name or ID", "")
        self.kind = gui.add_dropdown("Session", ("practice", "test"), initial_value="practice")
        self.start = gui.add_button("Start")
        self.start.on_click(self._start)
        self.status = gui.add_markdown(trainer.status_text(self.client))
        self.transparent = gui.add_checkbox("Transparent practice", False)
        self.transparent.on_update(self._transparent)
        self.sites: list[viser.GuiButtonGroupHandle] = []
        levels = sorted({s.split(" ")[0] for s in trainer.markers}, key=lambda v: int(v[1:]))
        for level in levels:
            group = gui.add_button_group(level, ("left", "right"))
            group.on_click(lambda event, level=level: self._answer(event, level))
            self.sites.append(group)
        self.next_button = gui.add_button("Next trial")
        self.next_button.on_click(lambda event: trainer.next(event.client))
        self.stop = gui.add_button("Stop the session")
        self.stop.on_click(self._stop)
        self.own = gui.add_markdown("")
        self.sync()

    def _start(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        name = self.student.value.strip()
        if not name:
            event.client.add_notification("Training", "Enter your name or ID first.", color="red")
            return
        try:
            kind: Kind = "test" if self.kind.value == "test" else "practice"
            self.trainer.start(event.client, name, kind, self.trainer.method)
        except TchiError as exc:
            event.client.add_notification("Training", str(exc), color="red")

    def _answer(self, event: viser.GuiEvent, level: str) -> None:
        """A site button (button groups cannot be disabled: others' clicks are refused)."""
        if event.client is None:
            return
        if not self.trainer.is_student(event.client):
            event.client.add_notification(
                "Training",
                "Only the browser that started the session answers its trials.",
                color="yellow",
                auto_close_seconds=3.0,
            )
            return
        self.trainer.answer(event.client, f"{level} {event.target.value}")

    def _transparent(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        self.trainer.set_transparent(self.transparent.value)

    def _stop(self, event: viser.GuiEvent) -> None:
        if self.trainer.is_student(event.client) or self.host.is_instructor(event.client):
            self.trainer.stop()

    def sync(self) -> None:
        t = self.trainer
        mine = t.is_student(self.client)
        running = t.phase in ("waiting", "trial", "feedback")
        self.start.disabled = running
        self.next_button.disabled = not (mine and t.phase == "feedback")
        self.stop.disabled = not running
        kind = None if t.session is None else t.session.kind
        self.transparent.disabled = not (running and kind == "practice")
        if self.transparent.value != t.transparent:
            self.transparent.value = t.transparent
        self.status.content = t.status_text(self.client)
        name = self.student.value.strip() if mine or not running else ""
        self.own.content = self._own_results(name)

    def update(self, readout) -> None:
        text = self.trainer.status_text(self.client)
        if self.status.content != text:
            self.status.content = text

    def _own_results(self, name: str) -> str:
        """Only this browser's student's own past sessions (as `Results` keeps them)."""
        if not name:
            return ""
        rows = self.trainer.results.sessions_of(name)
        if rows is None:
            return f"Looking up the results of {name}..."
        if not rows:
            return f"No results yet for {name}."
        lines = [
            f"**Your results** ({name})",
            "",
            "| # | kind | Weber | accuracy | time |",
            "|---|---|---|---|---|",
        ]
        for k, r in enumerate(rows[-8:], start=max(1, len(rows) - 7)):
            time_s = _secs(r.mean_time_s)
            lines.append(f"| {k} | {r.kind} | {_pct(r.weber)} | {_pct(r.accuracy)} | {time_s} |")
        return "\n".join(lines)


class DashboardPanel(Panel):
    """The instructor dashboard (built only once the browser unlocks the instructor role)."""

    title = "Instructor dashboard"
    host: TrainingHost

    def build(self) -> None:
        gui = self.client.gui
        self.folder = gui.add_folder(self.title, expand_by_default=self.expanded)
        with self.folder:
            self.add(gui)
        self.set_instructor(False)

    def add(self, gui: viser.GuiApi) -> None:
        self.gui = gui
        self.locked = gui.add_markdown("Unlock the instructor role to see the class's results.")
        self.built = False

    def set_instructor(self, instructor: bool) -> None:
        if instructor and not self.built:
            self.built = True
            self.locked.remove()
            self._build()

    def _build(self) -> None:
        trainer = self.host.trainer
        assert trainer is not None
        self.store, self.results = trainer.store, trainer.results
        gui = self.client.gui
        with self.folder:
            self._add_dashboard(gui)
        self.show()

    def _add_dashboard(self, gui: viser.GuiApi) -> None:
        self._sessions: list = []
        with gui.add_folder("Class", expand_by_default=True):
            self.table = gui.add_markdown("")
            self.standards = gui.add_markdown("")
            self.refresh = gui.add_button("Refresh")
            self.refresh.on_click(lambda _: self.results.refresh())
        with gui.add_folder("Student", expand_by_default=True):
            nobody: tuple[str, ...] = ("-",)
            self.pick = cast("viser.GuiDropdownHandle[str]", gui.add_dropdown("Student", nobody))
            self.pick.on_update(lambda _: self.show())
            self.curves = {
                "weber": _chart(gui, "session", ("Weber fraction (%)", "#1f77b4")),
                "accuracy": _chart(gui, "session", ("Accuracy (%)", "#1f77b4")),
                "time": _chart(gui, "session", ("Detection time (s)", "#1f77b4")),
            }
            self.session_pick = cast(
                "viser.GuiDropdownHandle[str]", gui.add_dropdown("Session", nobody)
            )
            self.session_pick.on_update(lambda _: self._show_trials())
            self.trials = gui.add_markdown("")
            self.exam_curves = {
                "scores": _chart(
                    gui,
                    "exam",
                    ("sensitivity (%)", "#0072B2"),
                    ("specificity (%)", "#E69F00"),
                    ("coverage (%)", "#009E73"),
                ),
                "force": _chart(
                    gui, "exam", ("median press (N)", "#0072B2"), ("class median (N)", "#999999")
                ),
                "technique": _chart(
                    gui,
                    "session",
                    ("median press (N)", "#0072B2"),
                    ("class median (N)", "#999999"),
                    ("pressing in (cm/s, mean)", "#D55E00"),
                    title="Technique over the sessions",
                ),
                "expert": _chart(
                    gui,
                    "against the expert",
                    ("coverage (%)", "#009E73"),
                    ("class coverage (%)", "#999999"),
                    ("force error (% of peak)", "#CC79A7"),
                    title="Against the expert's reference (exams, following)",
                ),
            }
            self.exams = gui.add_markdown("")
            self.export = gui.add_button("Export CSV")
            self.export.on_click(self._export)
            self.export_exams = gui.add_button("Export exams CSV")
            self.export_exams.on_click(lambda event: self._export(event, what="exams"))
            self.delete = gui.add_button("Delete this student's records", color="red")
            self.delete.on_click(self._confirm_delete)

    def show(self) -> None:
        """Redraw the class table, the chosen student's curves and sessions, from what
        `Results` keeps (no query here: it asks the store within a second)."""
        if not self.built:
            return
        rows = self.results.class_table()
        if rows is None:
            self.table.content = "Looking up the class's results..."
            return
        lines = [
            "| student | sessions | trials | latest Weber | accuracy | time |",
            "|---|---|---|---|---|---|",
        ]
        for r in rows:
            lines.append(
                f"| {r.student} | {r.sessions} | {r.trials} | {_pct(r.latest_weber)} | "
                f"{_pct(r.accuracy)} | {_secs(r.mean_time_s)} |"
            )
        self.table.content = "\n".join(lines) if rows else "No results stored yet."
        names = tuple(r.student for r in rows) or ("-",)
        if tuple(self.pick.options) != names:
            self.pick.options = names
        name = self.pick.value
        sessions = (self.results.sessions_of(name) or []) if name != "-" else []
        k = np.arange(1, len(sessions) + 1, dtype=float)
        if len(sessions):
            nan = float("nan")
            weber = [100 * r.weber if r.weber is not None else nan for r in sessions]
            acc = [100 * r.accuracy if r.accuracy is not None else nan for r in sessions]
            tm = [r.mean_time_s if r.mean_time_s is not None else nan for r in sessions]
            self.curves["weber"].data = (k, np.array(weber))
            self.curves["accuracy"].data = (k, np.array(acc))
            self.curves["time"].data = (k, np.array(tm))
        labels = tuple(f"{i} {r.kind} (id {r.id})" for i, r in enumerate(sessions, 1)) or ("-",)
        if tuple(self.session_pick.options) != labels:
            self.session_pick.options = labels
        self._sessions = sessions
        self._show_trials()
        self.standards.content = self._standards_text()
        self.exams.content = self._exams_text(name)
        self._plot_exams(name)
        self._plot_technique(name)

    def _plot_exams(self, name: str) -> None:
        """The chosen student's exams over time (scores; median press force beside the
        class's median at the same exam number)."""
        rows = (self.results.exams_of(name) or []) if name != "-" else []
        if not rows:
            return
        everyone = self.results.exams_of(None) or []
        nth: dict[str, list] = {}
        for e in everyone:
            nth.setdefault(e.student, []).append(e)
        k = np.arange(1, len(rows) + 1, dtype=float)

        def pct(v: float | None) -> float:
            return math.nan if v is None else 100.0 * v

        scores = [np.array([pct(getattr(e, a)) for e in rows]) for a in
                  ("sensitivity", "specificity", "coverage")]  # fmt: skip
        self.exam_curves["scores"].data = (k, *scores)
        mine = np.array([math.nan if e.median_force_n is None else e.median_force_n for e in rows])
        cohort = []
        for i in range(len(rows)):
            at = [ex[i].median_force_n for ex in nth.values() if len(ex) > i]
            known = [v for v in at if v is not None]
            cohort.append(float(np.median(known)) if known else math.nan)
        self.exam_curves["force"].data = (k, mine, np.array(cohort))

    def _plot_technique(self, name: str) -> None:
        """The chosen student's technique over their sessions (compliance sessions, exams and
        follow sessions, in time order) beside the class's median at the same session number;
        and, over the sessions with a reference (exams, follow sessions), the coverage of the
        expert's points and the force error, beside the class's median coverage."""
        rows = self.results.technique_over_time() or []
        if name == "-" or not any(r.student == name for r in rows):
            return
        nth: dict[str, list] = {}
        against: dict[str, list] = {}
        for r in rows:
            nth.setdefault(r.student, []).append(r)
            if r.coverage is not None:
                against.setdefault(r.student, []).append(r)

        def value(v: float | None, scale: float = 1.0) -> float:
            return math.nan if v is None else scale * v

        def class_median(groups: dict[str, list], i: int, key: str, scale: float) -> float:
            known = [getattr(g[i], key) for g in groups.values() if len(g) > i]
            known = [v for v in known if v is not None]
            return scale * float(np.median(known)) if known else math.nan

        mine = nth[name]
        k = np.arange(1, len(mine) + 1, dtype=float)
        self.exam_curves["technique"].data = (
            k,
            np.array([value(r.force_p50_n) for r in mine]),
            np.array([class_median(nth, i, "force_p50_n", 1.0) for i in range(len(mine))]),
            np.array([value(r.press_speed_m_s, 100.0) for r in mine]),
        )
        led = against.get(name, [])
        if led:
            k = np.arange(1, len(led) + 1, dtype=float)
            self.exam_curves["expert"].data = (
                k,
                np.array([value(r.coverage, 100.0) for r in led]),
                np.array([class_median(against, i, "coverage", 100.0) for i in range(len(led))]),
                np.array([value(r.force_error_relative, 100.0) for r in led]),
            )

    def _standards_text(self) -> str:
        """The course's pass standards and each student's standing (from `Results`)."""
        course = self.results.course
        rows = self.results.standings()
        if course is None or rows is None:
            return ""
        wanted = ", ".join(f"{k} {CRITERIA[k]} {v:g}" for k, v in course.criteria.items())
        lines = [
            f"**{course.title}**: pass with {wanted} over its {len(course.tests)} test exams.",
            "",
            "| student | " + " | ".join(course.criteria) + " | tests | standing | misses most "
            "| practise on |",
            "|---|" + "---|" * (len(course.criteria) + 5),
        ]
        for st in rows:
            values = " | ".join(
                ("-" if c.value is None else f"{c.value:.2f}") + ("" if c.met else " ✗")
                for c in st.criteria
            )
            misses = (
                "-"
                if st.weakest_kind is None
                else f"{st.weakest_kind}, {st.weakest_region} ({st.missed_count}x)"
            )
            verdict = "**pass**" if st.passed else "fail"
            lines.append(
                f"| {st.student} | {values} | {st.tests_sat}/{st.tests} | {verdict} | {misses} "
                f"| {', '.join(st.train_on) or '-'} |"
            )
        return "\n".join(lines)

    def _exams_text(self, name: str) -> str:
        """The chosen student's exams."""
        rows = (self.results.exams_of(name) or []) if name != "-" else []
        if not rows:
            return ""
        lines = [
            "| exam | kind | case | sensitivity | specificity | coverage | press 10/50/90% "
            "| overpressure | time |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for e in rows[-10:]:
            force = "/".join(
                "-" if v is None else f"{v:.2f}"
                for v in (e.force_p10_n, e.median_force_n, e.force_p90_n)
            )
            lines.append(
                f"| {e.id} | {e.kind} | {e.case_title} | {_pct(e.sensitivity)} | "
                f"{_pct(e.specificity)} | {_pct(e.coverage)} | {force} N | {e.overpressures} | "
                f"{e.time_s:.0f} s |"
            )
        return "\n".join(lines)

    def _show_trials(self) -> None:
        value = self.session_pick.value
        if value == "-" or not self._sessions:
            self.trials.content = ""
            return
        sid = int(value.rsplit("id ", 1)[1].rstrip(")"))
        rows = self.results.trials_of(sid) or []
        lines = [
            "| # | site | difference | answer | time | peak force |",
            "|---|---|---|---|---|---|",
        ]
        for t in rows:
            mark = "right" if t.correct else "wrong"
            lines.append(
                f"| {t.number} | {t.site} | {t.difference:.0%} | {t.answer} ({mark}) | "
                f"{t.time_s:.1f} s | {t.peak_force_n:.2f} N |"
            )
        self.trials.content = "\n".join(lines)

    def _export(self, event: viser.GuiEvent, *, what: str = "trials") -> None:
        if event.client is None or not self.host.is_instructor(event.client):
            return
        name = self.pick.value
        text = self.store.export_csv(None if name == "-" else name, what=what)
        stem = "tchi-training" if what == "trials" else "tchi-exams"
        filename = f"{stem}.csv" if name == "-" else f"{stem}-{name}.csv"
        event.client.send_file_download(filename, text.encode(), save_immediately=True)

    def _confirm_delete(self, event: viser.GuiEvent) -> None:
        client = event.client
        name = self.pick.value
        if client is None or name == "-" or not self.host.is_instructor(client):
            return
        with client.gui.add_modal(f"Delete {name}?") as modal:
            client.gui.add_markdown(
                f"Every session and trial of **{name}** is deleted from {self.store.url}. "
                "This cannot be undone."
            )
            yes = client.gui.add_button(f"Delete {name}", color="red")
            no = client.gui.add_button("Cancel")

            def delete(_) -> None:
                modal.close()
                n = self.store.delete_student(name)
                client.add_notification("Deleted", f"{name}: {n} trials deleted.", color="yellow")
                self.results.refresh()

            yes.on_click(delete)
            no.on_click(lambda _: modal.close())

    def sync(self) -> None:
        self.show()


TRAINING_PANELS: tuple[type[Panel], ...] = (
    TrainingPanel,
    ExamPanel,
    FollowPanel,
    RolePanel,
    ViewPanel,
    ForcePanel,
    DashboardPanel,
    SessionsPanel,
)
"""The training page: the task first, the instructor's dashboard last."""
