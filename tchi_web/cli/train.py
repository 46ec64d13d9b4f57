"""Serve the training page (the Virtual Haptic Back task with feedback, the diagnostic exam on
patient cases, following an expert's reference, scores stored in the results store, the
instructor dashboard with the course's pass standards), or run a simulated student against the
store with --simulate-student: its compliance course, one exam on a case (--case), a course of
exams (--exam), or sessions following the case's reference with fading guidance (--follow).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from tchi_web.cli.common import (
    UsageError,
    check_port,
    device_choice,
    recording_arguments,
    scene_argument,
    scene_path,
    server_arguments,
    stop_signal,
)
from tchi_web.cli.serve import serve_app

STUDENT_KEYS = ("weber", "final", "name", "seed", "noise", "coverage", "error", "lag")


def _student_options(text: str, *, follow: bool = False) -> dict[str, str]:
    options = {}
    for part in text.split(","):
        key, eq, value = part.partition("=")
        if not eq or key.strip() not in STUDENT_KEYS:
            raise UsageError(
                f"tchi-web train: --simulate-student: {part!r} is not one of "
                + ", ".join(f"{k}=" for k in STUDENT_KEYS)
            )
        options[key.strip()] = value.strip()
    if "weber" not in options and not follow:
        raise UsageError("tchi-web train: --simulate-student needs weber=W (a fraction)")
    return options


def add_arguments(p: argparse.ArgumentParser) -> None:
    scene_argument(p)
    p.add_argument(
        "--device",
        action="append",
        default=None,
        help="device URI (default: the simulated fingertip, sim); NAME=URI for one of the "
        "scene's devices (repeat it; a bare URI drives every device not named)",
    )
    p.add_argument(
        "--store",
        default=None,
        help="results store: an SQLAlchemy URL (default: SQLite in the user's data directory)",
    )
    server_arguments(p)
    recording_arguments(p)
    p.add_argument(
        "--method",
        choices=("staircase", "quest"),
        default="staircase",
        help="the practice's adaptive procedure (default staircase; quest needs the quest extra)",
    )
    p.add_argument(
        "--simulate-student",
        default=None,
        metavar="weber=W[,final=F][,name=N][,seed=S][,noise=X][,coverage=C]",
        help="run a simulated student's compliance course (pre-test, practice sessions, "
        "post-test) instead of serving; with --case one exam, with --exam a course of exams "
        "(noise: its exam noise, 1 = typical, 0 = perfect; coverage: the share of the back it "
        "probes); with --follow, error=M and lag=S: how far off (m) and how late (s) it "
        "follows at first",
    )
    _follow_arguments(p)
    p.add_argument(
        "--case",
        default=None,
        help="a patient case file (scenes/cases/): the exam the page starts on, or with "
        "--simulate-student the one exam it sits",
    )
    p.add_argument(
        "--course",
        default=None,
        help="a course file (default scenes/courses/palpation.toml): its cases and pass "
        "standards, on the dashboard and for --exam",
    )
    p.add_argument(
        "--exam",
        action="store_true",
        help="with --simulate-student: a practice exam per session on the course's cases, "
        "then its test exams, and the student's standing",
    )
    p.add_argument("--sessions", type=int, default=6, help="practice sessions (default 6)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")


def _follow_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--follow",
        action="store_true",
        help="with --simulate-student and --case: --sessions sessions following the case's "
        "reference (a zero-noise simulated expert's exam, recorded and marked, if it has none), "
        "the guidance fading from --gain over --fade sessions",
    )
    p.add_argument(
        "--gain", type=float, default=300.0, help="--follow: the first session's guidance, N/m"
    )
    p.add_argument(
        "--fade", type=int, default=5, help="--follow: sessions the guidance fades over (0: none)"
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="--follow: follow the reference's first SECONDS (default: all of it)",
    )


def run(args: argparse.Namespace) -> int:
    course = _course(args)
    case = None if args.case is None else _case(args.case)
    if args.simulate_student is None:
        return _serve(args, course, case)
    stop_signal().release()  # a course is not a server: ^C interrupts it as anywhere
    if args.exam and case is not None:
        raise UsageError("tchi-web train: --case and --exam: one exam or a course, not both")
    from tchi_web.training.store import open_store

    if args.follow:
        if case is None:
            raise UsageError("tchi-web train: --follow needs --case (whose reference to follow)")
        follower, name = _follower(args)  # every option checked before the store is made
        return _follow(args, case, follower, name, open_store(args.store))
    student, name, seed = _student(args)
    store = open_store(args.store)
    if case is not None:
        return _one_exam(args, student, case, name, store)
    out: dict = {"student": name, "store": store.url}
    if not args.exam or "weber" in course.criteria:
        from tchi_web.haptics.scene import load_scene
        from tchi_web.training.student import run_course

        scene = load_scene(scene_path(args.scene))
        results = run_course(scene, student, name=name, store=store, seed=seed, method=args.method)
        out["sessions"] = [_session_row(r) for r in results]
    if args.exam:
        from tchi_web.training.course import standing
        from tchi_web.training.student import run_exams

        exams = run_exams(student, course, name=name, store=store)
        out["course"] = course.title
        out["exams"] = [
            {"session": k + 1 if r.kind == "practice" else None, **_exam_row(r)}
            for k, r in enumerate(exams)
        ]
        out["standing"] = _standing_row(standing(store, course, name))
    if args.json:
        print(json.dumps(out))
    else:
        _print(out, course, store, name)
    return 0


def _serve(args: argparse.Namespace, course, case) -> int:
    from tchi_web.app.training import TRAINING_PANELS
    from tchi_web.training.store import open_store

    if args.exam:
        raise UsageError("tchi-web train: --exam needs --simulate-student")
    check_port("train", args)  # every argument checked before the store is created
    device = device_choice("train", args, "sim")  # and the scene loaded
    stop_signal().take()  # it creates the store now: from here a signal stops it cleanly
    store = open_store(args.store)
    return serve_app(
        args,
        "train",
        device=device,
        store=store,
        panels=TRAINING_PANELS,
        method=args.method,
        course=course,
        case=case,
    )


def _student(args: argparse.Namespace):
    """The simulated student ``--simulate-student`` describes, its name and its seed."""
    from tchi_web.core import ParameterError
    from tchi_web.training.student import SimulatedStudent

    options = _student_options(args.simulate_student)
    if not 1 <= args.sessions <= 100:
        raise UsageError(f"tchi-web train: --sessions must be 1-100, got {args.sessions}")

    def number(key: str, kind: type = float, default: Any = None) -> Any:
        if key not in options:
            return default
        try:
            return kind(options[key])
        except ValueError:
            raise UsageError(
                f"tchi-web train: --simulate-student: {key}={options[key]} is not a "
                f"{'whole number' if kind is int else 'number'}"
            ) from None

    weber = number("weber")
    seed = number("seed", int, 0)
    try:
        student = SimulatedStudent(
            weber,
            number("final"),
            sessions=args.sessions,
            seed=seed,
            exam_noise=number("noise", float, 1.0),
            coverage=number("coverage", float, 1.0),
        )
    except ParameterError as exc:
        raise UsageError(f"tchi-web train: --simulate-student: {exc}") from None
    return student, options.get("name", f"simulated weber={weber:g}"), seed


def _follower(args: argparse.Namespace):
    """The simulated follower ``--simulate-student`` describes, and its name (the follow
    options checked first)."""
    from tchi_web.core import ParameterError
    from tchi_web.training.student import SimulatedFollower

    if not 1 <= args.sessions <= 100:
        raise UsageError(f"tchi-web train: --sessions must be 1-100, got {args.sessions}")
    if not (0 <= args.gain <= 300):
        raise UsageError(f"tchi-web train: --gain must be 0-300 N/m, got {args.gain:g}")
    if not 0 <= args.fade <= 20:
        raise UsageError(f"tchi-web train: --fade must be 0-20 sessions, got {args.fade}")
    if args.seconds is not None and not args.seconds > 0.5:
        raise UsageError(f"tchi-web train: --seconds must be over 0.5 s, got {args.seconds:g}")
    options = _student_options(args.simulate_student, follow=True)
    unused = sorted(set(options) - {"error", "lag", "seed", "name"})
    if unused:
        raise UsageError(
            f"tchi-web train: --follow takes error=, lag=, seed=, name=, not {unused[0]}="
        )
    values: dict[str, Any] = {}
    for key, field_name, kind in (
        ("error", "error_m", float),
        ("lag", "lag_s", float),
        ("seed", "seed", int),
    ):
        if key in options:
            try:
                values[field_name] = kind(options[key])
            except ValueError:
                raise UsageError(
                    f"tchi-web train: --simulate-student: {key}={options[key]} is not a number"
                ) from None
    try:
        follower = SimulatedFollower(**values)
    except ParameterError as exc:
        raise UsageError(f"tchi-web train: --simulate-student: {exc}") from None
    return follower, options.get("name", f"simulated follower error={follower.error_m:g} m")


def _reference(args: argparse.Namespace, case, store) -> tuple[str, list]:
    """The case's reference (its recording, and each finger's `Trace`): the store's, or a
    zero-noise simulated expert's exam of the whole back, recorded and marked as it."""
    from pathlib import Path

    from tchi_web.devices.recording import read_recording, recordings_dir, write_steps
    from tchi_web.training.exam import ExamSession
    from tchi_web.training.student import SimulatedStudent
    from tchi_web.training.technique import Trace

    assert case.path is not None
    name = Path(case.path).name
    row = store.reference_of(name)
    if row is None:
        exam = ExamSession(case.scene(), case, student="simulated expert", keep_steps=True)
        SimulatedStudent(weber=0.2, exam_noise=0.0, coverage=1.0).examine(exam)
        assert exam.steps is not None
        folder = Path(args.recordings) if args.recordings else recordings_dir()
        folder.mkdir(parents=True, exist_ok=True)
        path = write_steps(folder / f"expert-{Path(name).stem}.tchi", exam.scene, *exam.steps)
        recording = read_recording(path)
        store.set_reference(
            name,
            str(path.resolve()),
            fingers=tuple(d["name"] for d in recording.devices),
            duration_s=recording.duration_s,
            marked_by="simulated expert",
        )
        row = store.reference_of(name)
        assert row is not None
    recording = read_recording(row.recording)
    traces = [Trace.from_rows(recording.finger(k).data) for k in range(len(recording.devices))]
    return row.recording, traces


def _follow_once(scene, follower, references, sites, gain, store, name, case_name):
    """One simulated follow session at ``gain`` (N/m), stored: its figures, and the share of
    the follower's error the guidance took away (what it learns from)."""
    import time

    import numpy as np

    from tchi_web.devices.guidance import Guide
    from tchi_web.devices.simulated import simulate_following
    from tchi_web.training.technique import FollowResult, Trace, compare_fingers, technique

    runs, traces = [], []
    for view, tr in zip(scene.views(), references, strict=True):
        t = tr.t - tr.t[0]
        guide = Guide(t, tr.position, gain_n_per_m=gain, damping_ns_per_m=2.0 if gain else 0)
        runs.append(simulate_following(view, guide, follower.intent(t, tr.position)))
        traces.append(Trace.from_steps(runs[-1].steps, view.device_names[0]))
    asked = sum(r.guide.asked_ns for r in runs)
    share = sum(r.guide.rendered_ns for r in runs) / asked if asked > 0 else None
    comparison = compare_fingers(traces, references, sites)
    store.add_follow(
        FollowResult(
            student=name,
            case_name=case_name,
            started=time.time(),
            duration_s=max(tr.duration_s for tr in traces),
            gain_n_per_m=gain,
            pace="expert",
            guidance_share=share,
            technique=technique(traces, sites).figures(),
            comparison=comparison,
        )
    )
    row = {
        "gain_n_per_m": gain,
        "guidance_share": share,
        "ghost_distance_m": float(np.mean([r.distance_m() for r in runs])),
        "error_m": follower.error_m,
        "lag_s": follower.lag_s,
        **{key: comparison[key] for key in ("coverage", "force_error_rms_n",
           "force_error_relative", "peak_ratio", "order_tau")},
    }  # fmt: skip
    return row, float(np.mean([r.corrected_share() for r in runs]))


def _follow(args: argparse.Namespace, case, follower, name: str, store) -> int:
    """``--sessions`` simulated follow sessions of ``case``'s reference, stored."""
    from pathlib import Path

    from tchi_web.training.exam import UNITS, unit_name
    from tchi_web.training.technique import faded_gain

    where, references = _reference(args, case, store)
    case_name = Path(case.path).name
    scene = case.scene()
    anatomy = scene.anatomy
    assert anatomy is not None
    sites = {unit_name(u): anatomy.segment_point(*u)[0] for u in UNITS}
    cut = [tr.until(args.seconds) if args.seconds is not None else tr for tr in references]
    done = len(store.follows_of(name, case_name))
    rows = []
    for k in range(args.sessions):
        gain = faded_gain(args.gain, done + k, args.fade)
        row, corrected = _follow_once(scene, follower, cut, sites, gain, store, name, case_name)
        rows.append({"session": done + k + 1, **row})
        follower = follower.learnt(corrected)
    out = {"student": name, "case": case_name, "reference": where, "store": store.url,
           "sessions": rows}  # fmt: skip
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{name} follows {case_name} ({where}):")
    for r in rows:
        share = "-" if r["guidance_share"] is None else f"{r['guidance_share']:.0%}"
        print(
            f"session {r['session']:2d}  guidance {r['gain_n_per_m']:5.0f} N/m ({share} rendered)"
            f"  mean distance to the ghost {1000 * r['ghost_distance_m']:5.1f} mm  coverage "
            f"{_pct(r['coverage'])}  force error {_pct(r['force_error_relative'])} of the "
            f"expert's peak (RMS after warping)"
        )
    print(f"stored in {store.url} as {name!r}")
    return 0


def _print(out: dict, course, store, name: str) -> None:
    for r in out.get("sessions", []):
        w = "-" if r["weber_fraction"] is None else f"{r['weber_fraction']:.1%}"
        print(f"{r['kind']:9s} Weber {w:>6s}  accuracy {r['accuracy']:.0%}  {r['trials']} trials")
    for r in out.get("exams", []):
        where = f"session {r['session']}" if r["session"] else "test"
        print(
            f"exam {where:10s} sensitivity {_pct(r['sensitivity'])}  specificity "
            f"{_pct(r['specificity'])}  coverage {_pct(r['coverage'])}  {r['case']}"
        )
    if "standing" in out:
        print(f"standing in {course.title!r}: {out['standing']['summary']}")
    print(f"stored in {store.url} as {name!r}")


def _course(args: argparse.Namespace):
    from tchi_web.haptics.objects import SceneError
    from tchi_web.training.course import COURSE, load_course

    try:
        return load_course(args.course or COURSE)
    except SceneError as exc:
        raise UsageError(f"tchi-web train: --course: {exc}") from None


def _case(path: str):
    from tchi_web.haptics.objects import SceneError
    from tchi_web.training.cases import load_case

    try:
        return load_case(path)
    except SceneError as exc:
        raise UsageError(f"tchi-web train: --case: {exc}") from None


def _one_exam(args: argparse.Namespace, student, case, name: str, store) -> int:
    from tchi_web.training.student import exam_once

    result = exam_once(student, case, name=name, kind="practice", store=store)
    row = {"student": name, "store": store.url, **_exam_row(result)}
    if args.json:
        print(json.dumps(row))
    else:
        print(result.feedback.replace("  \n", "\n"))
        print(f"stored in {store.url} as {name!r} (exam {result.exam_id})")
    return 0


def _pct(v) -> str:
    return "-" if v is None else f"{v:.0%}"


def _session_row(r) -> dict:
    return {
        "session_id": r.session_id,
        "kind": r.kind,
        "method": r.method,
        "weber_fraction": r.weber_fraction,
        "weber_ci": list(r.weber_ci) if r.weber_ci else None,
        "accuracy": r.accuracy,
        "mean_time_s": r.mean_time_s,
        "trials": len(r.trials),
    }


def _exam_row(r) -> dict:
    s = r.score
    return {
        "exam_id": r.exam_id,
        "kind": r.kind,
        "case": r.case,
        "case_path": r.case_path,
        "sensitivity": s.sensitivity,
        "specificity": s.specificity,
        "localisation_segments": s.localisation_segments,
        "coverage": s.coverage,
        "systematic": s.systematic,
        "peak_force_n": s.peak_force_n,
        "median_force_n": s.median_force_n,
        "force_p10_n": s.force_p10_n,
        "force_p90_n": s.force_p90_n,
        "overpressures": s.overpressures,
        "time_s": s.time_s,
        "findings": [f.describe() for f in r.findings],
        "found": [f.describe() for f in s.found],
        "missed": [f.describe() for f in s.missed],
        "false_marks": [f"{m.kind} at {m.segment} {m.side}" for m in s.false_marks],
        "confusion": s.confusion,
    }


def _standing_row(st) -> dict:
    return {
        "passed": st.passed,
        "summary": st.summary(),
        "criteria": {
            c.name: {
                "value": c.value,
                "threshold": c.threshold,
                "direction": c.direction,
                "met": c.met,
            }
            for c in st.criteria
        },
        "tests_sat": st.tests_sat,
        "tests": st.tests,
        "misses_most": {
            "kind": st.weakest_kind,
            "region": st.weakest_region,
            "times": st.missed_count,
        },
        "practise_on": list(st.train_on),
    }
