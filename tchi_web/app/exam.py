"""The diagnostic exam in the browser: the student palpates a patient case, marks findings
(segment, side, kind) and submits.

`Examiner` runs one `ExamSession` at a time on the station (one student, every device's finger;
never beside a compliance session): it sends the case's findings to the servo process
(`SetFindings`, applied once every finger is off the skin) and has it follow the back's 54
segment-sides (`TrackPoints`), watches for the patient's reactions (a tender point pressed above
its threshold: a red flash on the back, a sound and a line in the page and in the recording),
keeps the marks, and scores the submission from the servo process's figures. A practice exam
then reveals every finding on the see-through back (found green, missed orange, a mark without a
finding red) and in the feedback; a test says only that it was submitted. The findings stay on
the back after a practice until the student ends it, so that the student may feel them again.

`ExamPanel` (every browser): name or ID, practice or test, the case, Start, the segment, side
and kind of a mark (a click on the back's marker of a segment-side chooses it), Mark, Remove,
the marks, Submit, End, the patient's reactions and the feedback.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import math
import time
import wave
from pathlib import Path
from typing import Any, Literal, Protocol, cast

import numpy as np
import viser

from tchi_web.app.follow import recorded_comparison, recorded_traces
from tchi_web.app.panels import Host, Panel
from tchi_web.core import TchiError
from tchi_web.devices.process import SetFindings, TrackPoints
from tchi_web.haptics.findings import KINDS, SEGMENTS, SIDES, Side
from tchi_web.haptics.scene import RELEASE_SHARE, TOUCH_RADIUS_M
from tchi_web.training.cases import Case
from tchi_web.training.course import Course
from tchi_web.training.exam import EXAM_RADIUS_M, ExamKind, ExamResult, ExamSession, Mark
from tchi_web.training.store import Store

__all__ = ["KIND_COLOURS", "ExamHost", "ExamPanel", "Examiner", "reaction_sound"]

ExamPhase = Literal["idle", "exam", "submitted"]
KIND_COLOURS: dict[str, tuple[int, int, int]] = {
    "texture": (0, 114, 178),
    "boggy": (0, 158, 115),
    "asymmetry": (204, 121, 167),
    "restriction": (230, 159, 0),
    "tenderness": (213, 94, 0),
}
"""Each kind's mark on the back (Okabe-Ito: told apart with any colour vision)."""
UNIT_GREY = (150, 150, 160)
FOUND_GREEN, MISSED_ORANGE, FALSE_RED = (30, 170, 60), (240, 150, 0), (220, 40, 40)
UNIT_MARKER_M = 0.006
"""Radius of a segment-side's clickable marker, m."""
FLASH_S = 1.5
"""How long the patient's reaction shows on the back after the press, s."""


def reaction_sound(duration_s: float = 0.35, rate_hz: int = 8000) -> str:
    """A short falling tone (a wince) as a WAV data URL: what the page plays when the patient
    reacts."""
    t = np.arange(int(duration_s * rate_hz)) / rate_hz
    pitch = 660.0 - 300.0 * t / duration_s  # Hz, falling
    envelope = np.minimum(1.0, 20 * t) * np.exp(-4 * t)
    samples = (0.6 * 32767 * envelope * np.sin(2 * np.pi * np.cumsum(pitch) / rate_hz)).astype(
        "<i2"
    )
    out = io.BytesIO()
    with wave.open(out, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate_hz)
        w.writeframes(samples.tobytes())
    return "data:audio/wav;base64," + base64.b64encode(out.getvalue()).decode()


class _Training(Protocol):
    @property
    def phase(self) -> str: ...

    @property
    def results(self) -> Any: ...


class ExamHost(Host, Protocol):
    """What the examiner and its panel need of the app: a panel's `Host`, the viser server,
    the compliance trainer (never beside an exam) and the examiner itself."""

    server: viser.ViserServer
    examiner: Examiner | None

    @property
    def trainer(self) -> _Training | None: ...


def _unit_node(name: str) -> str:
    return "/exam/units/" + name.replace(" ", "_")


class Examiner:
    """The station's exam state, shared by every browser (see the module docstring).

    Args:
        host: the app. store: where submitted exams go. course: its cases are the exam's
            choice (practice cases for practice, test cases for a test). case: a case given on
            the command line, offered first for both.
    """

    def __init__(self, host: ExamHost, store: Store, course: Course, case: Case | None = None):
        self.host, self.store, self.course = host, store, course
        given = () if case is None else (case,)
        self.cases: dict[ExamKind, tuple[Case, ...]] = {
            "practice": given + tuple(course.practice or course.tests),
            "test": given + tuple(course.tests),
        }
        self.exam: ExamSession | None = None
        self.client_id: int | None = None
        self.phase: ExamPhase = "idle"
        self.marks: list[Mark] = []
        self.result: ExamResult | None = None
        self.reactions: list[str] = []  # the lines said, oldest first
        self._over: dict[str, int] = {}
        self._flash_until = -math.inf
        self._started = 0.0  # monotonic s
        self._since_s = 0.0  # the loop's time at the start, s
        self.selected: dict[int, tuple[str, str]] = {}  # client id -> its chosen segment-side
        self.sound = reaction_sound()
        api = host.server.scene
        anatomy = host.station.scene.anatomy
        if anatomy is None:
            raise TchiError("an exam needs a scene with the back (scenes/back.toml)")
        self.units: dict[str, viser.IcosphereHandle] = {}
        for seg in SEGMENTS:
            for side in SIDES:
                skin, normal = anatomy.segment_point(seg, side)
                name = f"{seg} {side}"
                handle = api.add_icosphere(
                    _unit_node(name),
                    radius=UNIT_MARKER_M,
                    color=UNIT_GREY,
                    opacity=0.5,
                    position=tuple(skin + 0.004 * normal),
                    visible=False,
                )
                handle.on_click(lambda event, name=name: self.select(event.client, name))
                self.units[name] = handle
        self.flash = api.add_icosphere(
            "/exam/reaction", radius=0.02, color=(230, 30, 30), opacity=0.6, visible=False
        )
        self.reveal: list = []  # the revealed findings' nodes after a practice

    # ------------------------------------------------------------------ control
    def case_labels(self, kind: ExamKind) -> tuple[str, ...]:
        """The cases offered for ``kind``, named so as to give nothing away."""
        return tuple(
            f"Case {k} (difficulty {c.difficulty})" for k, c in enumerate(self.cases[kind], 1)
        )

    def busy(self) -> bool:
        return self.phase == "exam"

    def start(self, client: viser.ClientHandle, student: str, kind: ExamKind, case: int) -> None:
        """``student`` starts an exam of ``kind`` on case number ``case`` (0-based, of
        `case_labels`) in ``client``'s browser."""
        station = self.host.station
        trainer = self.host.trainer
        with station.lock:
            if self.phase == "exam":
                raise TchiError(f"an exam of {self.exam.student} runs on this station")  # type: ignore[union-attr]
            if trainer is not None and trainer.phase in ("waiting", "trial", "feedback"):
                raise TchiError("a training session runs on this station: stop it first")
            chosen = self.cases[kind][case]
            self._clear_reveal()
            self.exam = exam = ExamSession(
                station.scene, chosen, student=student, kind=kind, store=self.store
            )
            self.client_id, self.phase, self.marks, self.result = client.client_id, "exam", [], None
            self.reactions, self._over = [], {}
            self._started = time.monotonic()
            self._since_s = station.process.time_s or 0.0
            station.process.send(SetFindings(chosen.findings))
            station.process.send(
                TrackPoints(
                    tuple(exam.names),
                    tuple(tuple(float(c) for c in p) for p in exam.points),  # type: ignore[misc]
                    EXAM_RADIUS_M,
                    exam.press_n,
                    tuple(exam.thresholds),
                )
            )
            station.note(
                "exam", f"exam of {student} ({kind}) on {chosen.title}", student=student, exam=kind
            )
            for handle in self.units.values():
                handle.color, handle.visible = UNIT_GREY, True
        self.host.sync_widgets()

    def is_student(self, client: viser.ClientHandle | None) -> bool:
        return client is not None and client.client_id == self.client_id

    def select(self, client: viser.ClientHandle | None, unit: str) -> None:
        """``client`` chose the segment-side ``unit`` on the back (its next mark's place)."""
        if client is None or not self.is_student(client):
            return
        self.selected[client.client_id] = cast("tuple[str, str]", tuple(unit.split(" ")))
        self.host.sync_widgets()

    def mark(self, client: viser.ClientHandle | None, mark: Mark, *, remove: bool = False) -> None:
        """The student marks (or removes) a finding."""
        with self.host.station.lock:
            if self.phase != "exam" or not self.is_student(client):
                return
            if remove:
                self.marks = [m for m in self.marks if m != mark]
            elif mark not in self.marks:
                self.marks.append(mark)
            self._colour_units()
        self.host.sync_widgets()

    def _colour_units(self) -> None:
        marked = {f"{m.segment} {m.side}": m.kind for m in self.marks}
        for name, handle in self.units.items():
            kind = marked.get(name)
            handle.color = UNIT_GREY if kind is None else KIND_COLOURS[kind]
            handle.opacity = 0.5 if kind is None else 0.95

    def _metrics(self):
        exam = self.exam
        assert exam is not None
        return [d.link.metrics(exam.names) for d in self.host.station.devices]

    def submit(self, client: viser.ClientHandle | None) -> None:
        """The student submits the marks: scored, stored, and in practice revealed."""
        station = self.host.station
        with station.lock:
            exam = self.exam
            if exam is None or self.phase != "exam" or not self.is_student(client):
                return
            elapsed = time.monotonic() - self._started
            self.result = result = exam.submit(self.marks, elapsed, self._metrics())
            self.phase = "submitted"
            s = result.score
            station.note(
                "exam",
                f"exam of {exam.student} submitted: sensitivity {_pct(s.sensitivity)}, "
                f"specificity {_pct(s.specificity)}, coverage {s.coverage:.0%}",
                sensitivity=s.sensitivity,
                specificity=s.specificity,
                coverage=s.coverage,
            )
            for handle in self.units.values():
                handle.visible = False
            if exam.kind == "practice":
                self._show_findings(result)
            else:
                self._restore()
        self._compare(result)
        self._refresh_results()
        self.host.sync_widgets()

    def _compare(self, result: ExamResult) -> None:
        """The exam's recorded stretch against its case's reference, when it has one: kept
        with the exam and (in practice) told."""
        case = self.exam.case if self.exam is not None else None
        if case is None or case.path is None:
            return
        traces = recorded_traces(self.host.station, self._since_s)
        figures = recorded_comparison(self.host.station, traces, self.store, Path(case.path).name)
        if not figures:
            return
        if result.exam_id is not None:
            self.store.set_comparison(result.exam_id, figures)
        with self.host.station.lock:
            if self.result is result:
                self.result = dataclasses.replace(result, comparison=figures)

    def _refresh_results(self) -> None:
        trainer = self.host.trainer
        if trainer is not None:
            trainer.results.refresh()

    def _show_findings(self, result: ExamResult) -> None:
        """Every finding on the see-through back: found green, missed orange; marks where there
        was none red."""
        anatomy = self.host.station.scene.anatomy
        assert anatomy is not None
        api = self.host.server.scene
        found = set(result.score.found)
        shown: list[tuple[str, str, str, tuple[int, int, int]]] = [
            (f.segment, f.side, f.describe(), FOUND_GREEN if f in found else MISSED_ORANGE)
            for f in result.findings
        ]
        shown += [
            (m.segment, m.side, f"no finding: {m.kind} marked", FALSE_RED)
            for m in result.score.false_marks
        ]
        for k, (seg, side, text, colour) in enumerate(shown):
            skin, normal = anatomy.segment_point(seg, side)
            at = tuple(skin + 0.006 * normal)
            self.reveal.append(
                api.add_icosphere(f"/exam/reveal/{k}", radius=0.011, color=colour, position=at)
            )
            self.reveal.append(
                api.add_label(f"/exam/reveal/{k}/label", text, position=(0.0, 0.0, 0.0))
            )
        self.host.view.see_through(True)

    def _clear_reveal(self) -> None:
        for node in reversed(self.reveal):  # a label before the marker it hangs from
            node.remove()
        self.reveal = []
        self.host.view.see_through(False)

    def _restore(self) -> None:
        """The back without the case's findings, tracking the training's sites again."""
        station = self.host.station
        station.process.send(SetFindings(()))
        station.scene.set_findings(())
        anatomy = station.scene.anatomy
        sites = {} if anatomy is None else anatomy.sites
        names = tuple(sites)
        station.process.send(
            TrackPoints(
                names,
                tuple(tuple(float(c) for c in sites[n]["skin"]) for n in names),  # type: ignore[misc]
                TOUCH_RADIUS_M,
                math.inf,
                tuple(math.inf for _ in names),
            )
        )

    def end(self, client: viser.ClientHandle | None = None, *, force: bool = False) -> None:
        """End the exam: an unsubmitted one is dropped (nothing stored), a practice's revealed
        findings go; the back is healthy again."""
        with self.host.station.lock:
            if self.phase == "idle" or not (force or self.is_student(client)):
                return
            if self.phase == "exam":
                self.host.station.note("exam", "exam ended without a submission")
            for handle in self.units.values():
                handle.visible = False
            self.flash.visible = False
            self._clear_reveal()
            self._restore()
            self.phase, self.exam, self.client_id, self.marks = "idle", None, None, []
        self.host.sync_widgets()

    def tick(self) -> None:
        """One published state (under the app's lock): a tender point pressed above its
        threshold since the last tick makes the patient react."""
        now = time.monotonic()
        if self.flash.visible and now > self._flash_until:
            self.flash.visible = False
        exam = self.exam
        if exam is None or self.phase != "exam" or not exam.tender_units:
            return
        did = exam.did(self._metrics())
        for unit in exam.tender_units:
            count = did.over.get(unit, 0)
            if count > self._over.get(unit, 0):
                self._react(exam, unit, did.peak_near.get(unit, 0.0), now)
            self._over[unit] = count
            if self.flash.visible and self._pressing(exam, unit):
                self._flash_until = now + FLASH_S  # it lasts while the press does

    def _pressing(self, exam: ExamSession, unit: str) -> bool:
        """Whether a finger presses ``unit`` above `RELEASE_SHARE` of its threshold now."""
        point, _ = exam.unit_point(unit)
        threshold = exam.thresholds[exam.names.index(unit)]
        for device in self.host.station.devices:
            state = device.link.state
            if state is None or not state.step.in_contact:
                continue
            near = np.linalg.norm(np.asarray(state.step.proxy) - point) < EXAM_RADIUS_M
            if near and np.linalg.norm(state.step.rendered) >= RELEASE_SHARE * threshold:
                return True
        return False

    def _react(self, exam: ExamSession, unit: str, peak_n: float, now: float) -> None:
        threshold = exam.thresholds[exam.names.index(unit)]
        line = (
            f"The patient winces: {unit} pressed with {peak_n:.1f} N (tender above "
            f"{threshold:g} N)."
            if exam.kind == "practice"
            else f"The patient winces ({unit})."
        )
        self.reactions.append(line)
        self.host.station.note("reaction", line, unit=unit, peak_n=peak_n)
        skin, normal = exam.unit_point(unit)
        self.flash.position = tuple(skin + 0.01 * normal)
        self.flash.visible, self._flash_until = True, now + FLASH_S
        self.host.sync_widgets()

    # ------------------------------------------------------------------ read-outs
    def status_text(self, client: viser.ClientHandle | None) -> str:
        exam = self.exam
        if exam is None:
            return "Enter your name or ID, choose the exam and the case, press **Begin the exam**."
        if not (self.is_student(client) or self.host.is_instructor(client)):
            return f"An exam of **{exam.student}** runs on this station."
        if self.phase == "exam":
            elapsed = time.monotonic() - self._started
            return (
                f"**{exam.student}**, {exam.kind} exam, {elapsed:.0f} s: palpate the back, mark "
                f"each finding (segment, side, kind), then **Submit**. {len(self.marks)} mark(s)."
            )
        assert self.result is not None
        return self.result.feedback

    def marks_text(self) -> str:
        if not self.marks:
            return "No marks yet."
        return "Marked: " + "; ".join(f"{m.kind} at {m.segment} {m.side}" for m in self.marks)

    def reaction_html(self, client: viser.ClientHandle | None) -> str:
        """The latest reaction for the student's browser: its line and its sound (a new
        element for each, so that each one plays)."""
        if not self.reactions or not self.is_student(client) or self.phase != "exam":
            return ""
        n = len(self.reactions)
        return (
            f'<div data-reactions="{n}" style="color:#c0392b;font-weight:600">'
            f"{self.reactions[-1]}</div>"
            f'<audio autoplay data-reaction="{n}" src="{self.sound}"></audio>'
        )


def _pct(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.0%}"


class ExamPanel(Panel):
    """The student's diagnostic exam (see the module docstring)."""

    title = "Diagnostic exam"
    expanded = False
    host: ExamHost

    def add(self, gui: viser.GuiApi) -> None:
        examiner = self.host.examiner
        assert examiner is not None
        self.examiner = examiner
        self.student = gui.add_text("Exam: name or ID", "")
        self.kind = gui.add_dropdown("Exam", ("practice", "test"), initial_value="practice")
        self.kind.on_update(lambda _: self._cases())
        self.case = gui.add_dropdown("Case", examiner.case_labels("practice"))
        self.start = gui.add_button("Begin the exam")
        self.start.on_click(self._start)
        self.status = gui.add_markdown(examiner.status_text(self.client))
        self.segment = gui.add_dropdown("Segment", SEGMENTS, initial_value="T6")
        self.side = gui.add_dropdown("Side", SIDES, initial_value="left")
        self.finding = gui.add_dropdown("Finding", KINDS, initial_value="texture")
        self.add_mark = gui.add_button("Mark")
        self.add_mark.on_click(lambda event: self._mark(event, remove=False))
        self.remove_mark = gui.add_button("Remove this mark")
        self.remove_mark.on_click(lambda event: self._mark(event, remove=True))
        self.marks = gui.add_markdown("")
        self.cue = gui.add_html("")
        self.submit = gui.add_button("Submit")
        self.submit.on_click(lambda event: examiner.submit(event.client))
        self.end = gui.add_button("End the exam")
        self.end.on_click(lambda event: examiner.end(event.client))
        self.sync()

    def _cases(self) -> None:
        labels = self.examiner.case_labels(cast("ExamKind", self.kind.value))
        if tuple(self.case.options) != labels:
            self.case.options = labels

    def _start(self, event: viser.GuiEvent) -> None:
        if event.client is None:
            return
        name = self.student.value.strip()
        if not name:
            event.client.add_notification("Exam", "Enter your name or ID first.", color="red")
            return
        kind = cast("ExamKind", self.kind.value)
        case = self.examiner.case_labels(kind).index(self.case.value)
        try:
            self.examiner.start(event.client, name, kind, case)
        except TchiError as exc:
            event.client.add_notification("Exam", str(exc), color="red")

    def _mark(self, event: viser.GuiEvent, *, remove: bool) -> None:
        if event.client is None:
            return
        if not self.examiner.is_student(event.client):
            event.client.add_notification(
                "Exam", "Only the browser that started the exam marks it.", color="yellow"
            )
            return
        try:
            mark = Mark(self.segment.value, self.side.value, self.finding.value)  # type: ignore[arg-type]
        except TchiError as exc:
            event.client.add_notification("Exam", str(exc), color="red")
            return
        self.examiner.mark(event.client, mark, remove=remove)

    def sync(self) -> None:
        e = self.examiner
        mine = e.is_student(self.client)
        self.start.disabled = e.phase == "exam"
        for widget in (self.add_mark, self.remove_mark, self.submit):
            widget.disabled = not (mine and e.phase == "exam")
        self.end.disabled = not (mine and e.phase != "idle")
        chosen = e.selected.pop(self.client.client_id, None)
        if chosen is not None:
            self.segment.value = chosen[0]
            self.side.value = cast("Side", chosen[1])
        self.status.content = e.status_text(self.client)
        self.marks.content = e.marks_text() if mine else ""
        cue = e.reaction_html(self.client)
        if self.cue.content != cue:
            self.cue.content = cue

    def update(self, readout) -> None:
        text = self.examiner.status_text(self.client)
        if self.status.content != text:
            self.status.content = text
