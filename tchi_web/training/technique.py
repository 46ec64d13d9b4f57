"""A student's palpation technique, measured, and compared with an expert's recorded reference.

`Trace` is one finger's stretch of a recording (or of a simulated exam): time (s), fingertip and
proxy in the world (m), the rendered force's magnitude in contact (N, 0 off the skin) and the
penetration (m). From traces:

- `technique`: the press force's 10th, 50th and 90th percentiles and peak over the time in
  contact (N), the pressing speed (the mean speed the finger pressed in: the depth gained over
  the time the penetration grew, from the second sample in contact on, m/s), the dwell time
  within ``radius_m`` of each site (s), the share of the time in contact spent near a site, the
  sites in the order first pressed (with at least ``press_n``), and the left-right force
  difference at each level (the mean force near its left site minus near its right, by
  whichever finger, N; with two thumbs, how unevenly they press). `Technique.from_totals` gives
  the same figures from what the servo loop accumulated tick by tick (`ContactMetrics`), which
  is how every training trial and exam gets them;
- `compare` a student's trace with a reference's: **coverage**, the share of the expert's
  pressed points (where each of its presses peaked) that the student pressed within
  `COVER_RADIUS_M`; the force profiles aligned by dynamic time warping (`dtaidistance`'s C
  implementation, on both profiles resampled to `DTW_HZ`), and the **force error** after
  alignment (RMS over the warping path, N, and relative to the expert's peak); the **peak force
  ratio** (student / expert); each site's dwell, both; and the **order agreement**, Kendall's tau
  of the first-press order of the sites both pressed (scipy's `kendalltau`; None under two).

Following an expert (the training page's follow mode, `tchi-web train --follow`): a
`FollowResult` is one follow session's figures, stored per student and case; `faded_gain` is the
haptic guidance's gain for a student's next session of a case, fading linearly from the
instructor's to none over ``fade_sessions`` sessions (guidance that is always there is leant on,
so it is withdrawn as the student learns).

Why dtaidistance: a maintained C core (KU Leuven's DTAI group) with Sakoe-Chiba windows and
the warping path, small (no tslearn and its dependencies), and fast enough for a few minutes of
palpation at 50 Hz; dtw-python (a port of R's dtw) gives the same path with more step patterns
that this comparison does not need.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from tchi_web.core import ParameterError
from tchi_web.haptics.scene import PRESSING_IN_M_S, ContactTotals, HapticStep

__all__ = [
    "COVER_RADIUS_M",
    "DTW_HZ",
    "FADE_SESSIONS",
    "PRESS_N",
    "SITE_RADIUS_M",
    "Comparison",
    "FollowResult",
    "Technique",
    "Trace",
    "compare",
    "compare_fingers",
    "comparison_text",
    "faded_gain",
    "technique",
    "technique_text",
]

Point = Sequence[float] | np.ndarray
"""A site's point, (3,) m."""
PRESS_N = 2.0
"""The force that counts as a press, N."""
SITE_RADIUS_M = 0.015
"""A site is touched while the proxy is this close to it, m."""
COVER_RADIUS_M = 0.010
"""An expert's pressed point is covered by a student's press this close to it, m."""
DTW_HZ = 50.0
"""Both force profiles are resampled to this rate before the warping, Hz."""
FADE_SESSIONS = 5
"""The guidance fades to none over this many sessions of a case (`faded_gain`)."""
DTW_CELLS = 25_000_000
"""Above this many cells (samples × samples) the warping keeps to a Sakoe-Chiba window."""


@dataclass(frozen=True)
class Trace:
    """One finger's palpation: ``t`` (N,) s, ``position`` and ``proxy`` (N, 3) m in the world,
    ``force_n`` (N,) the rendered force's magnitude in contact (0 off the skin), ``depth_m``
    (N,) the penetration, ``name`` the finger's."""

    t: np.ndarray
    position: np.ndarray
    proxy: np.ndarray
    force_n: np.ndarray
    depth_m: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        n = len(self.t)
        if n < 2:
            raise ParameterError(f"a trace needs at least 2 samples, got {n}")
        shapes = {
            "position": (n, 3),
            "proxy": (n, 3),
            "force_n": (n,),
            "depth_m": (n,),
        }
        for field_name, shape in shapes.items():
            if np.shape(getattr(self, field_name)) != shape:
                raise ParameterError(
                    f"trace {field_name} must have shape {shape}, got "
                    f"{np.shape(getattr(self, field_name))}"
                )

    @classmethod
    def from_rows(cls, rows: np.ndarray, name: str = "") -> Trace:
        """One finger's rows of a recording (``Recording.finger(name).data``: the servo loop
        records the fingertip and the proxy in the world, where it renders)."""
        position = np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(float)
        proxy = np.stack([rows["proxy_x"], rows["proxy_y"], rows["proxy_z"]], axis=1)
        force = np.linalg.norm(np.stack([rows["fr_x"], rows["fr_y"], rows["fr_z"]], axis=1), axis=1)
        contact = rows["in_contact"].astype(bool)
        return cls(
            t=np.asarray(rows["t"], float),
            position=position,
            proxy=proxy.astype(float),
            force_n=np.where(contact, force, 0.0),
            depth_m=np.where(contact, np.asarray(rows["depth"], float), 0.0),
            name=name,
        )

    @classmethod
    def from_steps(cls, steps: Sequence[HapticStep], name: str = "") -> Trace:
        """A trace of rendered ticks (`HapticStep`, in the world, as a pipeline gives them)."""
        contact = np.array([s.in_contact for s in steps], bool)
        force = np.linalg.norm(np.array([s.rendered for s in steps], float), axis=1)
        return cls(
            t=np.array([s.t for s in steps], float),
            position=np.array([s.position for s in steps], float),
            proxy=np.array([s.proxy for s in steps], float),
            force_n=np.where(contact, force, 0.0),
            depth_m=np.where(contact, np.array([s.depth for s in steps], float), 0.0),
            name=name,
        )

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def until(self, seconds_s: float) -> Trace:
        """The trace's first ``seconds_s`` s (from its first sample)."""
        keep = self.t - self.t[0] <= seconds_s
        return Trace(
            self.t[keep],
            self.position[keep],
            self.proxy[keep],
            self.force_n[keep],
            self.depth_m[keep],
            self.name,
        )

    def since_last(self) -> np.ndarray:
        """Each sample's time since the one before (N,) s (0 for the first)."""
        return np.diff(self.t, prepend=self.t[0])

    def presses(self, press_n: float = PRESS_N) -> list[tuple[int, int]]:
        """Each press (a stretch with the force at least ``press_n``): its (first, last) row."""
        on = self.force_n >= press_n
        edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(int), [0]])))
        return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]

    def pressed_points(self, press_n: float = PRESS_N) -> np.ndarray:
        """Where each press peaked: the proxy at its largest force, (K, 3) m."""
        rows = [a + int(np.argmax(self.force_n[a : b + 1])) for a, b in self.presses(press_n)]
        return self.proxy[rows].reshape(-1, 3)


@dataclass(frozen=True)
class Technique:
    """What `technique` measured (N, m/s, s, shares 0..1; None where there was nothing to
    measure)."""

    force_p10_n: float | None
    force_p50_n: float | None
    force_p90_n: float | None
    peak_force_n: float
    press_speed_m_s: float | None
    contact_s: float
    dwell_s: dict[str, float]
    near_sites_share: float | None
    order: list[str]
    left_right_difference_n: dict[str, float]

    @classmethod
    def from_totals(cls, totals: Sequence[ContactTotals]) -> Technique:
        """The same figures from the fingers' `ContactTotals` (what the servo loop accumulated
        tick by tick over `ContactMetrics` with the sites as its points): percentiles to the
        force histogram's bin, left-right from the impulse near each site."""
        did = ContactTotals.combined(list(totals))
        return cls(
            force_p10_n=did.force_percentile_n(10),
            force_p50_n=did.force_percentile_n(50),
            force_p90_n=did.force_percentile_n(90),
            peak_force_n=did.peak_n,
            press_speed_m_s=did.press_speed_m_s,
            contact_s=did.contact_s,
            dwell_s=dict(did.touched),
            near_sites_share=did.near_s / did.contact_s if did.contact_s > 0 else None,
            order=sorted(did.first, key=lambda n: (did.first[n], n)),
            left_right_difference_n=_left_right({n: did.mean_force_near_n(n) for n in did.touched}),
        )

    def figures(self) -> dict[str, Any]:
        """The figures as plain values (a store's JSON, ``tchi-web technique --json``)."""
        return {
            "force_p10_n": self.force_p10_n,
            "force_p50_n": self.force_p50_n,
            "force_p90_n": self.force_p90_n,
            "peak_force_n": self.peak_force_n,
            "press_speed_m_s": self.press_speed_m_s,
            "contact_s": self.contact_s,
            "dwell_s": dict(self.dwell_s),
            "near_sites_share": self.near_sites_share,
            "order": list(self.order),
            "left_right_difference_n": dict(self.left_right_difference_n),
        }


def _near(trace: Trace, point: np.ndarray, radius_m: float) -> np.ndarray:
    return (trace.force_n > 0) & (np.linalg.norm(trace.proxy - point, axis=1) < radius_m)


def technique(
    traces: Sequence[Trace],
    sites: Mapping[str, Point],
    *,
    press_n: float = PRESS_N,
    radius_m: float = SITE_RADIUS_M,
) -> Technique:
    """The technique of one or more fingers' ``traces`` over ``sites`` (name -> point, m; a
    level's sites are "T6 left" and "T6 right"), see the module docstring. Each sample counts
    for the time since the one before (as `ContactMetrics` counts a tick)."""
    forces, weights, gained, going_in = [], [], 0.0, 0.0
    dwell: dict[str, float] = {}
    impulse: dict[str, float] = {}
    first: dict[str, float] = {}
    near_any = 0.0
    for tr in traces:
        dt = tr.since_last()
        contact = tr.force_n > 0
        forces.append(tr.force_n[contact])
        weights.append(dt[contact])
        step = np.diff(tr.depth_m, prepend=0.0)
        was_in = np.concatenate([[False], contact[:-1]])  # the first tick in crossed unseen
        pressing = contact & was_in & (step > PRESSING_IN_M_S * dt) & (dt > 0)
        gained += float(step[pressing].sum())
        going_in += float(dt[pressing].sum())
        any_site = np.zeros(len(tr.t), bool)
        for name, point in sites.items():
            near = _near(tr, np.asarray(point, float), radius_m)
            any_site |= near
            if near.any():
                dwell[name] = dwell.get(name, 0.0) + float(dt[near].sum())
                impulse[name] = impulse.get(name, 0.0) + float((tr.force_n * dt)[near].sum())
            pressed = near & (tr.force_n >= press_n)
            if pressed.any():
                at = float(tr.t[np.argmax(pressed)] - tr.t[0])
                first[name] = min(first.get(name, math.inf), at)
        near_any += float(dt[any_site].sum())
    f, w = np.concatenate(forces), np.concatenate(weights)
    contact_s = float(w.sum())
    return Technique(
        force_p10_n=_percentile(f, w, 10),
        force_p50_n=_percentile(f, w, 50),
        force_p90_n=_percentile(f, w, 90),
        peak_force_n=float(f.max()) if len(f) else 0.0,
        press_speed_m_s=gained / going_in if going_in > 0 else None,
        contact_s=contact_s,
        dwell_s=dwell,
        near_sites_share=near_any / contact_s if contact_s > 0 else None,
        order=sorted(first, key=lambda n: (first[n], n)),
        left_right_difference_n=_left_right({n: impulse[n] / t for n, t in dwell.items() if t > 0}),
    )


def _percentile(values: np.ndarray, weights: np.ndarray, q: float) -> float | None:
    """The time-weighted ``q``th percentile (the value below which q% of the time was)."""
    if len(values) == 0 or weights.sum() <= 0:
        return None
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    k = int(np.searchsorted(cumulative, q / 100 * cumulative[-1]))
    return float(values[order][min(k, len(values) - 1)])


def _left_right(mean_near: Mapping[str, float | None]) -> dict[str, float]:
    """At each level with both sides touched: the mean force near its left site minus near its
    right (N; the sites are "T6 left" and "T6 right")."""
    out = {}
    for level in sorted({name.split(" ")[0] for name in mean_near}):
        left, right = mean_near.get(f"{level} left"), mean_near.get(f"{level} right")
        if left is not None and right is not None:
            out[level] = float(left - right)
    return out


@dataclass(frozen=True)
class Comparison:
    """A student's trace against a reference's (see the module docstring; N, shares 0..1).

    Attributes:
        coverage: the share of the expert's pressed points the student pressed near.
        covered, expert_points: how many of the expert's pressed points, of how many.
        force_error_rms_n, force_error_relative: after the warping (relative to the expert's
            peak).
        peak_ratio: the student's peak force / the expert's.
        order_tau: Kendall's tau of the first-press order of the sites both pressed (None under
            two in common).
        path: the warping path, (K, 2) indices into the two resampled profiles (expert,
            student). expert_profile, student_profile: those profiles, N, at `DTW_HZ`.
        student, reference: each one's `Technique`.
    """

    coverage: float | None
    covered: int
    expert_points: int
    force_error_rms_n: float
    force_error_relative: float | None
    peak_ratio: float | None
    order_tau: float | None
    path: np.ndarray
    expert_profile: np.ndarray
    student_profile: np.ndarray
    student: Technique
    reference: Technique

    def figures(self) -> dict[str, Any]:
        """The comparison's figures as plain values (a store's JSON, ``--json``)."""
        return {
            "coverage": self.coverage,
            "covered": self.covered,
            "expert_points": self.expert_points,
            "order_tau": self.order_tau,
            "force_error_rms_n": self.force_error_rms_n,
            "force_error_relative": self.force_error_relative,
            "peak_ratio": self.peak_ratio,
        }


def _profile(trace: Trace) -> np.ndarray:
    """The force profile resampled to `DTW_HZ` (the time-average over each sample's span)."""
    step = 1.0 / DTW_HZ
    edges = np.arange(trace.t[0], trace.t[-1] + step, step)
    cumulative = np.concatenate([[0.0], np.cumsum(trace.force_n[:-1] * np.diff(trace.t))])
    at = np.interp(edges, trace.t, cumulative)
    return np.diff(at) / step


def compare(
    student: Trace,
    reference: Trace,
    sites: Mapping[str, Point],
    *,
    press_n: float = PRESS_N,
) -> Comparison:
    """``student`` against the expert's ``reference`` (see the module docstring)."""
    from dtaidistance import dtw  # imported here: only a comparison needs it

    expert_points = reference.pressed_points(press_n)
    pressed = student.proxy[student.force_n >= press_n]
    covered = 0
    for point in expert_points:
        if len(pressed) and np.min(np.linalg.norm(pressed - point, axis=1)) < COVER_RADIUS_M:
            covered += 1
    e, s = _profile(reference), _profile(student)
    window = None
    if len(e) * len(s) > DTW_CELLS:
        window = max(abs(len(e) - len(s)) + 1, int(0.2 * max(len(e), len(s))))
    path = np.array(dtw.warping_path(e, s, window=window, use_c=True), dtype=int).reshape(-1, 2)
    error = e[path[:, 0]] - s[path[:, 1]]
    rms = float(np.sqrt(np.mean(error**2)))
    peak_e = float(reference.force_n.max())
    mine = technique([student], sites, press_n=press_n)
    theirs = technique([reference], sites, press_n=press_n)
    tau = _order_tau(theirs.order, mine.order)
    return Comparison(
        coverage=covered / len(expert_points) if len(expert_points) else None,
        covered=covered,
        expert_points=len(expert_points),
        force_error_rms_n=rms,
        force_error_relative=rms / peak_e if peak_e > 0 else None,
        peak_ratio=float(student.force_n.max()) / peak_e if peak_e > 0 else None,
        order_tau=tau,
        path=path,
        expert_profile=e,
        student_profile=s,
        student=mine,
        reference=theirs,
    )


def _order_tau(theirs: Sequence[str], mine: Sequence[str]) -> float | None:
    """Kendall's tau of the first-press order of the sites in both orders (scipy's
    `kendalltau`; None under two in common)."""
    from scipy.stats import kendalltau  # imported here: only a comparison needs it

    common = [n for n in theirs if n in mine]
    if len(common) < 2:
        return None
    result = kendalltau([theirs.index(n) for n in common], [mine.index(n) for n in common])
    return float(cast("float", result[0]))


def compare_fingers(
    students: Sequence[Trace], references: Sequence[Trace], sites: Mapping[str, Point]
) -> dict[str, Any]:
    """Each finger against the reference's finger of the same number (`compare`), pooled
    (`Comparison.figures`' keys): the points covered and the expert's added, the force error's
    RMS over every finger's warping path (relative to the expert's highest peak), the highest
    peaks' ratio, and the order agreement of the fingers' sites together (one finger: its
    `compare`'s figures), and ``per_finger`` (name -> that finger's figures).

    Raises:
        ParameterError: not as many student fingers as reference fingers.
    """
    if len(students) != len(references) or not students:
        raise ParameterError(
            f"the student has {len(students)} finger(s), the reference {len(references)}"
        )
    each = [compare(s, r, sites) for s, r in zip(students, references, strict=True)]
    covered = sum(c.covered for c in each)
    points = sum(c.expert_points for c in each)
    squares = np.concatenate(
        [(c.expert_profile[c.path[:, 0]] - c.student_profile[c.path[:, 1]]) ** 2 for c in each]
    )
    rms = float(np.sqrt(squares.mean()))
    peak_e = max(float(r.force_n.max()) for r in references)
    tau = _order_tau(technique(references, sites).order, technique(students, sites).order)
    return {
        "coverage": covered / points if points else None,
        "covered": covered,
        "expert_points": points,
        "order_tau": tau,
        "force_error_rms_n": rms,
        "force_error_relative": rms / peak_e if peak_e > 0 else None,
        "peak_ratio": max(float(s.force_n.max()) for s in students) / peak_e if peak_e else None,
        "per_finger": {s.name: c.figures() for s, c in zip(students, each, strict=True)},
    }


def faded_gain(start_n_per_m: float, done: int, fade_sessions: int = FADE_SESSIONS) -> float:
    """The guidance gain for a student's session after ``done`` sessions of the case, N/m:
    ``start_n_per_m`` for the first, falling linearly to 0 at session ``fade_sessions`` + 1 (0
    fade sessions: always the start gain)."""
    if not (math.isfinite(start_n_per_m) and start_n_per_m >= 0):
        raise ParameterError(f"guidance gain must be >= 0 N/m, got {start_n_per_m}")
    if done < 0 or fade_sessions < 0:
        raise ParameterError(f"sessions done and fade sessions must be >= 0, got {done}")
    if fade_sessions == 0:
        return float(start_n_per_m)
    return float(start_n_per_m) * max(0.0, 1.0 - done / fade_sessions)


@dataclass(frozen=True, kw_only=True)
class FollowResult:
    """One follow session: who followed which case's reference, when (s since the epoch), for
    how long (s), the guidance's gain (N/m) and pace, the share of the guidance's impulse the
    cables rendered (None without guidance), the student's technique (`Technique.figures`) and
    the comparison with the reference (`Comparison.figures`, empty when none could be made)."""

    student: str
    case_name: str
    started: float
    duration_s: float
    gain_n_per_m: float
    pace: str
    guidance_share: float | None
    technique: dict[str, Any]
    comparison: dict[str, Any]


def _value(v: float | None, fmt: str, scale: float = 1.0) -> str:
    return "-" if v is None else format(v * scale, fmt)


def technique_text(figures: Mapping[str, Any]) -> str:
    """One line for the student from `Technique.figures` (or a store's copy of them)."""
    if not figures or figures.get("force_p50_n") is None:
        return "Your technique: no contact with the back."
    text = (
        f"Your technique: median press {_value(figures['force_p50_n'], '.1f')} N (10th-90th "
        f"percentile {_value(figures['force_p10_n'], '.1f')}-"
        f"{_value(figures['force_p90_n'], '.1f')} N), pressing in at "
        f"{_value(figures['press_speed_m_s'], '.0f', 1000)} mm/s (mean), "
        f"{_value(figures['near_sites_share'], '.0%')} of the contact near a site"
    )
    uneven = figures.get("left_right_difference_n") or {}
    if uneven:
        level, worst = max(uneven.items(), key=lambda kv: abs(kv[1]))
        side = "left" if worst > 0 else "right"
        text += f"; the most uneven level {level}, {abs(worst):.1f} N harder on the {side}"
    return text + "."


def comparison_text(figures: Mapping[str, Any]) -> str:
    """One line for the student from `Comparison.figures` ("" for none)."""
    if not figures:
        return ""
    return (
        f"Against the expert: you pressed {figures['covered']} of the expert's "
        f"{figures['expert_points']} points (coverage {_value(figures['coverage'], '.0%')}), "
        f"force profile error {figures['force_error_rms_n']:.2f} N RMS after time warping "
        f"({_value(figures['force_error_relative'], '.0%')} of the expert's peak), peak ratio "
        f"{_value(figures['peak_ratio'], '.2f')}, order agreement (Kendall's tau) "
        f"{_value(figures['order_tau'], '.2f')}."
    )
