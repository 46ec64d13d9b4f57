"""A training session on the Virtual Haptic Back: trials, feedback, what the student did, score.

`TrainingSession` is the task without a browser: ``next_trial`` hides a region of abnormal
compliance at one of the 12 paraspinal sites (applied to each finger's ``session.pipelines``,
`HapticPipeline` a caller can step), ``observe`` follows the fingertips during the trial,
``answer`` names a site and returns the `Feedback`, ``finish`` gives the `SessionResult`. With a
store (`tchi_web.training.store`) every answered trial is written at once, so a session killed
half-way keeps what was answered.

Kinds: "practice" (adaptive difficulty, feedback after each answer, the true site shown after
a wrong one), "test" (the fixed differences of `FixedSet`, no feedback: the pre- and post-test)
and "demo" (the instructor picks site and difference).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from tchi_web.core import ParameterError
from tchi_web.haptics.render import Region
from tchi_web.haptics.scene import (
    ContactMetrics,
    ContactTotals,
    HapticPipeline,
    HapticStep,
    Scene,
)
from tchi_web.training.adaptive import (
    CEILING,
    FLOOR,
    METHODS,
    Estimate,
    FixedSet,
    Method,
    Procedure,
    make_procedure,
)
from tchi_web.training.results import (
    KINDS,
    MIN_SCORED_TRIALS,
    TOUCH_RADIUS_M,
    Kind,
    SessionResult,
    TrialResult,
)
from tchi_web.training.technique import Technique, technique_text

if TYPE_CHECKING:
    from tchi_web.training.store import Store

__all__ = [
    "KINDS",
    "MIN_SCORED_TRIALS",
    "REGION_RADIUS_M",
    "TOUCH_RADIUS_M",
    "Feedback",
    "Kind",
    "SessionResult",
    "TrainingSession",
    "Trial",
    "TrialResult",
]

REGION_RADIUS_M = 0.02
"""Radius of the abnormal region, m (the sites are 45 mm apart along the spine, 63 mm across)."""


@dataclass(frozen=True, kw_only=True)
class Trial:
    """One trial: the hidden region's ``site`` (one of the 12 of ``assets/back.json``), its
    compliance ``difference`` (fraction: stiffness × (1 + difference) at its centre, blending
    to normal at `REGION_RADIUS_M`), its ``number`` (from 1) and ``started`` (Unix time, s)."""

    number: int
    site: str
    difference: float
    started: float

    @property
    def factor(self) -> float:
        """The region's stiffness factor, 1 + difference."""
        return 1.0 + self.difference


@dataclass(frozen=True, kw_only=True)
class Feedback:
    """The answer to one trial. ``reveal``: practice and demo show whether it was right and,
    after a wrong answer, the true site (a test shows nothing until the end)."""

    correct: bool
    answer: str
    true_site: str
    difference: float
    elapsed_s: float
    reveal: bool
    finished: bool
    technique: dict = field(default_factory=dict)

    @property
    def message(self) -> str:
        """What the student is told."""
        if not self.reveal:
            return "Answer recorded."
        how = technique_text(self.technique)
        if self.correct:
            return (
                f"Correct: the region was at {self.true_site} ({self.difference:.0%} stiffer). "
                f"{how}"
            )
        return (
            f"Not {self.answer}: the region was at {self.true_site} ({self.difference:.0%} "
            f"stiffer). {how}"
        )


def _finger_row(m: ContactTotals) -> dict:
    """One finger's figures in a trial (`TrialResult.fingers`)."""
    return {
        "path_m": m.path_m,
        "peak_force_n": m.peak_n,
        "mean_force_n": m.mean_force_n,
        "touched": m.touched,
    }


class TrainingSession:
    """One student's session on a scene with the back.

    Args:
        scene: a loaded scene with the back (its 12 ``sites``); its regions are replaced.
        student: the student's name or ID.
        kind: "practice", "test" or "demo".
        store: where results go (`open_store`); None keeps them in memory only.
        seed: seeds the sites' order (and the test's order of differences).
        method: the practice's adaptive procedure, "staircase" (default) or "quest".
        max_trials: a practice session's most trials (the procedure may end sooner).

    Raises:
        ParameterError: no back in the scene, an empty student, an unknown kind or method.
    """

    def __init__(
        self,
        scene: Scene,
        *,
        student: str,
        kind: Kind = "practice",
        store: Store | None = None,
        seed: int | None = None,
        method: Method = "staircase",
        max_trials: int = 40,
    ):
        if scene.anatomy is None or len(scene.anatomy.sites) != 12:
            raise ParameterError("training needs a scene with the back and its 12 sites")
        if not student.strip():
            raise ParameterError("student must not be empty")
        if kind not in KINDS:
            raise ParameterError(f"kind must be one of {', '.join(KINDS)}, got {kind!r}")
        if method not in METHODS:
            raise ParameterError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
        self.scene, self.student = scene, student.strip()
        self.kind: Kind = kind
        self.sites = {n: np.asarray(s["skin"], dtype=float) for n, s in scene.anatomy.sites.items()}
        self.normals = {
            n: np.asarray(s["normal"], dtype=float) for n, s in scene.anatomy.sites.items()
        }
        self.fingers = list(scene.device_names)
        """The devices' names: each a finger."""
        self.views = scene.views()
        """Each finger's scene (`Scene.for_device`): its own proxy on the same tissue."""
        self.pipelines = [HapticPipeline(view) for view in self.views]
        """Each finger's pipeline, in the scene's device order."""
        self.rng = np.random.default_rng(seed)
        self.procedure: Procedure | None
        if kind == "test":
            self.method = "fixed"
            self.procedure = FixedSet(seed=seed)
        elif kind == "practice":
            self.method = method
            options = {"max_trials": max_trials}
            self.procedure = make_procedure(method, **options)
        else:
            self.method, self.procedure = "demo", None
        self.results: list[TrialResult] = []
        self.trial: Trial | None = None
        self._trackers: list[ContactMetrics] = []
        self.store = store
        self.session_id = (
            store.start_session(self.student, kind, self.method) if store is not None else None
        )
        self._set_regions([])

    def _set_regions(self, regions: list[Region]) -> None:
        self.scene.set_regions(regions)
        for view in self.views:
            view.set_regions(regions)

    def finger_on(self, side: str) -> int:
        """Which finger palpates ``side`` ("left" or "right") of the spine: the device given
        that side's sites (`DeviceSlot.side`), else the first for left and the second (if
        there is one) for right."""
        for k, slot in enumerate(self.scene.devices):
            if slot.side == side:
                return k
        return 0 if side == "left" else min(1, len(self.fingers) - 1)

    @property
    def finished(self) -> bool:
        """The procedure needs no more trials (a demo goes on until `finish`)."""
        return self.procedure is not None and self.procedure.finished

    def next_trial(self, *, site: str | None = None, difference: float | None = None) -> Trial:
        """Hide the next region and start its clock. A demo takes the instructor's ``site`` and
        ``difference`` (fraction); practice and test choose them."""
        if self.trial is not None:
            raise ParameterError("answer the current trial first")
        if self.kind != "demo" and (site is not None or difference is not None):
            raise ParameterError("only a demo takes a site and a difference")
        if self.finished:
            raise ParameterError("the session is finished")
        if site is None:
            site = str(self.rng.choice(list(self.sites)))
        elif site not in self.sites:
            raise ParameterError(f"site must be one of {', '.join(self.sites)}, got {site!r}")
        if difference is None:
            difference = 0.3 if self.procedure is None else self.procedure.next_difference
        if not (math.isfinite(difference) and FLOOR <= difference <= CEILING):
            raise ParameterError(f"difference must be in {FLOOR}..{CEILING}, got {difference}")
        centre = tuple(float(c) for c in self.sites[site])
        region = Region(centre=centre, radius=REGION_RADIUS_M, factor=1.0 + difference, name=site)  # type: ignore[arg-type]
        self._set_regions([region])
        self.trial = Trial(
            number=len(self.results) + 1,
            site=site,
            difference=float(difference),
            started=time.time(),
        )
        self._trackers = [
            ContactMetrics(np.array(list(self.sites.values())), list(self.sites), TOUCH_RADIUS_M)
            for _ in self.pipelines
        ]
        return self.trial

    def observe(self, t: float, step: HapticStep, finger: int = 0) -> None:
        """Follow a fingertip (one rendered tick at time ``t``, s; ``finger``: the device's
        number in the scene) during the trial."""
        if self._trackers:
            self._trackers[finger].observe(t, step)

    def answer(
        self,
        site: str,
        elapsed_s: float,
        metrics: ContactTotals | list[ContactTotals | None] | None = None,
    ) -> Feedback:
        """The student names ``site`` after ``elapsed_s`` seconds; stored at once. What the
        fingers did is ``metrics`` when given (the servo loop's, from every tick of the trial;
        a list, one per finger), else what `observe` followed. The trial's figures are the
        fingers' together (paths added, the highest peak, the mean over their contact, the
        dwell times added), and each one's are kept too (`TrialResult.fingers`)."""
        trial, trackers = self.trial, self._trackers
        if trial is None or not trackers:
            raise ParameterError("no trial is running: call next_trial first")
        if site not in self.sites:
            raise ParameterError(f"site must be one of {', '.join(self.sites)}, got {site!r}")
        if not (math.isfinite(elapsed_s) and elapsed_s >= 0):
            raise ParameterError(f"elapsed_s must be >= 0 s, got {elapsed_s}")
        correct = site == trial.site
        given = metrics if isinstance(metrics, list) else [metrics]
        each = [
            m if k < len(given) and (m := given[k]) is not None else tracker.totals()
            for k, tracker in enumerate(trackers)
        ]
        did = ContactTotals.combined(each)
        result = TrialResult(
            number=trial.number,
            site=trial.site,
            difference=trial.difference,
            started=trial.started,
            answer=site,
            correct=correct,
            time_s=float(elapsed_s),
            path_m=did.path_m,
            peak_force_n=did.peak_n,
            mean_force_n=did.mean_force_n,
            touched=did.touched,
            fingers={name: _finger_row(m) for name, m in zip(self.fingers, each, strict=True)},
            technique=Technique.from_totals(each).figures(),
        )
        self.results.append(result)
        if self.procedure is not None:
            self.procedure.update(trial.difference, correct)
        if self.store is not None and self.session_id is not None:
            self.store.add_trial(self.session_id, result)
        self.trial, self._trackers = None, []
        return Feedback(
            correct=correct,
            answer=site,
            true_site=trial.site,
            difference=trial.difference,
            elapsed_s=float(elapsed_s),
            reveal=self.kind != "test",
            finished=self.finished,
            technique=result.technique,
        )

    def estimate(self) -> Estimate | None:
        """The Weber fraction so far (None for a demo)."""
        return None if self.procedure is None else self.procedure.estimate()

    def finish(self) -> SessionResult:
        """End the session (an unanswered trial is dropped) and score it."""
        self.trial, self._trackers = None, []
        self._set_regions([])
        n = len(self.results)
        e = self.estimate() if n >= MIN_SCORED_TRIALS else None
        result = SessionResult(
            student=self.student,
            kind=self.kind,
            method=self.method,
            weber_fraction=None if e is None else e.weber,
            weber_ci=None if e is None else (e.low, e.high),
            accuracy=sum(r.correct for r in self.results) / n if n else 0.0,
            mean_time_s=sum(r.time_s for r in self.results) / n if n else 0.0,
            trials=list(self.results),
            session_id=self.session_id,
        )
        if self.store is not None and self.session_id is not None:
            self.store.finish_session(self.session_id, result)
        return result
