"""A palpation's technique and its comparison with an expert's reference: the expert is a
zero-noise simulated student examining the whole back through the pipeline; its own path
replayed 30% slower, a student skipping half the back, synthetic traces with known answers, and
``tchi-web technique`` on real recordings."""

import itertools

import numpy as np
import pytest

from tchi_web.devices.recording import read_recording, write_steps
from tchi_web.haptics.scene import FORCE_BIN_N, ContactMetrics, HapticPipeline
from tchi_web.training.cases import load_case
from tchi_web.training.exam import UNITS, ExamSession, unit_name
from tchi_web.training.student import PROBE_SPEED_M_S, SimulatedStudent
from tchi_web.training.technique import (
    PRESS_N,
    SITE_RADIUS_M,
    Technique,
    Trace,
    compare,
    faded_gain,
    technique,
)

TICK_S = 0.001


def _exam(coverage=1.0, seed=0):
    case = load_case("06_healthy.toml")
    exam = ExamSession(case.scene(), case, student="s", keep_steps=True)
    SimulatedStudent(weber=0.2, exam_noise=0.0, coverage=coverage, seed=seed).examine(exam)
    return exam


@pytest.fixture(scope="module")
def expert():
    exam = _exam()
    sites = {unit_name(u): p for u, p in zip(UNITS, exam.points, strict=True)}
    return exam, Trace.from_steps(exam.steps[0]), sites


def test_the_expert_s_path_replayed_30_percent_slower_aligns_within_5_percent(expert):
    exam, reference, sites = expert
    t = reference.t - reference.t[0]
    slow_t = np.arange(0.0, 1.3 * t[-1], TICK_S)
    path = np.stack([np.interp(slow_t / 1.3, t, reference.position[:, i]) for i in range(3)], 1)
    pipe = HapticPipeline(exam.views[0])
    pipe.reset(path[0])
    slow = Trace.from_steps([pipe.step(float(s), p) for s, p in zip(slow_t, path, strict=True)])
    assert slow.duration_s == pytest.approx(1.3 * reference.duration_s, rel=1e-3)
    c = compare(slow, reference, sites)
    assert c.force_error_relative < 0.05
    assert c.force_error_rms_n == pytest.approx(
        np.sqrt(np.mean((c.expert_profile[c.path[:, 0]] - c.student_profile[c.path[:, 1]]) ** 2))
    )
    unaligned = len(c.student_profile) - len(c.expert_profile)
    assert unaligned > 0.25 * len(c.expert_profile)  # it was slower, and the warping took it
    assert c.coverage == 1.0 and c.order_tau == pytest.approx(1.0)
    assert c.peak_ratio == pytest.approx(1.0, abs=0.05)


def test_a_student_who_skips_half_the_back_covers_half_the_expert_s_presses(expert):
    _, reference, sites = expert
    half = _exam(coverage=0.5, seed=3)
    c = compare(Trace.from_steps(half.steps[0]), reference, sites)
    assert c.coverage == pytest.approx(0.5, abs=0.1)
    assert c.expert_points == 54  # one press per segment-side
    probed = {n for n in sites if half.did().pressed.get(n, 0) > 0}
    assert c.covered == pytest.approx(len(probed), abs=3)  # neighbours' presses lie 25 mm apart


def test_the_technique_figures_against_direct_computations(expert):
    _, reference, sites = expert
    t = technique([reference], sites)
    assert t.press_speed_m_s == pytest.approx(PROBE_SPEED_M_S, rel=0.01)  # the probes' speed
    assert t.order == [unit_name(u) for u in UNITS]  # head to feet, left to right
    contact = reference.force_n > 0
    dt = reference.since_last()
    assert t.contact_s == pytest.approx(dt[contact].sum())
    forces = np.sort(reference.force_n[contact])  # the ticks are 1 ms: time-weighting is even
    for q, value in ((10, t.force_p10_n), (50, t.force_p50_n), (90, t.force_p90_n)):
        assert value == pytest.approx(np.percentile(forces, q), abs=0.05)
    assert t.peak_force_n == pytest.approx(forces[-1])
    assert sum(t.dwell_s.values()) >= t.contact_s * t.near_sites_share - 1e-9


def test_the_exam_s_force_percentiles_are_the_trace_s_to_their_bin(expert):
    exam, reference, _ = expert
    did = exam.did()  # the exam's own tracking, a histogram of 0.25 N bins
    forces = reference.force_n[reference.force_n > 0]
    for q in (10, 50, 90):
        assert did.force_percentile_n(q) == pytest.approx(np.percentile(forces, q), abs=0.13)
    score = exam.submit([], 1.0).score
    assert score.force_p10_n == did.force_percentile_n(10)
    assert score.force_p90_n == did.force_percentile_n(90)


def test_the_servo_loop_s_tick_by_tick_technique_agrees_with_the_trace_s(expert):
    """`Technique.from_totals` (what every trial and exam stores, accumulated tick by tick in
    the servo process) against `technique` over the same ticks, vectorised."""
    exam, reference, sites = expert
    metrics = ContactMetrics(
        np.array(list(sites.values())), list(sites), SITE_RADIUS_M, press_n=PRESS_N
    )
    for step in exam.steps[0]:
        metrics.observe(step.t, step)
    ticked = Technique.from_totals([metrics.totals()])
    direct = technique([reference], sites)
    assert ticked.contact_s == pytest.approx(direct.contact_s, rel=1e-9)
    assert ticked.peak_force_n == pytest.approx(direct.peak_force_n)
    assert ticked.press_speed_m_s == pytest.approx(direct.press_speed_m_s, rel=1e-6)
    assert ticked.near_sites_share == pytest.approx(direct.near_sites_share, rel=1e-6)
    assert ticked.order == direct.order
    assert ticked.dwell_s == pytest.approx(direct.dwell_s, abs=1e-4)
    for q in ("force_p10_n", "force_p50_n", "force_p90_n"):  # to the histogram's 0.25 N bin
        assert getattr(ticked, q) == pytest.approx(getattr(direct, q), abs=FORCE_BIN_N / 2)
    assert set(ticked.left_right_difference_n) == set(direct.left_right_difference_n)
    assert len(direct.left_right_difference_n) == 18  # C7 to L5, each with left and right
    for level, v in direct.left_right_difference_n.items():
        assert ticked.left_right_difference_n[level] == pytest.approx(v, abs=1e-3)


def _synthetic(points, forces, n=200):
    t = np.arange(n) * TICK_S
    position = np.repeat(np.asarray(points, float)[None, :], n, 0)
    f = np.full(n, float(forces))
    return Trace(t, position, position.copy(), f, np.full(n, 0.005))


def test_two_fingers_left_right_force_difference_per_level():
    sites = {"T6 left": (0.0, 0.0, 0.0), "T6 right": (0.05, 0.0, 0.0), "T8 left": (0.0, -0.05, 0)}
    left = _synthetic(sites["T6 left"], 3.0)
    right = _synthetic(sites["T6 right"], 2.25)
    t = technique([left, right], sites)
    assert t.left_right_difference_n == {"T6": pytest.approx(0.75)}
    assert t.dwell_s["T6 left"] == pytest.approx(left.duration_s)  # from the first sample on
    assert "T8 left" not in t.dwell_s
    assert technique([left], sites).left_right_difference_n == {}  # one side only
    assert technique([right, left], sites).left_right_difference_n == {"T6": pytest.approx(0.75)}


def test_a_bad_trace_is_named():
    with pytest.raises(ValueError, match="trace force_n must have shape"):
        Trace(np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(2), np.zeros(3))


def test_tchi_web_technique_compares_two_recordings(cli, cli_here, expert, tmp_path):
    exam, reference, sites = expert
    expert_file = write_steps(tmp_path / "expert.tchi", exam.views[0], exam.steps[0])
    back = Trace.from_rows(read_recording(expert_file).finger(0).data)
    assert np.allclose(back.force_n, reference.force_n) and np.allclose(back.proxy, reference.proxy)
    half = _exam(coverage=0.5, seed=3)
    student_file = write_steps(tmp_path / "student.tchi", half.views[0], half.steps[0])
    run = cli("technique", str(student_file), "--reference", str(expert_file), "--json")
    assert run.rc == 0, run.err
    out = run.json()
    c = compare(Trace.from_steps(half.steps[0]), reference, sites)
    assert out["coverage"] == pytest.approx(c.coverage)
    assert out["force_error_rms_n"] == pytest.approx(c.force_error_rms_n)
    assert out["force_error_relative"] == pytest.approx(c.force_error_relative)
    assert out["order_tau"] == pytest.approx(c.order_tau)
    assert out["force_median_n"] == pytest.approx(c.student.force_p50_n)
    text = cli_here("technique", str(student_file), "--reference", str(expert_file))
    assert "coverage" in text.out and "Kendall's tau" in text.out
    bad = cli_here("technique", str(tmp_path / "none.tchi"))
    assert bad.rc == 2 and len(bad.err.strip().splitlines()) == 1


def test_a_case_s_reference_is_stored_replaced_and_marked_by_the_command(
    cli_here, expert, tmp_path
):
    from tchi_web.training import open_store

    exam, _, _ = expert
    first = write_steps(tmp_path / "first.tchi", exam.views[0], exam.steps[0][:5000])
    second = write_steps(tmp_path / "second.tchi", exam.views[0], exam.steps[0])
    url = f"sqlite:///{tmp_path / 'refs.db'}"
    store = open_store(url)
    store.set_reference("06_healthy.toml", str(first), fingers=("tchi",), duration_s=5.0)
    assert store.reference_of("06_healthy.toml").recording == str(first)
    run = cli_here("reference", str(second), "--case", "06_healthy.toml", "--store", url, "--json")
    assert run.rc == 0, run.err
    (row,) = store.references()  # replaced, not added
    assert row.recording == str(second.resolve()) and row.fingers == ("tchi",)
    assert row.duration_s == pytest.approx(read_recording(second).duration_s)
    assert store.reference_of("01_t6_texture.toml") is None
    bad = cli_here("reference", str(second), "--case", "no_such_case.toml", "--store", url)
    assert bad.rc == 2 and "--case" in bad.err and len(bad.err.strip().splitlines()) == 1


def test_the_viewer_compares_a_recording_with_the_expert_s(browser, expert, tmp_path):
    from webpage import SHOTS, TOKEN, free_port, input_for, open_page, wait_for

    from tchi_web.app.viewer import RecordingViewer
    from tchi_web.core import TchiError

    exam, reference, sites = expert
    expert_file = write_steps(tmp_path / "expert.tchi", exam.views[0], exam.steps[0])
    half = _exam(coverage=0.5, seed=3)
    student_file = write_steps(tmp_path / "student.tchi", half.views[0], half.steps[0])
    url = f"sqlite:///{tmp_path / 'refs.db'}"
    viewer = RecordingViewer(
        [student_file, expert_file],
        recordings=tmp_path,
        port=free_port(),
        instructor_token=TOKEN,
        lighting="plain",
        store=url,
    )
    try:
        page = open_page(browser, viewer.url)
        wait_for(lambda: viewer.players, what="the browser's player")
        player = next(iter(viewer.players.values()))
        c = compare(Trace.from_steps(half.steps[0]), reference, sites)
        wait_for(lambda: "as the reference" in player.technique_text.content, what="the figures")
        text = player.technique_text.content
        assert f"coverage {c.coverage:.0%} ({c.covered} of 54" in text
        assert f"{c.force_error_rms_n:.2f} N RMS" in text
        assert player.aligned is not None
        page.get_by_text("as the reference", exact=False).first.wait_for(timeout=60000)
        SHOTS.mkdir(parents=True, exist_ok=True)
        wait_for(
            lambda: page.evaluate(
                "() => { const t = [...document.querySelectorAll('.u-title')].find("
                "e => e.textContent.includes('Force profiles aligned'));"
                " if (t) t.scrollIntoView({block: 'center'}); return !!t; }"
            ),
            timeout=60,
            what="the aligned profiles drawn",
        )
        page.screenshot(path=str(SHOTS / "viewer_technique.png"), timeout=90000)
        # an instructor marks the shown recording as a case's reference, in the store
        marker = page.get_by_role("button", name="Mark as the case's reference")
        marker.click(timeout=60000)
        page.get_by_text("Marking a reference needs the instructor token").wait_for(timeout=60000)
        input_for(page, "Instructor token").fill(TOKEN, timeout=60000)
        page.get_by_role("button", name="Unlock instructor actions").click(timeout=60000)
        wait_for(lambda: player.instructor, what="the instructor role")
        input_for(page, "Marked by").fill("Dr Expert", timeout=60000)
        marker.click(timeout=60000)
        page.get_by_text("is the reference of 01_t6_texture.toml now").wait_for(timeout=60000)
        from tchi_web.training import open_store

        row = open_store(url).reference_of("01_t6_texture.toml")  # the first case listed
        assert row.recording == str(student_file.resolve()) and row.marked_by == "Dr Expert"
        assert row.duration_s == pytest.approx(read_recording(student_file).duration_s)
        with pytest.raises(TchiError, match="finger"):  # a two-thumb case wants two fingers
            viewer.mark_reference(player.review, "12_two_thumbs.toml")
    finally:
        viewer.stop()


def test_guidance_fades_linearly_over_the_sessions():
    gains = [faded_gain(300.0, k, 5) for k in range(7)]
    assert gains == pytest.approx([300, 240, 180, 120, 60, 0, 0])
    assert faded_gain(120.0, 9, 0) == 120.0  # no fading
    with pytest.raises(ValueError, match="guidance gain"):
        faded_gain(-1.0, 0)


def test_every_trial_keeps_its_technique_in_the_store(tmp_path):
    from tchi_web.haptics.scene import load_scene
    from tchi_web.training import TrainingSession, open_store

    store = open_store(f"sqlite:///{tmp_path / 't.db'}")
    session = TrainingSession(load_scene("back.toml"), student="cleo", store=store, seed=1)
    student = SimulatedStudent(weber=0.2, seed=1)
    for _ in range(2):
        session.next_trial()
        session.answer(student.palpate_and_answer(session, 0.2), 5.0)
    stored = store.trials_of(session.session_id)
    assert [t.technique for t in stored] == [r.technique for r in session.results]
    for trial in stored:
        tech = trial.technique
        assert tech["dwell_s"] == pytest.approx(trial.touched, abs=1e-4)  # the same ticks
        assert tech["peak_force_n"] == pytest.approx(trial.peak_force_n)
        assert 0 < tech["force_p10_n"] <= tech["force_p50_n"] <= tech["force_p90_n"]
        assert tech["force_p90_n"] <= trial.peak_force_n + FORCE_BIN_N / 2
        assert 0 < tech["near_sites_share"] <= 1 and tech["press_speed_m_s"] > 0
        # both sides of a level were pressed (the student compares left and right)
        levels = {n.split()[0] for n in trial.touched}
        assert set(tech["left_right_difference_n"]) <= levels
    rows = store.technique_over_time("cleo")
    (row,) = rows
    medians = [np.median([t.technique[k] for t in stored]) for k in ("force_p50_n",)]
    assert row.what == "practice" and row.force_p50_n == pytest.approx(medians[0])


@pytest.mark.slow
def test_a_simulated_student_with_guidance_follows_closer_over_the_sessions(cli_here, tmp_path):
    """The zero-noise simulated expert's exam becomes the reference; a simulated student follows
    its first 3 s over 3 sessions with guidance fading from 300 N/m, another without."""
    url = f"sqlite:///{tmp_path / 'f.db'}"
    common = ("--case", "06_healthy.toml", "--sessions", "3", "--seconds", "3", "--store", url,
              "--recordings", str(tmp_path), "--json")  # fmt: skip
    runs = {}
    for name, gain in (("guided", "300"), ("unguided", "0")):
        run = cli_here("train", "--follow", "--simulate-student",
                       f"error=0.006,lag=0.1,name={name}", "--gain", gain, *common)  # fmt: skip
        assert run.rc == 0, run.err
        runs[name] = run.json()["sessions"]
    guided, unguided = runs["guided"], runs["unguided"]
    assert [r["gain_n_per_m"] for r in guided] == pytest.approx([300, 240, 180])
    distance = [r["ghost_distance_m"] for r in guided]
    assert all(b < a for a, b in itertools.pairwise(distance))  # closer every session
    assert guided[-1]["ghost_distance_m"] < unguided[-1]["ghost_distance_m"]
    assert guided[-1]["coverage"] >= unguided[-1]["coverage"]
    assert guided[0]["force_error_relative"] < unguided[0]["force_error_relative"]
    assert all(0 < r["guidance_share"] <= 1 for r in guided)
    assert all(r["guidance_share"] is None for r in unguided)
    from tchi_web.training import open_store

    store = open_store(url)
    reference = store.reference_of("06_healthy.toml")
    assert reference.marked_by == "simulated expert"
    follows = store.follows_of("guided", "06_healthy.toml")
    assert [f.gain_n_per_m for f in follows] == [r["gain_n_per_m"] for r in guided]
    assert [f.comparison["coverage"] for f in follows] == [r["coverage"] for r in guided]
    ref = Trace.from_rows(read_recording(reference.recording).finger(0).data).until(3.0)
    expert_points = len(ref.pressed_points())
    assert all(f.comparison["expert_points"] == expert_points for f in follows)
    bad = cli_here("train", "--follow", "--simulate-student", "error=x", *common)
    assert bad.rc == 2 and "error=x" in bad.err and len(bad.err.strip().splitlines()) == 1
    bad = cli_here("train", "--follow", "--simulate-student", "weber=0.2", *common)
    assert bad.rc == 2 and "weber=" in bad.err
