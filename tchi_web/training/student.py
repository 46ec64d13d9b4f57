"""A simulated student: palpates through the real pipeline, perceives with noise, answers.

`SimulatedStudent` presses each of the 12 sites ``press_m`` deep along its normal through a
finger's pipeline (as a finger would), reads the rendered force along the normal and so a
stiffness k = F / depth, perceives it with multiplicative noise k·exp(σ·ε), ε ~ N(0, 1), and,
as an osteopath compares the two sides of the spine, takes the level whose left/right ratio is
most unequal and answers its stiffer side. σ is set so that the student's Weber fraction (the
70.7% point of `tchi_web.training.adaptive`) is ``weber``: `noise_for_weber` finds it from the
exact probability of that decision (`correct_probability`), which is also the direct
Monte-Carlo-free check of what the pipeline gives.

Learning: a student's Weber fraction goes geometrically from ``weber`` to ``final_weber`` over
``sessions`` practice sessions (`weber_in_session`).

Diagnosis (`SimulatedStudent.examine`, an `ExamSession`): the student probes segment-sides in
a systematic order (head to feet; left, midline, right), a ``coverage`` share of them: it meets
the skin along the normal from 10 mm out (the height where contact begins), presses in at
`PROBE_SPEED_M_S` up to `PROBE_FORCE_N` and releases. From each probe it perceives, each with
its own noise (`EXAM_NOISE`, times ``exam_noise``): the height (m), the secant stiffness at
`STIFFNESS_AT_N` (log), the press-release loop's share of energy not returned (hysteresis), and
whether the patient reacted. It marks an asymmetry where one side meets the skin more than
`ASYMMETRY_M` higher than the other; boggy tissue where a side's hysteresis is `BOGGY_SHARE`
above the other side's; a texture change where a side's stiffness differs from its own side's
neighbours (the median of `NEIGHBOURS` segments up and down, boggy tissue left out) by more
than `TEXTURE_LOG` (not where it found boggy tissue, which stiffens the press); a restriction
where the midline's spring test (the force `SPRING_DEPTH_M` past first contact) exceeds its
neighbours' by more than `RESTRICTION_LOG`; tenderness where the patient
reacted. A practising student's noise shrinks as its Weber fraction does.

Fingers (`TrainingSession.fingers`): where a finger palpates each side of the spine (two
thumbs), the student presses both sides of a level at once, one finger each, and compares them;
with one finger for both it presses the left site, then the right. The palpation then takes
half as long (`PALPATION_S`). A successive
comparison may also carry ``memory_noise``: extra noise on the remembered first press, a
fraction of σ (0 by default: the same perception either way, an assumption the bench varies).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from tchi_web.core import ParameterError, Vec3
from tchi_web.haptics.findings import SEGMENTS, SIDES
from tchi_web.training.adaptive import CRITERION, LAPSE, Method
from tchi_web.training.cases import Case
from tchi_web.training.course import Course
from tchi_web.training.exam import UNITS, ExamKind, ExamResult, ExamSession, Mark, unit_name
from tchi_web.training.session import SessionResult, TrainingSession

__all__ = [
    "SimulatedStudent",
    "correct_probability",
    "exam_finger",
    "exam_once",
    "noise_for_weber",
    "run_course",
    "run_exams",
]

_ERF = np.frompyfunc(math.erf, 1, 1)
PAIRS = 6
"""Levels (T2..T12) of left/right site pairs."""
APPROACH_M = 0.01
"""The student starts each press this far off the skin, m."""
PRESS_STEPS = 12
HOLD_STEPS = 3
"""Ticks held at full depth before reading the force: the tissue's damping then adds nothing."""
TICK_S = 0.001
PALPATION_S = 8.0
"""The palpation's share of a trial's detection time with one finger (12 presses), s; two
fingers press the six levels in pairs, in half of it."""
DECISION_S = 4.0
"""The decision's share of a trial's time at a Weber fraction of 10%, s (it grows with it)."""
PROBE_SPEED_M_S = 0.1
"""How fast an exam's probe goes in and out, m/s."""
APPROACH_STEPS = 10
"""Off the skin the probe moves this many of its steps a tick (1 mm a tick)."""
PROBE_FORCE_N = 6.0
"""How hard it presses, N (enough to elicit a tender point)."""
STIFFNESS_AT_N = 2.0
"""The force at which it reads the secant stiffness, N (well above the TCHI's free-space
force, which no lighter press can go below)."""
ASYMMETRY_M = 0.001
BOGGY_SHARE = 0.15
TEXTURE_LOG = 0.08
RESTRICTION_LOG = 0.06
NEIGHBOURS = 3
SPRING_DEPTH_M = 0.003
"""The spring test's reading: the force this far past first contact, m."""
"""The differences a student marks a finding at (see the module docstring)."""
EXAM_NOISE = {
    "asymmetry": 0.0004,
    "boggy": 0.04,
    "texture": 0.04,
    "restriction": 0.025,
    "tenderness": 0.08,
}
"""Each cue's perceptual noise at ``exam_noise`` 1: the height's (m), the hysteresis's
(share), the stiffness's (log), and the chance of missing a reaction."""


def correct_probability(difference, sigma: float):
    """P(correct) of the pairwise decision at ``difference`` with perceptual noise ``sigma``
    (without lapses): the abnormal pair's log ratio r ~ N(log(1 + Δ), 2σ²) must be the largest
    in size of the six and positive; the other five are N(0, 2σ²)."""
    d = np.atleast_1d(np.asarray(difference, dtype=float))
    s = math.sqrt(2.0) * sigma
    r = np.linspace(0.0, np.log1p(d.max()) + 8 * s, 4001)
    others = np.asarray(_ERF(r / (s * math.sqrt(2.0))), dtype=float) ** (
        PAIRS - 1
    )  # P(|N(0, s²)| < r)
    mu = np.log1p(d)[:, None]
    density = np.exp(-0.5 * ((r[None, :] - mu) / s) ** 2) / (s * math.sqrt(2.0 * math.pi))
    p = np.trapezoid(density * others[None, :], r, axis=1)
    return p if np.ndim(difference) else float(p[0])


@lru_cache(maxsize=256)
def noise_for_weber(weber: float) -> float:
    """σ for which the student (with `LAPSE`) is correct `CRITERION` of the time at ``weber``."""
    if not 0.005 <= weber <= 2.0:
        raise ParameterError(f"weber must be in 0.005..2, got {weber}")
    target = (CRITERION - LAPSE / 12) / (1 - LAPSE)
    # P(correct) falls as σ grows: regula falsi with the Illinois step on [1e-4, 5] to 1e-10
    # (a dozen evaluations, where bisection takes 36)
    a, b = 1e-4, 5.0
    fa, fb = correct_probability(weber, a) - target, correct_probability(weber, b) - target
    side = 0
    while b - a > 1e-10:
        c = b - fb * (b - a) / (fb - fa)
        c = min(max(c, a + 1e-12), b - 1e-12)
        fc = correct_probability(weber, c) - target
        if fc == 0.0:
            return c
        if (fc > 0) == (fa > 0):
            a, fa = c, fc
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b, fb = c, fc
            if side == 1:
                fa *= 0.5
            side = 1
        if abs(fc) < 1e-13:
            return c
    return 0.5 * (a + b)


@dataclass
class SimulatedStudent:
    """A student with Weber fraction ``weber`` (fraction) that learns to ``final_weber``.

    Args:
        weber: the Weber fraction at the first session.
        final_weber: at the last of ``sessions`` practice sessions (None: no learning).
        press_m: how deep each site is pressed, m.
        seed: the student's perceptual noise and lapses.
        perceive: "pipeline" palpates through the rendering; "ideal" perceives the region's
            true stiffness factor directly (fast, for cohorts).
    """

    weber: float
    final_weber: float | None = None
    sessions: int = 6
    press_m: float = 0.008
    seed: int | None = None
    perceive: str = "pipeline"
    memory_noise: float = 0.0
    """Extra noise on the first press of a one-finger (successive) comparison, a fraction
    of σ; two fingers compare at once, without it."""
    exam_noise: float = 1.0
    """Scales every cue's noise in an exam (`EXAM_NOISE`); 0: a perfect examiner."""
    coverage: float = 1.0
    """The share of segment-sides an exam probes."""

    def __post_init__(self) -> None:
        if self.perceive not in ("pipeline", "ideal"):
            raise ParameterError(f"perceive must be pipeline or ideal, got {self.perceive!r}")
        if not (math.isfinite(self.exam_noise) and self.exam_noise >= 0):
            raise ParameterError(f"exam_noise must be >= 0, got {self.exam_noise}")
        if not (math.isfinite(self.coverage) and 0 < self.coverage <= 1):
            raise ParameterError(f"coverage must be in (0, 1], got {self.coverage}")
        noise_for_weber(self.weber)
        self.rng = np.random.default_rng(self.seed)
        self.session_index = 0
        self.clock_s = 0.0  # the student's own clock, s: ticks are never repeated

    def weber_in_session(self, k: int) -> float:
        """The Weber fraction in practice session ``k`` (0-based; tests use the nearest)."""
        if self.final_weber is None or self.sessions <= 1:
            return self.weber
        f = min(max(k, 0), self.sessions - 1) / (self.sessions - 1)
        return self.weber * (self.final_weber / self.weber) ** f

    def press(self, session: TrainingSession, sites: list[str]) -> list[float]:
        """Press ``sites`` at once, each with the finger that palpates its side
        (`TrainingSession.finger_on`; no two with the same finger), ``press_m`` deep along its
        normal through that finger's pipeline: each one's rendered force / depth, N/m."""
        fingers = [session.finger_on(site.split(" ")[1]) for site in sites]
        skins = [session.sites[site] for site in sites]
        normals = [session.normals[site] for site in sites]
        for f, skin, normal in zip(fingers, skins, normals, strict=True):
            session.pipelines[f].reset(skin + APPROACH_M * normal)
        t = self.clock_s
        forces = [0.0] * len(sites)
        for k in range(PRESS_STEPS + HOLD_STEPS + 1):
            depth = -APPROACH_M + (APPROACH_M + self.press_m) * min(k / PRESS_STEPS, 1.0)
            for i, (f, skin, normal) in enumerate(zip(fingers, skins, normals, strict=True)):
                step = session.pipelines[f].step(t, skin - depth * normal)
                session.observe(t, step, f)
                forces[i] = float(np.dot(step.rendered, normal))
            t += TICK_S
        self.clock_s = t + TICK_S
        return [force / self.press_m for force in forces]

    def press_level(self, session: TrainingSession, level: str) -> tuple[float, float, bool]:
        """Both sides of ``level``: at once where two fingers palpate them (one each), else
        the left then the right with the one finger. (left, right) N/m, and whether at once."""
        sites = [f"{level} left", f"{level} right"]
        if session.finger_on("left") != session.finger_on("right"):
            left, right = self.press(session, sites)
            return left, right, True
        return self.press(session, sites[:1])[0], self.press(session, sites[1:])[0], False

    def palpate_and_answer(self, session: TrainingSession, weber: float) -> str:
        """Palpate every level's two sites (or perceive them ideally, `perceive`) and name the
        most different one: at once with a finger each, else in turn, the first press then
        remembered with ``memory_noise``."""
        sigma = noise_for_weber(weber)
        names = list(session.sites)
        successive = session.finger_on("left") == session.finger_on("right")
        if self.perceive == "pipeline":
            felt_k: dict[str, float] = {}
            for level in dict.fromkeys(n.split(" ")[0] for n in names):
                left, right, _ = self.press_level(session, level)
                felt_k[f"{level} left"], felt_k[f"{level} right"] = left, right
            k = np.array([felt_k[n] for n in names])
        else:
            trial = session.trial
            assert trial is not None
            k = np.array([trial.factor if n == trial.site else 1.0 for n in names])
        if self.rng.random() < LAPSE:
            return str(self.rng.choice(names))
        felt = np.log(np.maximum(k, 1e-9)) + sigma * self.rng.standard_normal(len(k))
        if successive and self.memory_noise > 0:  # the left remembered while the right is felt
            first = np.array([n.endswith(" left") for n in names])
            felt[first] += self.memory_noise * sigma * self.rng.standard_normal(int(first.sum()))
        by_level: dict[str, dict[str, float]] = {}
        for n, v in zip(names, felt, strict=True):
            level, side = n.split(" ")
            by_level.setdefault(level, {})[side] = v
        level = max(by_level, key=lambda lv: abs(by_level[lv]["left"] - by_level[lv]["right"]))
        sides = by_level[level]
        return f"{level} {'left' if sides['left'] > sides['right'] else 'right'}"

    def do_session(self, session: TrainingSession, *, weber: float | None = None) -> SessionResult:
        """Every trial of ``session`` to the end; detection time grows with the palpation."""
        w = self.weber_in_session(self.session_index) if weber is None else weber
        while not session.finished:
            session.next_trial()
            answer = self.palpate_and_answer(session, w)
            session.answer(answer, self.trial_time_s(session, w))
        return session.finish()

    def trial_time_s(self, session: TrainingSession, weber: float) -> float:
        """A trial's detection time, s: the palpation (`PALPATION_S` for the 12 presses in
        turn, half when a finger each presses the two sides at once) and the decision
        (`DECISION_S` at 10%, growing with the Weber fraction)."""
        at_once = session.finger_on("left") != session.finger_on("right")
        palpation = PALPATION_S / (2 if at_once else 1)
        return float(palpation + DECISION_S * weber / 0.1 * self.rng.uniform(0.7, 1.3))

    # ---------------------------------------------------------------- diagnosis
    def examine(self, exam: ExamSession, *, noise: float | None = None) -> list[Mark]:
        """Probe ``exam``'s segment-sides (`probe`) and mark what it perceives (`diagnose`)."""
        return self.diagnose(self.probe(exam), noise=noise)

    def probe(self, exam: ExamSession) -> dict[str, dict[str, float]]:
        """Probe a `coverage` share of ``exam``'s segment-sides, in a systematic order, through
        its pipelines: each probed segment-side's cues by `unit_name` (height m, secant stiffness
        N/m, hysteresis share, reacted 0 or 1), those where the skin was met."""
        units = list(UNITS)
        if self.coverage < 1.0:
            keep = self.rng.choice(
                len(units), max(1, round(self.coverage * len(units))), replace=False
            )
            units = [units[i] for i in sorted(keep)]
        cues = {unit_name(u): self._probe(exam, u) for u in units}
        return {k: v for k, v in cues.items() if v is not None}

    def diagnose(
        self, cues: dict[str, dict[str, float]], *, noise: float | None = None
    ) -> list[Mark]:
        """The marks this student makes from probed ``cues`` (`probe`), each cue perceived with
        its noise (``noise`` scales `EXAM_NOISE`; default this student's in its session)."""
        scale = self.exam_scale() if noise is None else noise
        return _diagnose({k: self._perceived(v, scale) for k, v in cues.items()})

    def exam_scale(self) -> float:
        """This student's exam noise in its current session: `exam_noise`, shrinking with
        practice as the Weber fraction does."""
        return self.exam_noise * self.weber_in_session(self.session_index) / self.weber

    def _probe(self, exam: ExamSession, unit: tuple[str, str]) -> dict[str, float] | None:
        """One probe of ``unit``: its height (m), secant stiffness at `STIFFNESS_AT_N` (N/m),
        hysteresis (share) and whether the patient reacted; None if the skin was not met."""
        name = unit_name(unit)
        finger = exam_finger(exam, unit[1])
        pipe = exam.pipelines[finger]
        skin, normal = exam.unit_point(name)
        before = exam.reactions()
        step_m = PROBE_SPEED_M_S * TICK_S
        pipe.reset(skin + APPROACH_M * normal)
        t, depth, top = self.clock_s, -APPROACH_M, None
        step = APPROACH_STEPS * step_m  # through the air in strides, then slowly onto the skin
        while depth < APPROACH_M and top is None:
            s = pipe.step(t, skin - depth * normal)
            exam.observe(t, s, finger)
            t += TICK_S
            if s.in_contact and step > step_m:  # back one stride, then on at the probe's pace
                depth -= step
                step = step_m
            elif s.in_contact:
                top = depth
            else:
                depth += step
        if top is None:
            self.clock_s = t
            return None
        loading: list[tuple[float, float]] = [(0.0, 0.0)]
        while depth < top + 0.03 and loading[-1][1] < PROBE_FORCE_N:
            depth += step_m
            s = pipe.step(t, skin - depth * normal)
            exam.observe(t, s, finger)
            t += TICK_S
            loading.append((depth - top, float(np.dot(s.rendered, normal))))
        unloading: list[tuple[float, float]] = []
        while depth > top:
            depth -= step_m
            s = pipe.step(t, skin - depth * normal)
            exam.observe(t, s, finger)
            t += TICK_S
            unloading.append((depth - top, float(np.dot(s.rendered, normal))))
        self.clock_s = t + 0.05  # lifting to the next one
        d_in, f_in = np.array(loading).T
        d_out, f_out = np.array(unloading).T
        took, gave = np.trapezoid(f_in, d_in), -np.trapezoid(f_out, d_out)
        return {
            "height_m": -top,
            "stiffness_n_per_m": STIFFNESS_AT_N / float(np.interp(STIFFNESS_AT_N, f_in, d_in)),
            "spring_n": float(np.interp(SPRING_DEPTH_M, d_in, f_in)),
            "hysteresis": float((took - gave) / took) if took > 0 else 0.0,
            "reacted": float(exam.reactions() > before),
        }

    def _perceived(self, cue: dict[str, float], scale: float) -> dict[str, float]:
        """A probe's cues as this student perceives them (`EXAM_NOISE` × ``scale``)."""
        n = self.rng.standard_normal(4)
        missed = self.rng.random() < EXAM_NOISE["tenderness"] * scale
        return {
            "height_m": cue["height_m"] + EXAM_NOISE["asymmetry"] * scale * n[0],
            "log_k": math.log(cue["stiffness_n_per_m"]) + EXAM_NOISE["texture"] * scale * n[1],
            "log_spring": math.log(max(cue["spring_n"], 1e-6))
            + EXAM_NOISE["restriction"] * scale * n[3],
            "hysteresis": cue["hysteresis"] + EXAM_NOISE["boggy"] * scale * n[2],
            "reacted": float(cue["reacted"] > 0 and not missed),
        }


def exam_finger(exam: ExamSession, side: str) -> int:
    """The finger that probes ``side`` in an exam: the one palpating that side of the spine
    (`DeviceSlot.side`), else the first (the midline too)."""
    for k, slot in enumerate(exam.scene.devices):
        if slot.side == side:
            return k
    return 0


def _diagnose(felt: dict[str, dict[str, float]]) -> list[Mark]:
    """The marks a student makes from what it perceived at each probed segment-side (see the
    module docstring)."""
    marks: list[Mark] = []

    def at(segment: str, side: str) -> dict[str, float] | None:
        return felt.get(f"{segment} {side}")

    boggy: set[tuple[str, str]] = set()
    for seg in SEGMENTS:
        left, right = at(seg, "left"), at(seg, "right")
        if left is None or right is None:
            continue
        dh = left["height_m"] - right["height_m"]
        if abs(dh) > ASYMMETRY_M:
            marks.append(Mark(seg, "left" if dh > 0 else "right", "asymmetry"))
        for side, this, other in (("left", left, right), ("right", right, left)):
            if this["hysteresis"] - other["hysteresis"] > BOGGY_SHARE:
                marks.append(Mark(seg, side, "boggy"))  # type: ignore[arg-type]
                boggy.add((seg, side))

    def usual(k: int, side: str, cue: str = "log_k") -> float | None:
        """A cue (log) of the same side's neighbours, `NEIGHBOURS` up and down, not counting
        boggy tissue: their median."""
        near = [
            c[cue]
            for j in range(k - NEIGHBOURS, k + NEIGHBOURS + 1)
            if j != k and 0 <= j < len(SEGMENTS) and (SEGMENTS[j], side) not in boggy
            if (c := at(SEGMENTS[j], side)) is not None
        ]
        return float(np.median(near)) if near else None

    for k, seg in enumerate(SEGMENTS):
        for side in ("left", "right"):
            this, around = at(seg, side), usual(k, side)
            if this is None or around is None or (seg, side) in boggy:
                continue
            if abs(this["log_k"] - around) > TEXTURE_LOG:
                marks.append(Mark(seg, side, "texture"))  # type: ignore[arg-type]
        mid, around = at(seg, "midline"), usual(k, "midline", "log_spring")
        if mid is not None and around is not None and mid["log_spring"] - around > RESTRICTION_LOG:
            marks.append(Mark(seg, "midline", "restriction"))
        for side in SIDES:
            this = at(seg, side)
            if this is not None and this["reacted"]:
                marks.append(Mark(seg, side, "tenderness"))  # type: ignore[arg-type]
    return marks


def run_course(
    scene,
    student: SimulatedStudent,
    *,
    name: str,
    store=None,
    seed: int = 0,
    method: Method = "staircase",
) -> list[SessionResult]:
    """A pre-test, ``student.sessions`` practice sessions, a post-test (the VHB study's course).

    The pre-test is taken at the first session's Weber fraction, the post-test at the last's.
    """
    results = []
    first, last = student.weber_in_session(0), student.weber_in_session(student.sessions - 1)
    pre = TrainingSession(scene, student=name, kind="test", store=store, seed=seed)
    results.append(student.do_session(pre, weber=first))
    for k in range(student.sessions):
        student.session_index = k
        s = TrainingSession(
            scene, student=name, kind="practice", store=store, seed=seed + k + 1, method=method
        )
        results.append(student.do_session(s))
    post = TrainingSession(scene, student=name, kind="test", store=store, seed=seed + 99)
    results.append(student.do_session(post, weber=last))
    return results


def run_exams(
    student: SimulatedStudent,
    course: Course,
    *,
    name: str,
    store=None,
) -> list[ExamResult]:
    """``student.sessions`` practice sessions, each one practice exam on the course's next
    practice case (in the course's order, round again if there are fewer), then a test exam on
    each of its test cases at the last session's skill; every exam stored where ``store`` is
    given. A student's noise shrinks from session to session as its Weber fraction does."""
    results = []
    for k in range(student.sessions):
        student.session_index = k
        if course.practice:
            case = course.practice[k % len(course.practice)]
            results.append(exam_once(student, case, name=name, kind="practice", store=store))
    student.session_index = student.sessions - 1
    for case in course.tests:
        results.append(exam_once(student, case, name=name, kind="test", store=store))
    return results


def exam_once(
    student: SimulatedStudent, case: Case, *, name: str, kind: ExamKind = "practice", store=None
) -> ExamResult:
    """``student`` sits one exam on ``case`` (its time: the student's clock over it, s)."""
    exam = ExamSession(case.scene(), case, student=name, kind=kind, store=store)
    start = student.clock_s
    marks = student.examine(exam)
    return exam.submit(marks, student.clock_s - start)


WOBBLE_HZ = 0.35
"""A simulated follower's hand sways about its aim this often, Hz."""


@dataclass(frozen=True)
class SimulatedFollower:
    """A simulated student following an expert's ghost (the follow mode; a model, stated here
    so that its figures can be read for what they are).

    The student's hand aims at its own idea of the expert's path: the path ``lag_s`` late and
    off by ``error_m`` (a fixed offset in a direction of its own, and a slow wobble of half
    that). After a session it learns: its error and lag shrink by ``visual`` (what seeing the
    ghost teaches) plus ``haptic`` times the share of its error the guidance took away in
    that session (what being led teaches: none without guidance). Force-skill studies find
    visual and haptic guidance together better than either alone; this model has that built
    in, and the session figures measure what it does through the pipeline.

    Args:
        error_m: how far off the path the hand aims, m. lag_s: how late, s.
        visual, haptic: the shares it learns per session (0..1).
        seed: the direction of its offset and its wobble's phases.
    """

    error_m: float = 0.006
    lag_s: float = 0.25
    visual: float = 0.05
    haptic: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("error_m", "lag_s", "visual", "haptic"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ParameterError(f"follower {name} must be >= 0, got {value}")
        if self.visual + self.haptic > 1:
            raise ParameterError("follower visual + haptic must be at most 1")

    def intent(self, t_s: np.ndarray, points: np.ndarray) -> Callable[[float], Vec3]:
        """Where the hand aims at t (s from the start), m, along the path ``points`` (K, 3) m
        at ``t_s`` (K,) s."""
        rng = np.random.default_rng(self.seed)
        offset = rng.normal(size=3)
        offset *= self.error_m / np.linalg.norm(offset)
        sway = rng.normal(size=3)
        sway *= 0.5 * self.error_m / np.linalg.norm(sway)
        phase = float(rng.uniform(0, 2 * math.pi))
        t0, path = float(t_s[0]), np.asarray(points, float)

        def aim(t: float) -> Vec3:
            s = t0 + max(0.0, t - self.lag_s)
            w = math.sin(2 * math.pi * WOBBLE_HZ * t + phase)
            return (
                float(np.interp(s, t_s, path[:, 0])) + offset[0] + w * sway[0],
                float(np.interp(s, t_s, path[:, 1])) + offset[1] + w * sway[1],
                float(np.interp(s, t_s, path[:, 2])) + offset[2] + w * sway[2],
            )

        return aim

    def learnt(self, corrected_share: float) -> SimulatedFollower:
        """The student after a session in which the guidance took away ``corrected_share``
        (0..1) of its error."""
        keep = max(0.0, 1.0 - self.visual - self.haptic * min(max(corrected_share, 0.0), 1.0))
        return replace(self, error_m=self.error_m * keep, lag_s=self.lag_s * keep)
