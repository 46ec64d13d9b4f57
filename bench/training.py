"""Palpation training: simulated-student speed, staircase vs QUEST+, dashboard queries.

    python bench/training.py [--runs 40] [--trials 100000]

1. Trials per minute of a simulated student palpating all 12 sites through the real pipeline
   (and, as the baseline in the same process, one that perceives the regions ideally).
2. Staircase vs QUEST+ on simulated observers with known Weber fractions (7%, 14%, 28%): bias
   (median estimate / truth - 1) and spread (SD of log estimate) after 20, 40 and 60 trials, and
   how many staircase trials give QUEST+'s spread at 40 trials.
3. Dashboard queries (class table, one student's sessions, one session's trials) on an SQLite
   store holding ``--trials`` trials (target: under 100 ms).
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
    args = parser.parse_args()
    scene = load_scene("back.toml")
    real = trials_per_minute(scene, "pipeline", 200)
    ideal = trials_per_minute(scene, "ideal", 2000)
    print(
        f"simulated student through the pipeline: {real:.0f} trials/min "
        f"(ideal perception, same process: {ideal:.0f} trials/min; ratio {ideal / real:.1f}x)"
    )
    dashboard(args.trials)
    compare(args.runs)


if __name__ == "__main__":
    main()
