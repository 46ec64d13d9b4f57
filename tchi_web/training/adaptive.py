"""Adaptive difficulty and the threshold estimate: the Weber fraction of compliance.

A trial hides one region of abnormal compliance (stiffness × (1 + difference)) at one of the 12
paraspinal sites; the student names the site. Chance is 1/12. The probability of a correct
answer against the difference Δ (a fraction) is modelled, on x = log10 Δ, by a Weibull function
(as in QUEST+, Watson 2017):

    p(x) = 1 - λ - (1 - γ - λ)·exp(-10^(β·(x - t)))

with γ = `CHANCE` = 1/12, lapse λ = `LAPSE`, slope β and location t.

**The Weber fraction** reported by tchi-web is the difference Δ at which localisation is correct
with probability `CRITERION` = 70.7%: the point a 2-down-1-up staircase converges on (Levitt
1971), hence the smallest compliance difference the student finds reliably.

Three procedures choose the differences and estimate that point, each with its uncertainty
(a 95% interval):

- `Staircase`: transformed up-down staircase on a log scale, starting at an obvious 60%; the
  estimate is the geometric mean of the reversal levels after the first two.
- `QuestPlus`: QUEST+ (the ``questplus`` package): each trial at the difference that minimises
  the expected entropy of the posterior over (t, β); the estimate is the posterior of the
  70.7% point.
- `FixedSet`: the pre/post test's fixed, documented differences (`TEST_DIFFERENCES`) in a seeded
  random order; the estimate is the same posterior as QUEST+'s.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tchi_web.core import ParameterError

__all__ = [
    "CHANCE",
    "CRITERION",
    "LAPSE",
    "METHODS",
    "TEST_DIFFERENCES",
    "Estimate",
    "FixedSet",
    "Method",
    "Procedure",
    "QuestPlus",
    "Staircase",
    "localisation_probability",
    "make_procedure",
    "posterior_estimate",
    "weber_point",
]

SITES = 12
CHANCE = 1.0 / SITES
"""Probability of naming the right site by guessing."""
LAPSE = 0.02
"""Probability of a wrong answer however obvious the region (a slip)."""
CRITERION = 2.0**-0.5
"""70.7% correct: where 2-down-1-up converges; the Weber fraction is the difference there."""
FLOOR, CEILING = 0.02, 1.0
"""The range of compliance differences a trial can have (2% to 100%)."""
START = 0.6
"""The first practice trial's difference: obvious (60%)."""
TEST_DIFFERENCES = (0.07, 0.10, 0.14, 0.20, 0.28, 0.39, 0.60)
"""The pre/post test's differences, each `TEST_REPEATS` times: they span the VHB study's 7%
(the best seen in practice), 14% and 28% (the post- and pre-test group means) and 39% (not
mastered in the pre-test)."""
TEST_REPEATS = 4

Method = Literal["staircase", "quest"]
METHODS: tuple[Method, ...] = ("staircase", "quest")

# The posterior's grid: location t (log10 Δ) and slope β of the Weibull function.
_LOCATIONS = np.linspace(math.log10(0.01), math.log10(1.5), 121)
_SLOPES = np.array([1.0, 1.5, 2.0, 3.0, 4.5, 6.0])
_LEVELS = np.log10(np.geomspace(FLOOR, CEILING, 35))


def _weibull(x, t, slope):
    return 1.0 - LAPSE - (1.0 - CHANCE - LAPSE) * np.exp(-(10.0 ** (slope * (x - t))))


def localisation_probability(difference, threshold: float, slope: float = 3.0):
    """P(correct) at ``difference`` (fraction, scalar or array) for a student whose Weber
    fraction (the 70.7% point) is ``threshold`` and whose Weibull slope is ``slope``."""
    x = np.log10(np.asarray(difference, dtype=float))
    t = math.log10(threshold) - _weber_offset(slope)
    return _weibull(x, t, slope)


def _weber_offset(slope):
    """log10 Δ(70.7%) - t for the Weibull above."""
    q = (1.0 - LAPSE - CRITERION) / (1.0 - CHANCE - LAPSE)
    return np.log10(-np.log(q)) / slope


def weber_point(location, slope):
    """The 70.7% point Δ (fraction) of a Weibull with location t (log10) and slope β."""
    return 10.0 ** (np.asarray(location) + _weber_offset(np.asarray(slope)))


@dataclass(frozen=True)
class Estimate:
    """A Weber fraction and its 95% interval (fractions); ``trials`` it rests on."""

    weber: float
    low: float
    high: float
    trials: int


class Procedure(ABC):
    """Chooses each trial's difference and estimates the Weber fraction from the answers."""

    def __init__(self) -> None:
        self.history: list[tuple[float, bool]] = []  # (difference, correct)

    @property
    @abstractmethod
    def next_difference(self) -> float:
        """The next trial's compliance difference (fraction)."""

    @property
    @abstractmethod
    def finished(self) -> bool:
        """No more trials are needed."""

    def update(self, difference: float, correct: bool) -> None:
        """Record one answer."""
        self.history.append((float(difference), bool(correct)))

    def estimate(self) -> Estimate | None:
        """The Weber fraction so far (None before any answer)."""
        return posterior_estimate(self.history)


class Staircase(Procedure):
    """A transformed up-down staircase on log10 Δ (Levitt 1971).

    ``down`` correct answers in a row make the next trial subtler by one step, one wrong answer
    makes it more obvious; 2-down-1-up converges on 70.7% correct. Steps are
    ``first_step_log10`` until ``coarse_reversals`` reversals, then ``step_log10``. It ends
    after ``max_reversals`` reversals or ``max_trials`` trials.
    """

    def __init__(
        self,
        *,
        start: float = START,
        down: int = 2,
        up: int = 1,
        first_step_log10: float = 0.2,
        step_log10: float = 0.1,
        coarse_reversals: int = 2,
        max_reversals: int = 12,
        max_trials: int = 60,
    ):
        super().__init__()
        if not FLOOR <= start <= CEILING:
            raise ParameterError(f"start must be in {FLOOR}..{CEILING}, got {start}")
        if down < 1 or up < 1 or max_trials < 1 or max_reversals < 1:
            raise ParameterError("down, up, max_trials and max_reversals must be >= 1")
        self.down, self.up = down, up
        self.first_step, self.step = first_step_log10, step_log10
        self.coarse = coarse_reversals
        self.max_reversals, self.max_trials = max_reversals, max_trials
        self.level = math.log10(start)
        self.reversals: list[float] = []  # log10 Δ at each reversal
        self._run = 0  # signed: +k correct in a row, -k wrong in a row
        self._direction = 0  # -1 going subtler, +1 going more obvious

    @property
    def next_difference(self) -> float:
        return 10.0**self.level

    @property
    def finished(self) -> bool:
        return len(self.reversals) >= self.max_reversals or len(self.history) >= self.max_trials

    def update(self, difference: float, correct: bool) -> None:
        super().update(difference, correct)
        self._run = max(self._run, 0) + 1 if correct else min(self._run, 0) - 1
        move = 0
        if self._run >= self.down:
            move, self._run = -1, 0
        elif -self._run >= self.up:
            move, self._run = 1, 0
        if move == 0:
            return
        if self._direction and move != self._direction:
            self.reversals.append(self.level)
        self._direction = move
        step = self.first_step if len(self.reversals) < self.coarse else self.step
        lo, hi = math.log10(FLOOR), math.log10(CEILING)
        self.level = min(hi, max(lo, self.level + move * step))

    def estimate(self) -> Estimate | None:
        """Geometric mean of the reversals after the first ``coarse_reversals`` (at least
        two), its 95% interval from their standard error; the posterior before that."""
        used = self.reversals[self.coarse :]
        if len(used) < 2:
            return super().estimate()
        logs = np.array(used)
        half = 1.96 * logs.std(ddof=1) / math.sqrt(len(logs))
        m = float(logs.mean())
        return Estimate(10.0**m, 10.0 ** (m - half), 10.0 ** (m + half), len(self.history))


class QuestPlus(Procedure):
    """QUEST+ (Watson 2017) through the ``questplus`` package, over the Weibull above."""

    def __init__(self, *, max_trials: int = 40):
        super().__init__()
        import questplus

        self.max_trials = max_trials
        self._qp = questplus.QuestPlusWeibull(
            intensities=_LEVELS.tolist(),
            thresholds=_LOCATIONS.tolist(),
            slopes=_SLOPES.tolist(),
            lower_asymptotes=[CHANCE],
            lapse_rates=[LAPSE],
            responses=["Correct", "Incorrect"],
            stim_scale="log10",
        )

    @property
    def next_difference(self) -> float:
        if not self.history:
            return START  # the first trial is obvious, as in every procedure here
        return float(10.0**self._qp.next_intensity)

    @property
    def finished(self) -> bool:
        return len(self.history) >= self.max_trials

    def update(self, difference: float, correct: bool) -> None:
        super().update(difference, correct)
        x = float(_LEVELS[np.argmin(np.abs(_LEVELS - math.log10(difference)))])
        self._qp.update(intensity=x, response="Correct" if correct else "Incorrect")


class FixedSet(Procedure):
    """The test's fixed differences (`TEST_DIFFERENCES` × `TEST_REPEATS`), seeded order."""

    def __init__(
        self, *, seed: int | None = None, differences=TEST_DIFFERENCES, repeats=TEST_REPEATS
    ):
        super().__init__()
        order = np.repeat(np.asarray(differences, dtype=float), repeats)
        np.random.default_rng(seed).shuffle(order)
        self.order = order.tolist()

    @property
    def next_difference(self) -> float:
        return self.order[min(len(self.history), len(self.order) - 1)]

    @property
    def finished(self) -> bool:
        return len(self.history) >= len(self.order)


def make_procedure(method: Method, **options) -> Procedure:
    """A practice procedure by name: "staircase" or "quest"."""
    if method == "staircase":
        return Staircase(**options)
    if method == "quest":
        return QuestPlus(**options)
    raise ParameterError(f"method must be one of {', '.join(METHODS)}, got {method!r}")


def posterior_estimate(history) -> Estimate | None:
    """The posterior of the 70.7% point given ``history`` [(difference, correct), ...]: the
    posterior median and its 2.5-97.5% interval, on the grid of (t, β) with a flat prior."""
    if not history:
        return None
    d = np.array([h[0] for h in history], dtype=float)
    c = np.array([h[1] for h in history], dtype=bool)
    x = np.log10(np.clip(d, 1e-6, None))[:, None, None]
    p = _weibull(x, _LOCATIONS[None, :, None], _SLOPES[None, None, :])
    loglik = np.where(c[:, None, None], np.log(p), np.log1p(-p)).sum(axis=0)
    w = np.exp(loglik - loglik.max()).ravel()
    w /= w.sum()
    points = np.log10(weber_point(_LOCATIONS[:, None], _SLOPES[None, :])).ravel()
    order = np.argsort(points)
    cdf = np.cumsum(w[order])
    low, mid, high = (points[order][np.searchsorted(cdf, q)] for q in (0.025, 0.5, 0.975))
    return Estimate(float(10.0**mid), float(10.0**low), float(10.0**high), len(history))
