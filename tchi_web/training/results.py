"""What a training session keeps: an answered trial's and a session's results (SI units).

These records are what `tchi_web.training.session.TrainingSession` produces and what the store
(`tchi_web.training.store`) writes and reads back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from tchi_web.haptics.scene import TOUCH_RADIUS_M

__all__ = ["KINDS", "MIN_SCORED_TRIALS", "TOUCH_RADIUS_M", "Kind", "SessionResult", "TrialResult"]

Kind = Literal["practice", "test", "demo"]
KINDS: tuple[Kind, ...] = ("practice", "test", "demo")
MIN_SCORED_TRIALS = 10
"""A session ended with fewer answers than this gets no Weber fraction (too few to say)."""


@dataclass(frozen=True, kw_only=True)
class TrialResult:
    """What is kept of one answered trial (SI units).

    Attributes:
        number, site, difference, started: as in `Trial`.
        answer, correct: the site named and whether it was the right one.
        time_s: detection time, from the trial's start to the answer, s.
        path_m: length of the fingertip's path during the trial, m.
        peak_force_n, mean_force_n: peak and mean rendered force in contact, N.
        touched: site -> time in contact within `TOUCH_RADIUS_M` of it, s.
        fingers: each finger's own figures (one per device of the scene): name ->
            {"path_m", "peak_force_n", "mean_force_n", "touched"}; the fields above are theirs
            together. Empty in a store's trial written before fingers were kept.
        technique: the fingers' technique over the trial's sites, together
            (`tchi_web.training.technique.Technique.figures`); empty in a store's trial written
            before it was kept.
    """

    number: int
    site: str
    difference: float
    started: float
    answer: str
    correct: bool
    time_s: float
    path_m: float
    peak_force_n: float
    mean_force_n: float
    touched: dict[str, float] = field(default_factory=dict)
    fingers: dict[str, dict] = field(default_factory=dict)
    technique: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class SessionResult:
    """A session's score: the Weber fraction (the 70.7% point, see `tchi_web.training.adaptive`)
    and its 95% interval (None for a demo, or with fewer than `MIN_SCORED_TRIALS` answers),
    accuracy (fraction correct),
    mean detection time (s) and the trials."""

    student: str
    kind: Kind
    method: str
    weber_fraction: float | None
    weber_ci: tuple[float, float] | None
    accuracy: float
    mean_time_s: float
    trials: list[TrialResult]
    session_id: int | None = None
