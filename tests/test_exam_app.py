"""The diagnostic exam in a real browser (Debian's chromium) against a real viser server and its
servo process: the student presses a tender point (the patient reacts in the page, with a sound
and a line, and in the recording), marks findings, submits, and a practice reveals every finding;
the instructor's dashboard shows the course's pass standards."""

import numpy as np
import pytest
from webpage import SHOTS, app_on, input_for, open_page, unlock, wait_for

from tchi_web.app.exam import FOUND_GREEN, MISSED_ORANGE
from tchi_web.app.training import TRAINING_PANELS
from tchi_web.devices.recording import read_notes, write_steps
from tchi_web.training import open_store
from tchi_web.training.cases import load_case
from tchi_web.training.exam import ExamSession
from tchi_web.training.student import SimulatedStudent


@pytest.fixture(scope="module")
def exam_app(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('store') / 'training.db'}"
    case = load_case("08_l3_strain.toml")  # texture at L3 right, tender at L3 midline > 3.5 N
    store = open_store(url)
    expert = ExamSession(case.scene(), case, student="expert", keep_steps=True)
    SimulatedStudent(weber=0.2, exam_noise=0.0).examine(expert)  # the case's reference
    path = write_steps(
        tmp_path_factory.mktemp("expert") / "expert.tchi", expert.scene, *expert.steps
    )
    store.set_reference("08_l3_strain.toml", str(path), fingers=("tchi",), duration_s=17.0)
    app = app_on("back.toml", device="sim", store=store, panels=TRAINING_PANELS, case=case)
    app.start()
    yield app
    app.stop()


def choose(page, label, option):
    input_for(page, label).click(timeout=60000)
    page.get_by_role("option", name=option, exact=True).click(timeout=60000)


def test_an_exam_in_the_browser_the_patient_reacts_marks_submission_and_reveal(browser, exam_app):
    app = exam_app
    examiner = app.examiner
    page = open_page(browser, app.url)
    page.get_by_text("Diagnostic exam", exact=True).first.click(timeout=60000)  # its folder
    input_for(page, "Exam: name or ID").fill("carol", timeout=60000)
    page.get_by_role("button", name="Begin the exam").click(timeout=60000)
    wait_for(lambda: examiner.phase == "exam", timeout=30, what="the exam running")
    page.get_by_text("palpate the back, mark each finding", exact=False).wait_for(timeout=60000)
    exam = examiner.exam
    assert exam.case.title == "L3: a muscle strain"
    assert [f.kind for f in exam.case.findings] == ["texture", "tenderness"]
    # the servo process renders the case: the midline at L3 is tender above 3.5 N
    skin, normal = exam.unit_point("L3 midline")
    wait_for(lambda: app.station.devices[0].link.state is not None, what="the loop")
    app.set_fingertip(0, skin - 0.004 * normal)  # a light press: no reaction
    wait_for(
        lambda: (s := app.station.devices[0].link.state) and s.step.in_contact,
        timeout=30,
        what="the finger on the skin",
    )
    light = app.station.devices[0].link.metrics(exam.names)
    assert light.peak_near["L3 midline"] < 3.5 and examiner.reactions == []
    app.set_fingertip(0, skin - 0.03 * normal)  # pressed hard: above its threshold
    wait_for(lambda: examiner.reactions, timeout=30, what="the patient reacting")
    assert examiner.reactions[0].startswith("The patient winces: L3 midline pressed with")
    peak = app.station.devices[0].link.metrics(exam.names).peak_near["L3 midline"]
    assert peak > 3.5
    page.get_by_text("The patient winces: L3 midline", exact=False).wait_for(timeout=60000)
    audio = page.locator("audio[data-reaction]")
    audio.wait_for(state="attached", timeout=60000)
    assert audio.get_attribute("data-reaction") == "1", examiner.reactions  # one press, one
    src = audio.get_attribute("src")
    assert src.startswith("data:audio/wav;base64,")
    flash = page.evaluate(
        "() => { const r = window.__viserMutable.nodeRefFromName['/exam/reaction'];"
        " return r ? r.visible : null; }"
    )
    assert flash is True  # the red flash on the back
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "exam_reaction.png"), timeout=90000)
    app.set_fingertip(0, skin + 0.03 * normal)
    # marks: the tender point (right), and a texture change on the wrong side (a false mark)
    choose(page, "Segment", "L3")
    choose(page, "Side", "midline")
    choose(page, "Finding", "tenderness")
    page.get_by_role("button", name="Mark", exact=True).click(timeout=60000)
    wait_for(lambda: len(examiner.marks) == 1, what="the first mark")
    choose(page, "Side", "left")
    choose(page, "Finding", "texture")
    page.get_by_role("button", name="Mark", exact=True).click(timeout=60000)
    wait_for(lambda: len(examiner.marks) == 2, what="the second mark")
    page.get_by_text("Marked: tenderness at L3 midline; texture at L3 left").wait_for(timeout=60000)
    page.get_by_role("button", name="Submit").click(timeout=60000)
    wait_for(lambda: examiner.phase == "submitted", timeout=30, what="the submission")
    score = examiner.result.score
    assert score.sensitivity == 0.5  # the tender point found, the texture (right) missed
    assert score.specificity == pytest.approx(1 - 1 / 52)  # L3 left marked without a finding
    assert score.overpressures == 1
    assert score.peak_force_n >= peak - 1e-4  # the per-point peaks are kept to 0.1 mN
    page.get_by_text("Missed: texture at L3 right", exact=False).wait_for(timeout=60000)
    page.get_by_text("No finding at L3 left (texture marked)", exact=False).wait_for(timeout=60000)
    colours = sorted(tuple(n.color) for n in examiner.reveal if hasattr(n, "color"))
    assert FOUND_GREEN in colours and MISSED_ORANGE in colours
    page.screenshot(path=str(SHOTS / "exam_feedback.png"), timeout=90000)
    (stored,) = examiner.store.exams_of("carol")
    assert stored.sensitivity == 0.5 and stored.overpressures == 1
    # the exam's technique, and its recorded stretch against the case's reference
    assert stored.technique["peak_force_n"] == pytest.approx(score.peak_force_n, abs=1e-4)
    assert stored.technique["order"] == score.order
    wait_for(lambda: examiner.result.comparison, what="the comparison with the reference")
    (stored,) = examiner.store.exams_of("carol")
    c = stored.comparison
    assert c == examiner.result.comparison and c["expert_points"] == 54
    assert c["covered"] <= 2 and 0 < c["peak_ratio"]  # she pressed one segment-side, twice
    page.get_by_text("Against the expert: you pressed", exact=False).wait_for(timeout=60000)
    notes = [n["kind"] for n in read_notes(app.station.recording)]
    assert "reaction" in notes and notes.count("exam") == 2
    # the dashboard: the course's standards, carol's exam, not yet passed
    unlock(page)
    page.get_by_text("Somatic dysfunction: TART palpation", exact=False).first.wait_for(
        timeout=60000
    )
    dashboard = next(
        p for b in app.browsers.values() for p in b.panels if type(p).__name__ == "DashboardPanel"
    )
    wait_for(lambda: dashboard.pick.value == "carol" or "carol" in dashboard.pick.options,
             what="carol in the dashboard")  # fmt: skip
    carol = page.get_by_role("cell", name="carol", exact=True).first
    carol.wait_for(timeout=60000)
    carol.scroll_into_view_if_needed(timeout=60000)
    page.screenshot(path=str(SHOTS / "exam_dashboard.png"), timeout=90000)
    page.get_by_role("button", name="End the exam").click(timeout=60000)
    wait_for(lambda: examiner.phase == "idle", what="the exam ended")
    assert app.station.scene.findings == ()
    assert np.isfinite(stored.time_s) and stored.time_s > 0
