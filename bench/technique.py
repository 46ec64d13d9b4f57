"""The cost of measuring a technique and comparing it with an expert's, and of following one.

    python bench/technique.py [--repeats 3] [--seconds 6]

1. The comparison of a student's exam with the zero-noise simulated expert's (`compare`: the
   coverage, the force profiles warped by dtaidistance's C code at 50 Hz, the order): s per
   comparison, best of ``--repeats``, against the same warping in dtaidistance's pure Python
   (the baseline, ``use_c=False``), and the ratio.
2. The technique of the expert's whole exam: `technique` over the trace, vectorised, against
   the servo loop's tick-by-tick `ContactMetrics` fed the same ticks (what every trial and exam
   stores): µs per tick and the ratio; the figures agree (tests/test_technique.py checks them).
3. A simulated follow session (`simulate_following`: the servo loop on the simulated device,
   the guidance through the feasibility filter) over the reference's first ``--seconds`` s:
   wall time against the session's own clock.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import best_of

from tchi_web.devices.guidance import Guide
from tchi_web.devices.simulated import simulate_following
from tchi_web.haptics.scene import ContactMetrics
from tchi_web.training.cases import load_case
from tchi_web.training.exam import UNITS, ExamSession, unit_name
from tchi_web.training.student import SimulatedFollower, SimulatedStudent
from tchi_web.training.technique import (
    DTW_HZ,
    PRESS_N,
    SITE_RADIUS_M,
    Technique,
    Trace,
    compare,
    technique,
)


def _exam(coverage: float, seed: int):
    case = load_case("06_healthy.toml")
    exam = ExamSession(case.scene(), case, student="s", keep_steps=True)
    SimulatedStudent(weber=0.2, exam_noise=0.0, coverage=coverage, seed=seed).examine(exam)
    assert exam.steps is not None
    return case, exam, Trace.from_steps(exam.steps[0])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seconds", type=float, default=6.0)
    args = p.parse_args()
    case, exam, expert = _exam(1.0, 0)
    _, _, student = _exam(0.5, 3)
    sites = {unit_name(u): q for u, q in zip(UNITS, exam.points, strict=True)}

    from dtaidistance import dtw

    with_c = best_of(args.repeats, lambda: compare(student, expert, sites))
    c = compare(student, expert, sites)
    e, s = c.expert_profile, c.student_profile
    pure = best_of(1, lambda: dtw.warping_path(e, s, use_c=False))
    warp_c = best_of(args.repeats, lambda: dtw.warping_path(e, s, use_c=True))
    print(
        f"compare: {with_c * 1e3:.1f} ms per comparison ({len(e)} x {len(s)} samples at "
        f"{DTW_HZ:g} Hz, {expert.duration_s:.1f} s and {student.duration_s:.1f} s of exam); "
        f"its warping in C {warp_c * 1e3:.2f} ms against pure Python {pure * 1e3:.0f} ms (the "
        f"baseline): {pure / warp_c:.0f}x faster"
    )

    ticks = len(exam.steps[0])
    vector = best_of(args.repeats, lambda: technique([expert], sites))

    def ticked() -> Technique:
        m = ContactMetrics(np.array(list(sites.values())), list(sites), SITE_RADIUS_M,
                           press_n=PRESS_N)  # fmt: skip
        for step in exam.steps[0]:
            m.observe(step.t, step)
        return Technique.from_totals([m.totals()])

    loop = best_of(args.repeats, ticked)
    print(
        f"technique: vectorised {vector / ticks * 1e6:.2f} µs per tick against the servo loop's "
        f"tick by tick {loop / ticks * 1e6:.2f} µs per tick (the baseline, {ticks} ticks): "
        f"{loop / vector:.1f}x"
    )

    scene = case.scene()
    reference = expert.until(args.seconds)
    t = reference.t - reference.t[0]
    follower = SimulatedFollower()
    start = time.perf_counter()
    run = simulate_following(
        scene,
        Guide(t, reference.position, gain_n_per_m=300.0),
        follower.intent(t, reference.position),
    )
    wall = time.perf_counter() - start
    print(
        f"following: {len(run.steps)} ticks ({reference.duration_s:.1f} s of the reference) in "
        f"{wall:.2f} s of wall time: {reference.duration_s / wall:.1f}x real time; "
        f"{wall / len(run.steps) * 1e6:.0f} µs per servo tick"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
