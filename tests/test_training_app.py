"""Palpation training in a real browser (Debian's chromium) against a real viser server, and
``tchi-web train`` from the command line."""

import time

import numpy as np
import pytest
import sqlalchemy as sa
from webpage import SHOTS, app_on, free_port, input_for, open_page, unlock, wait_for

from tchi_web.app.training import TRAINING_PANELS, TRUTH_GREEN, WRONG_RED
from tchi_web.devices.recording import read_notes, read_recording
from tchi_web.devices.review import find_events
from tchi_web.training import open_store


@pytest.fixture(scope="module")
def trainer_app(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('store') / 'training.db'}"
    app = app_on("back.toml", device="sim", store=open_store(url), panels=TRAINING_PANELS)
    app.start()
    yield app
    app.stop()


def site_button(page, site):
    level, side = site.split(" ")
    row = page.locator("div.mantine-Flex-root", has=page.locator(f"label:text-is('{level}')"))
    return row.get_by_role("button", name=side, exact=True)


def test_a_student_trains_by_clicking_and_sees_feedback(browser, trainer_app):
    app = trainer_app
    trainer = app.trainer
    page = open_page(browser, app.url)
    input_for(page, "Name or ID").fill("alice", timeout=60000)
    page.get_by_role("button", name="Start").click(timeout=60000)
    wait_for(lambda: trainer.phase == "trial", timeout=30, what="the first trial running")
    page.get_by_text("find the stiffer region").wait_for(timeout=60000)
    first = trainer.session.trial
    assert first.difference == pytest.approx(0.6)  # obvious first
    assert app.station.scene.regions[0].name == first.site
    wait_for(lambda: app.station.devices[0].link.state is not None, what="the loop")
    site_button(page, first.site).click(timeout=60000)
    page.get_by_text(f"Correct: the region was at {first.site}").wait_for(timeout=60000)
    assert tuple(trainer.markers[first.site].color) == TRUTH_GREEN
    page.get_by_role("button", name="Next trial").click(timeout=60000)
    wait_for(lambda: trainer.phase == "trial", timeout=30, what="the second trial")
    second = trainer.session.trial
    wrong = next(s for s in trainer.markers if s != second.site)
    site_button(page, wrong).click(timeout=60000)
    page.get_by_text(f"Not {wrong}: the region was at {second.site}").wait_for(timeout=60000)
    assert tuple(trainer.markers[second.site].color) == TRUTH_GREEN
    assert tuple(trainer.markers[wrong].color) == WRONG_RED
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "training_feedback.png"), timeout=90000)
    assert trainer.phase == "feedback"  # it waits for the true site to be palpated, or Next
    # The student palpates the true site: the hand presses it, the trial moves on by itself.
    mark = app.station.scene.anatomy.sites[second.site]
    press = np.array(mark["skin"]) - 0.006 * np.array(mark["normal"])
    app.set_fingertip(0, press)
    wait_for(lambda: trainer.phase in ("waiting", "trial"), timeout=30, what="palpated: next")
    app.set_fingertip(0, np.array(mark["skin"]) + 0.03 * np.array(mark["normal"]))
    rows = trainer.store.sessions_of("alice")
    assert len(rows) == 1 and rows[0].trials == 2
    trials = trainer.store.trials_of(rows[0].id)
    assert [t.correct for t in trials] == [True, False] and trials[1].answer == wrong
    # the session's recording holds the trials and the answers, for the viewer's events
    notes = [(n["kind"], n.get("site")) for n in read_notes(app.station.recording)]
    assert notes[:4] == [
        ("trial", first.site),
        ("answer", first.site),
        ("trial", second.site),
        ("answer", wrong),
    ]
    events = find_events(read_recording(app.station.recording))
    assert [e.kind for e in events if e.kind in ("trial", "answer")][:4] == ["trial", "answer"] * 2
    page.get_by_role("button", name="Stop the session").click(timeout=60000)
    page.get_by_text("Session finished").wait_for(timeout=60000)
    page.get_by_text("Your results").wait_for(timeout=60000)
    assert app.station.scene.regions == []


def test_a_student_who_leaves_ends_the_session_with_what_was_answered(browser, trainer_app):
    trainer = trainer_app.trainer
    page = open_page(browser, trainer_app.url)
    input_for(page, "Name or ID").fill("carol", timeout=60000)
    page.get_by_role("button", name="Start").click(timeout=60000)
    wait_for(lambda: trainer.phase == "trial", timeout=30, what="carol's first trial")
    site_button(page, trainer.session.trial.site).click(timeout=60000)
    wait_for(lambda: trainer.phase == "feedback", timeout=30, what="the feedback")
    page.close()
    wait_for(lambda: trainer.phase == "finished", timeout=30, what="the session ended")
    (row,) = trainer.store.sessions_of("carol")
    assert row.finished is not None and row.trials == 1 and row.accuracy == 1.0
    assert row.weber is None  # one answer says nothing of a threshold
    assert trainer_app.station.scene.regions == []


def test_the_dashboard_is_for_instructors_and_draws_the_learning_curves(browser, trainer_app):
    app = trainer_app
    store = app.trainer.store
    from tchi_web.haptics.scene import load_scene
    from tchi_web.training import SimulatedStudent, run_course

    run_course(
        load_scene("back.toml"),
        SimulatedStudent(0.3, 0.15, sessions=3, perceive="ideal", seed=4),
        name="bob",
        store=store,
        seed=4,
    )
    from tchi_web.training.technique import FollowResult

    def follow(student, coverage, error, p50):  # a follow session's stored figures
        store.add_follow(FollowResult(
            student=student, case_name="06_healthy.toml", started=time.time(), duration_s=10.0,
            gain_n_per_m=100.0, pace="expert", guidance_share=0.5,
            technique={"force_p50_n": p50, "press_speed_m_s": 0.05, "near_sites_share": 0.9},
            comparison={"coverage": coverage, "force_error_relative": error},
        ))  # fmt: skip

    for coverage, error, p50 in ((0.4, 0.3, 2.0), (0.6, 0.2, 2.5), (0.9, 0.1, 3.0)):
        follow("bob", coverage, error, p50)
    for student, coverage in (("dora", 0.5), ("eve", 0.7)):
        follow(student, coverage, 0.25, 1.5)
    viewer = open_page(browser, app.url)
    viewer.get_by_text("Unlock the instructor role to see the class's results.").wait_for(
        timeout=60000
    )
    assert viewer.get_by_text("latest Weber").count() == 0
    site_button(viewer, "T6 left").click(timeout=60000)  # not this browser's session
    viewer.get_by_text("Only the browser that started the session").wait_for(timeout=60000)
    viewer.close()  # two live pages in one software-WebGL chromium slow each other down
    page = open_page(browser, app.url)
    unlock(page)
    page.get_by_text("latest Weber").wait_for(timeout=60000)
    assert page.get_by_role("cell", name="bob", exact=True).count() == 1
    page.locator("label:text-is('Student')").first.wait_for(timeout=30000)
    panel = next(p for p in app.panels[max(app.panels)] if type(p).__name__ == "DashboardPanel")
    panel.pick.value = "bob"
    wait_for(lambda: len(panel.curves["weber"].data[0]) == 5, what="bob's five sessions")
    weber = panel.curves["weber"].data[1]
    assert weber[-1] < weber[0]  # he learned
    # his technique over his sessions, and against the expert beside the class's median
    wait_for(lambda: len(panel.exam_curves["expert"].data[0]) == 3, what="bob's follow sessions")
    _, coverage, class_coverage, error = panel.exam_curves["expert"].data
    assert list(coverage) == pytest.approx([40, 60, 90]) and list(error) == pytest.approx(
        [30, 20, 10]
    )
    assert list(class_coverage) == pytest.approx([50, 60, 90])  # medians of 40/50/70, 60, 90
    technique = panel.exam_curves["technique"].data
    assert len(technique[0]) == 8  # five compliance sessions and three follow sessions
    assert list(technique[1][-3:]) == pytest.approx([2.0, 2.5, 3.0])

    def drawn_charts() -> int:  # charts with a sized canvas holding over 200 inked pixels
        inked = page.evaluate(
            """() => [...document.querySelectorAll('.uplot canvas')].map(c => {
                if (!c.width || !c.height) return 0;
                const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; })"""
        )
        return sum(1 for n in inked if n > 200)

    wait_for(lambda: drawn_charts() >= 5, timeout=60, what="five drawn uPlot charts")
    page.screenshot(path=str(SHOTS / "training_dashboard.png"), full_page=True, timeout=90000)
    with page.expect_download(timeout=60000) as download:
        page.get_by_role("button", name="Export CSV").click(timeout=60000)
    with open(download.value.path()) as f:
        text = f.read().splitlines()
    assert text[0].startswith("student,session") and all(r.startswith("bob,") for r in text[1:])
    page.get_by_role("button", name="Delete this student's records").click(timeout=60000)
    page.get_by_role("button", name="Delete bob").click(timeout=60000)
    wait_for(lambda: "bob" not in store.students(), what="bob deleted")


@pytest.mark.slow
def test_train_simulates_a_course_into_the_store(cli, tmp_path):
    url = f"sqlite:///{tmp_path / 'course.db'}"
    run = cli(
        "train",
        "--simulate-student",
        "weber=0.2,seed=3",
        "--sessions",
        "2",
        "--store",
        url,
        "--json",
    )
    assert run.rc == 0, run.err
    out = run.json()
    assert [s["kind"] for s in out["sessions"]] == ["test", "practice", "practice", "test"]
    assert all(0.05 < s["weber_fraction"] < 0.6 for s in out["sessions"])
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        n = conn.execute(sa.text("SELECT count(*) FROM trials")).scalar()
    assert n == sum(s["trials"] for s in out["sessions"])
    bad = cli("train", "--simulate-student", "weber=abc")
    assert bad.rc == 2 and "weber" in bad.err and len(bad.err.strip().splitlines()) == 1
    bad = cli("train", "--store", "nope://x", "--port", str(free_port()))
    assert bad.rc == 2 and "nope" in bad.err and "Traceback" not in bad.err
