"""A diagnostic exam on a patient case: the student palpates the back, marks findings (segment,
side, kind) and submits; the exam is scored as clinicians are.

`ExamSession` is the exam without a browser: it puts the case's findings on the scene (and on
each finger's pipeline, ``session.pipelines``), follows the fingers over the back's 54
segment-sides (C7 to L5, left, midline and right: `UNITS`), and scores the submitted marks
(`score_exam`):

- **sensitivity**: the share of the case's findings marked at their segment and side with
  their kind (None for a case without findings);
- **specificity**: the share of the segment-sides without a finding left unmarked;
- **localisation error**: for each finding, how many segments away the nearest mark of its
  kind on its side is (its mean over the findings that have one);
- **confusion**: for each finding, the kind marked at its segment and side ("none": not
  marked), and for each mark where there is no finding, its kind (the row "none");
- **coverage**: the share of segment-sides pressed with at least `EXAM_PRESS_N` within
  `EXAM_RADIUS_M` of them;
- **search order**: the segment-sides in the order first pressed, and the share of its steps
  that stay at the segment or go to the next one up or down: 1 for a systematic search;
- **force use**: the peak and the 10th, 50th and 90th percentiles of the press force (to
  `FORCE_BIN_N`), the dwell at each segment-side, and the presses above a tender point's
  threshold (overpressure);
- **time**, s.

Kinds: "practice" reveals every finding after the submission (`ExamResult.feedback`), "test"
gives no feedback. With a store every submitted exam is written at once.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from tchi_web.core import ParameterError
from tchi_web.haptics.findings import KINDS, SEGMENTS, SIDES, Finding, FindingKind, Side
from tchi_web.haptics.scene import (
    ContactMetrics,
    ContactTotals,
    HapticPipeline,
    HapticStep,
    Scene,
)
from tchi_web.training.cases import Case
from tchi_web.training.technique import Technique, comparison_text, technique_text

__all__ = [
    "EXAM_KINDS",
    "EXAM_PRESS_N",
    "EXAM_RADIUS_M",
    "UNITS",
    "ExamKind",
    "ExamResult",
    "ExamScore",
    "ExamSession",
    "ExamStore",
    "Mark",
    "score_exam",
    "unit_name",
]

ExamKind = Literal["practice", "test"]
EXAM_KINDS: tuple[ExamKind, ...] = ("practice", "test")
EXAM_PRESS_N = 2.0
"""The force that counts as pressing a segment-side (coverage), N."""
EXAM_RADIUS_M = 0.012
"""A segment-side is pressed within this distance of its skin point, m (the segments are about
25 mm apart)."""
UNITS: tuple[tuple[str, Side], ...] = tuple((seg, side) for seg in SEGMENTS for side in SIDES)
"""Every segment-side an exam looks at, head to feet, left to right."""


def unit_name(unit: tuple[str, str]) -> str:
    """ "T6 left"."""
    return f"{unit[0]} {unit[1]}"


@dataclass(frozen=True)
class Mark:
    """A finding the student marks: ``segment`` (C7 to L5), ``side`` and ``kind``.

    Raises:
        ParameterError: a bad segment, side or kind, named.
    """

    segment: str
    side: Side
    kind: FindingKind

    def __post_init__(self) -> None:
        if self.segment not in SEGMENTS:
            raise ParameterError(f"mark segment must be one of C7 to L5, got {self.segment!r}")
        if self.side not in SIDES:
            raise ParameterError(f"mark side must be one of {', '.join(SIDES)}, got {self.side!r}")
        if self.kind not in KINDS:
            raise ParameterError(f"mark kind must be one of {', '.join(KINDS)}, got {self.kind!r}")

    @property
    def unit(self) -> tuple[str, str]:
        return self.segment, self.side


@dataclass(frozen=True)
class ExamScore:
    """An exam's scores (see the module docstring; shares 0..1, forces N, times s).

    Attributes:
        sensitivity, specificity: as defined there (None: no finding / no negative side).
        localisation_segments: the mean localisation error, segments (None: no mark of a
            finding's kind on its side at all).
        confusion: true kind (or "none") -> marked kind (or "none") -> count.
        coverage: the share of the 54 segment-sides pressed.
        order: the segment-sides in the order first pressed. systematic: the share of its
            steps that stay at the segment or go to the next (None with fewer than two).
        peak_force_n, median_force_n: the press force's peak and median (None: no contact).
        force_p10_n, force_p90_n: its 10th and 90th percentiles over the time in contact, N
            (to `FORCE_BIN_N`; None: no contact).
        dwell_s: the time in contact within `EXAM_RADIUS_M` of each segment-side touched, s.
        overpressures: presses above a tender point's threshold.
        time_s: from the start to the submission.
        found, missed: the findings marked right and those not. false_marks: marks on a
            segment-side without a finding.
    """

    sensitivity: float | None
    specificity: float | None
    localisation_segments: float | None
    confusion: dict[str, dict[str, int]]
    coverage: float
    order: list[str]
    systematic: float | None
    peak_force_n: float
    median_force_n: float | None
    overpressures: int
    time_s: float
    found: list[Finding]
    missed: list[Finding]
    false_marks: list[Mark]
    force_p10_n: float | None = None
    force_p90_n: float | None = None
    dwell_s: dict[str, float] = field(default_factory=dict)


def score_exam(
    findings: Sequence[Finding],
    marks: Sequence[Mark],
    did: ContactTotals,
    *,
    time_s: float,
    tender_units: Sequence[str] = (),
) -> ExamScore:
    """Score ``marks`` against ``findings`` with what the fingers did (``did``: per
    segment-side by `unit_name`, as `ExamSession` tracks it); ``tender_units``: the
    segment-sides whose presses above threshold count as overpressure."""
    by_unit = {}
    for m in marks:
        by_unit.setdefault(m.unit, set()).add(m.kind)
    truth = {f.unit for f in findings}
    found = [f for f in findings if f.kind in by_unit.get(f.unit, set())]
    negatives = [u for u in UNITS if u not in truth]
    false_units = [u for u in negatives if u in by_unit]
    confusion: dict[str, dict[str, int]] = {}

    def count(true: str, marked: str) -> None:
        row = confusion.setdefault(true, {})
        row[marked] = row.get(marked, 0) + 1

    for f in findings:
        kinds = by_unit.get(f.unit, set())
        count(f.kind, f.kind if f.kind in kinds else (min(kinds) if kinds else "none"))
    for m in marks:
        if m.unit not in truth:
            count("none", m.kind)
    errors = []
    for f in findings:
        same = [
            abs(SEGMENTS.index(m.segment) - SEGMENTS.index(f.segment))
            for m in marks
            if m.side == f.side and m.kind == f.kind
        ]
        if same:
            errors.append(min(same))
    order = sorted((n for n in did.first), key=lambda n: (did.first[n], n))
    pressed = [unit_name(u) for u in UNITS if did.pressed.get(unit_name(u), 0.0) > 0.0]
    return ExamScore(
        sensitivity=len(found) / len(findings) if findings else None,
        specificity=1.0 - len(false_units) / len(negatives) if negatives else None,
        localisation_segments=float(np.mean(errors)) if errors else None,
        confusion=confusion,
        coverage=len(pressed) / len(UNITS),
        order=order,
        systematic=_systematic(order),
        peak_force_n=did.peak_n,
        median_force_n=did.median_force_n(),
        overpressures=sum(did.over.get(n, 0) for n in tender_units),
        time_s=float(time_s),
        found=found,
        missed=[f for f in findings if f not in found],
        false_marks=[m for m in marks if m.unit not in truth],
        force_p10_n=did.force_percentile_n(10.0),
        force_p90_n=did.force_percentile_n(90.0),
        dwell_s=dict(did.touched),
    )


def _systematic(order: list[str]) -> float | None:
    """The share of the search's steps that stay at the segment or go to the next one (up or
    down): 1 for a search segment by segment, head to feet or back."""
    if len(order) < 2:
        return None
    segments = [SEGMENTS.index(name.split(" ")[0]) for name in order]
    steps = sum(abs(a - b) <= 1 for a, b in itertools.pairwise(segments))
    return steps / (len(order) - 1)


@dataclass(frozen=True, kw_only=True)
class ExamResult:
    """A submitted exam: who, which case, what was marked, what the case had, the score,
    (with a store) its row's id, the fingers' technique over the segment-sides
    (`tchi_web.training.technique.Technique.figures`) and, where the case has a reference and
    the exam was recorded, the comparison with it (`Comparison.figures`, with ``reference``:
    the reference's recording)."""

    student: str
    case: str
    case_path: str
    kind: ExamKind
    started: float
    marks: tuple[Mark, ...]
    findings: tuple[Finding, ...]
    score: ExamScore
    exam_id: int | None = None
    technique: dict[str, Any] = field(default_factory=dict)
    comparison: dict[str, Any] = field(default_factory=dict)

    @property
    def feedback(self) -> str:
        """What the student is told: nothing in a test; in practice every finding, whether it
        was found, and the marks where there was none."""
        s = self.score
        if self.kind == "test":
            return "Exam submitted."
        lines = [
            f"Sensitivity {_pct(s.sensitivity)}, specificity {_pct(s.specificity)}, coverage "
            f"{s.coverage:.0%}, {s.overpressures} overpressure(s)."
        ]
        lines += [f"Found: {f.describe()}." for f in s.found]
        lines += [f"Missed: {f.describe()}." for f in s.missed]
        lines += [f"No finding at {m.segment} {m.side} ({m.kind} marked)." for m in s.false_marks]
        lines.append(technique_text(self.technique))
        if self.comparison:
            lines.append(comparison_text(self.comparison))
        return "  \n".join(lines)


class ExamStore(Protocol):
    """Where submitted exams go (`tchi_web.training.store.Store`)."""

    def add_exam(self, result: ExamResult) -> ExamResult: ...


def _pct(v: float | None) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.0%}"


class ExamSession:
    """One student's exam on a case (see the module docstring).

    Args:
        scene: a loaded scene with the back: the case's findings replace its own.
        case: the patient (`tchi_web.training.cases.Case`).
        student: name or ID. kind: "practice" or "test".
        store: where the result goes; None keeps it in memory.
        press_n: the force that counts as pressing a segment-side, N.
        keep_steps: keep every observed tick (``steps``), for the technique's traces.

    Raises:
        ParameterError: no back, an empty student, an unknown kind.
    """

    def __init__(
        self,
        scene: Scene,
        case: Case,
        *,
        student: str,
        kind: ExamKind = "practice",
        store: ExamStore | None = None,
        press_n: float = EXAM_PRESS_N,
        keep_steps: bool = False,
    ):
        if scene.anatomy is None:
            raise ParameterError("an exam needs a scene with the back")
        if not student.strip():
            raise ParameterError("student must not be empty")
        if kind not in EXAM_KINDS:
            raise ParameterError(f"exam kind must be practice or test, got {kind!r}")
        self.scene, self.case, self.student = scene, case, student.strip()
        self.kind: ExamKind = kind
        self.store, self.press_n = store, float(press_n)
        anatomy = scene.anatomy
        self.names = [unit_name(u) for u in UNITS]
        points = [anatomy.segment_point(seg, side) for seg, side in UNITS]
        self.points = np.array([p for p, _ in points])
        self.normals = np.array([n for _, n in points])
        tender = {
            f"{f.segment} {f.side}": f.amount for f in case.findings if f.kind == "tenderness"
        }
        self.thresholds = [tender.get(n, math.inf) for n in self.names]
        self.tender_units = list(tender)
        self.views = scene.views()
        scene.set_findings(case.findings)
        for view in self.views:
            view.set_findings(case.findings)
        self.pipelines = [HapticPipeline(view) for view in self.views]
        """Each finger's pipeline, with the case's findings."""
        self.trackers = [self._tracker() for _ in self.pipelines]
        self.steps: list[list[HapticStep]] | None = (
            [[] for _ in self.pipelines] if keep_steps else None
        )
        """With ``keep_steps``, every finger's observed ticks (for its `Trace`)."""
        self.started = time.time()
        self.result: ExamResult | None = None

    def _tracker(self) -> ContactMetrics:
        return ContactMetrics(
            self.points, self.names, EXAM_RADIUS_M, press_n=self.press_n, thresholds=self.thresholds
        )

    def unit_point(self, unit: str) -> tuple[np.ndarray, np.ndarray]:
        """A segment-side's skin point and outward normal (by `unit_name`)."""
        k = self.names.index(unit)
        return self.points[k], self.normals[k]

    def observe(self, t: float, step: HapticStep, finger: int = 0) -> None:
        """Follow finger number ``finger``'s rendered tick at ``t`` (s)."""
        self.trackers[finger].observe(t, step)
        if self.steps is not None:
            self.steps[finger].append(step)

    def did(self, metrics: Sequence[ContactTotals | None] | None = None) -> ContactTotals:
        """What the fingers did so far: ``metrics`` where given (the servo process's, one per
        finger), else what `observe` followed; together (`ContactTotals.combined`)."""
        given = list(metrics or [])
        each = [
            m if k < len(given) and (m := given[k]) is not None else tracker.totals()
            for k, tracker in enumerate(self.trackers)
        ]
        return ContactTotals.combined(each)

    def reactions(self, metrics: Sequence[ContactTotals | None] | None = None) -> int:
        """How many times the patient has reacted so far (presses above a tender point's
        threshold)."""
        over = self.did(metrics).over
        return sum(over.get(n, 0) for n in self.tender_units)

    def submit(
        self,
        marks: Sequence[Mark],
        elapsed_s: float,
        metrics: Sequence[ContactTotals | None] | None = None,
    ) -> ExamResult:
        """The student submits ``marks`` after ``elapsed_s`` s: scored (`score_exam`) and
        stored at once (the findings stay on the scene: a practice's student may feel them
        again).

        Raises:
            ParameterError: already submitted, or a bad time.
        """
        if self.result is not None:
            raise ParameterError("the exam was submitted already")
        if not (math.isfinite(elapsed_s) and elapsed_s >= 0):
            raise ParameterError(f"elapsed_s must be >= 0 s, got {elapsed_s}")
        did = self.did(metrics)
        score = score_exam(
            self.case.findings, list(marks), did, time_s=elapsed_s, tender_units=self.tender_units
        )
        result = ExamResult(
            student=self.student,
            case=self.case.title,
            case_path="" if self.case.path is None else str(self.case.path),
            kind=self.kind,
            started=self.started,
            marks=tuple(marks),
            findings=self.case.findings,
            score=score,
            technique=Technique.from_totals([did]).figures(),
        )
        if self.store is not None:
            result = self.store.add_exam(result)
        self.result = result
        return result
