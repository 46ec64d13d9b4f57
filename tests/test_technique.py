"""A palpation's technique and its comparison with an expert's reference: the expert is a
zero-noise simulated student examining the whole back through the pipeline; its own path
replayed 30% slower, a student skipping half the back, synthetic traces with known answers, and
``tchi-web technique`` on real recordings."""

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
    from webpage import SHOTS, TOKEN, free_port, open_page, wait_for

    from tchi_web.app.viewer import RecordingViewer

    exam, reference, sites = expert
    expert_file = write_steps(tmp_path / "expert.tchi", exam.views[0], exam.steps[0])
    half = _exam(coverage=0.5, seed=3)
    student_file = write_steps(tmp_path / "student.tchi", half.views[0], half.steps[0])
    viewer = RecordingViewer(
        [student_file, expert_file],
        recordings=tmp_path,
        port=free_port(),
        instructor_token=TOKEN,
        lighting="plain",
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
    finally:
        viewer.stop()
