"""Palpation training: simulated-student speed, staircase vs QUEST+, dashboard queries.

    python bench/training.py [--runs 40] [--trials 100000]

1. Trials per minute of a simulated student palpating all 12 sites through the real pipeline
   (and, as the baseline in the same process, one that perceives the regions ideally).
2. Staircase vs QUEST+ on simulated observers with known Weber fractions (7%, 14%, 28%): bias
   (median estimate / truth - 1) and spread (SD of log estimate) after 20, 40 and 60 trials, and
   how many staircase trials give QUEST+'s spread at 40 trials.
3. Dashboard queries (class table, one student's sessions, one session's trials) on an SQLite
   store holding ``--trials`` trials (target: under 100 ms).
4. One finger against two (the two-thumb scene): a cohort of simulated students practising
   with the staircase, the trials and the time (s) until its difference first reaches the
   student's Weber fraction, median over the cohort; with the same perception either way,
   and with one finger's successive comparison carrying memory noise (0.5 sigma on the first
   press). Two fingers also run through the pipeline (`--pipeline`), both sides pressed at once.

    python bench/training.py [--only fingers] [--students 40] [--pipeline]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import best_of

from tchi_web.haptics.scene import load_scene
from tchi_web.training import (
    QuestPlus,
    SimulatedStudent,
    Staircase,
    TrainingSession,
    localisation_probability,
    open_store,
)
from tchi_web.training.store import sessions, students, trials


def trials_per_minute(scene, perceive: str, n: int) -> float:
    student = SimulatedStudent(0.2, seed=1, perceive=perceive)
    session = TrainingSession(scene, student="bench", kind="demo", seed=1)
    rng = np.random.default_rng(1)
    names = list(session.sites)
    t0 = time.perf_counter()
    for _ in range(n):
        session.next_trial(site=str(rng.choice(names)), difference=0.2)
        session.answer(student.palpate_and_answer(session, 0.2), 1.0)
    return 60.0 * n / (time.perf_counter() - t0)


def observer_runs(make, threshold: float, n_trials: int, runs: int) -> np.ndarray:
    out = []
    for seed in range(runs):
        rng = np.random.default_rng(1000 + seed)
        procedure = make(n_trials)
        while not procedure.finished:
            d = procedure.next_difference
            procedure.update(d, bool(rng.random() < localisation_probability(d, threshold)))
        e = procedure.estimate()
        out.append(e.weber)
    return np.array(out)


def staircase(n):
    return Staircase(max_trials=n, max_reversals=10_000)


def quest(n):
    return QuestPlus(max_trials=n)


def compare(runs: int) -> None:
    print("staircase vs QUEST+ (bias = median/truth - 1; spread = SD of ln estimate)")
    spread: dict[tuple[str, int], list[float]] = {}
    for truth in (0.07, 0.14, 0.28):
        for n in (20, 40, 60):
            line = [f"  truth {truth:.0%} after {n:2d} trials:"]
            for name, make in (("staircase", staircase), ("QUEST+", quest)):
                est = observer_runs(make, truth, n, runs)
                bias = np.median(est) / truth - 1
                sd = float(np.std(np.log(est)))
                spread.setdefault((name, n), []).append(sd)
                line.append(f"{name} bias {bias:+.1%} spread {sd:.3f}")
            print("  ".join(line), flush=True)
    target = statistics.mean(spread[("QUEST+", 40)])
    sd_by_n = {n: statistics.mean(spread[("staircase", n)]) for n in (20, 40, 60)}
    print(
        "mean spread: "
        + ", ".join(
            f"{name} {n}: {statistics.mean(spread[(name, n)]):.3f}"
            for name in ("staircase", "QUEST+")
            for n in (20, 40, 60)
        )
    )
    # spread ~ 1/sqrt(n): the staircase trials for QUEST+'s spread at 40
    fit = np.polyfit(np.log([20, 40, 60]), np.log([sd_by_n[n] for n in (20, 40, 60)]), 1)
    needed = float(np.exp((np.log(target) - fit[1]) / fit[0]))
    print(
        f"staircase trials for QUEST+'s spread at 40 trials: {needed:.0f} (ratio {needed / 40:.2f})"
    )


REACH = 1.0
"""Section 4's threshold: the staircase's difference reaching this times the student's Weber
fraction (the staircase's target, its 70.7% point)."""


def to_threshold(scene, student: SimulatedStudent, weber: float, seed: int) -> tuple[int, float]:
    """Trials and time (s) until the staircase's difference first reaches `REACH` x ``weber``."""
    session = TrainingSession(scene, student="bench", kind="practice", seed=seed, max_trials=120)
    target, n, spent = REACH * weber, 0, 0.0
    while not session.finished and session.procedure.next_difference > target:  # type: ignore[union-attr]
        session.next_trial()
        answer = student.palpate_and_answer(session, weber)
        elapsed = student.trial_time_s(session, weber)
        session.answer(answer, elapsed)
        n, spent = n + 1, spent + elapsed
    return n, spent


def fingers(students: int, pipeline: bool) -> None:
    """One finger against two: trials and time to the same threshold (section 4)."""
    one, two = load_scene("back.toml"), load_scene("back_two_thumbs.toml")
    weber = 0.15
    rows = [
        ("one finger", one, 0.0, "ideal"),
        ("two fingers", two, 0.0, "ideal"),
        ("one finger, memory noise 0.5 sigma", one, 0.5, "ideal"),
        ("two fingers (memory noise cannot apply)", two, 0.5, "ideal"),
    ]
    if pipeline:
        rows += [
            ("one finger, through the pipeline", one, 0.0, "pipeline"),
            ("two fingers, through the pipeline", two, 0.0, "pipeline"),
        ]
    print(
        f"one finger against two: {students} simulated students (Weber {weber:.0%}), the "
        f"staircase until its difference reaches {REACH * weber:.1%}"
    )
    base = None
    for label, scene, memory, perceive in rows:
        results = []
        for k in range(students):
            student = SimulatedStudent(weber, seed=k, perceive=perceive, memory_noise=memory)
            results.append(to_threshold(scene, student, weber, seed=100 + k))
        n = statistics.median(r[0] for r in results)
        t = statistics.median(r[1] for r in results)
        if base is None:
            base = (n, t)
        print(
            f"  {label}: {n:.0f} trials, {t / 60:.1f} min (median); "
            f"{n / base[0]:.2f}x the trials, {t / base[1]:.2f}x the time of one finger",
            flush=True,
        )


def dashboard(n_trials: int) -> None:
    folder = tempfile.mkdtemp(prefix="tchi-bench-")
    store = open_store(f"sqlite:///{folder}/training.db")
    rng = np.random.default_rng(0)
    per_session = 40
    n_sessions = n_trials // per_session
    n_students = max(1, n_sessions // 8)
    with store.engine.begin() as conn:
        conn.execute(
            students.insert(), [{"name": f"s{k:04d}", "created": 0.0} for k in range(n_students)]
        )
        conn.execute(
            sessions.insert(),
            [
                {
                    "student_id": 1 + s % n_students,
                    "kind": "practice",
                    "method": "staircase",
                    "station": "bench",
                    "started": float(s),
                    "finished": float(s) + 1,
                    "weber": float(rng.uniform(0.05, 0.4)),
                    "weber_low": 0.04,
                    "weber_high": 0.5,
                    "accuracy": 0.7,
                    "mean_time_s": 12.0,
                }
                for s in range(n_sessions)
            ],
        )
        conn.execute(
            trials.insert(),
            [
                {
                    "session_id": 1 + t // per_session,
                    "number": 1 + t % per_session,
                    "site": "T6 left",
                    "difference": 0.2,
                    "answer": "T6 left",
                    "correct": bool(rng.random() < 0.7),
                    "time_s": 10.0,
                    "path_m": 0.3,
                    "peak_force_n": 2.0,
                    "mean_force_n": 1.0,
                    "touched": "{}",
                    "started": 0.0,
                }
                for t in range(n_sessions * per_session)
            ],
        )
    print(
        f"dashboard on SQLite with {n_sessions * per_session} trials, {n_sessions} sessions, "
        f"{n_students} students:"
    )
    for label, fn in (
        ("class table", store.class_table),
        ("one student's sessions", lambda: store.sessions_of("s0007")),
        ("one session's trials", lambda: store.trials_of(17)),
    ):
        print(f"  {label}: {best_of(10, fn) * 1e3:.1f} ms (best of 10)")
    store.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40, help="observer runs per cell")
    parser.add_argument("--trials", type=int, default=100_000, help="trials in the store")
    parser.add_argument("--students", type=int, default=40, help="cohort for one vs two fingers")
    parser.add_argument("--pipeline", action="store_true", help="fingers through the pipeline too")
    parser.add_argument("--only", choices=("fingers",), default=None)
    args = parser.parse_args()
    if args.only == "fingers":
        fingers(args.students, args.pipeline)
        return
    scene = load_scene("back.toml")
    real = trials_per_minute(scene, "pipeline", 200)
    ideal = trials_per_minute(scene, "ideal", 2000)
    print(
        f"simulated student through the pipeline: {real:.0f} trials/min "
        f"(ideal perception, same process: {ideal:.0f} trials/min; ratio {ideal / real:.1f}x)"
    )
    dashboard(args.trials)
    compare(args.runs)
    fingers(args.students, args.pipeline)


if __name__ == "__main__":
    main()
