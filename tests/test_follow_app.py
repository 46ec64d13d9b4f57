"""Following an expert in a real browser (Debian's chromium) against a real viser server and its
servo process: a case's reference (a zero-noise simulated expert's recorded exam) drawn as a
ghost with its trail, the guidance rendered by the simulated device, its rendered share said."""

import numpy as np
import pytest
from webpage import SHOTS, app_on, input_for, open_page, wait_for

from tchi_web.app.training import TRAINING_PANELS
from tchi_web.devices.recording import read_notes, read_recording, write_steps
from tchi_web.training import open_store
from tchi_web.training.cases import load_case
from tchi_web.training.exam import ExamSession
from tchi_web.training.student import SimulatedStudent
from tchi_web.training.technique import Trace


@pytest.fixture(scope="module")
def follow_app(tmp_path_factory):
    folder = tmp_path_factory.mktemp("follow")
    case = load_case("06_healthy.toml")
    exam = ExamSession(case.scene(), case, student="expert", keep_steps=True)
    SimulatedStudent(weber=0.2, exam_noise=0.0).examine(exam)
    expert = write_steps(folder / "expert.tchi", exam.views[0], exam.steps[0])
    store = open_store(f"sqlite:///{folder / 'training.db'}")
    recording = read_recording(expert)
    store.set_reference(
        "06_healthy.toml", str(expert), fingers=("tchi",), duration_s=recording.duration_s
    )
    app = app_on("back.toml", device="sim", store=store, panels=TRAINING_PANELS)
    app.expert = expert
    app.start()
    yield app
    app.stop()


def _ghost_visible(page):
    return page.evaluate(
        "() => { const r = window.__viserMutable.nodeRefFromName['/follow/ghost0'];"
        " return r ? r.visible : null; }"
    )


def test_a_student_follows_the_expert_s_ghost_with_guidance(browser, follow_app):
    app = follow_app
    follower = app.follower
    assert follower.cases() == ("06_healthy.toml",)
    page = open_page(browser, app.url)
    page.get_by_text("Follow the expert", exact=True).first.click(timeout=60000)  # its folder
    input_for(page, "Follower (name or ID)").fill("ana", timeout=60000)
    panel = next(p for p in app.panels[max(app.panels)] if type(p).__name__ == "FollowPanel")
    wait_for(lambda: panel.student.value == "ana", what="the name at the server")
    page.get_by_role("button", name="Follow the expert").click(timeout=60000)
    # the click reaches the server through a software-rendered page: as patient as the clicks
    wait_for(lambda: follower.following, timeout=60, what="following")
    link = app.station.devices[0].link
    wait_for(lambda: (g := link.guidance()) and g["asked_ns"] > 0, timeout=30, what="guidance")
    wait_for(lambda: _ghost_visible(page), timeout=60, what="the ghost drawn")
    page.get_by_text("guidance rendered", exact=False).first.wait_for(timeout=60000)
    g = link.guidance()
    assert 0.0 <= g["rendered_ns"] <= g["asked_ns"] and 0.0 <= g["share"] <= 1.0
    assert g["clock_s"] > 0  # the ghost moves on the expert's clock
    trail = follower.trails[0].points
    assert trail.shape == (11, 2, 3)
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / "follow.png"), timeout=90000)
    since = follower._since_s
    page.get_by_role("button", name="Stop following").click(timeout=60000)
    wait_for(lambda: not follower.following, what="stopped")
    wait_for(lambda: link.guidance() is None, timeout=30, what="the guide gone from the loop")
    wait_for(lambda: _ghost_visible(page) is False, timeout=60, what="the ghost hidden")
    # the session is measured against the reference, shown and kept
    store = follower.store
    wait_for(lambda: follower.last is not None, what="the session measured")
    (row,) = wait_for(lambda: store.follows_of("ana", "06_healthy.toml"), what="the session kept")
    assert row.gain_n_per_m == 100.0 and 0.0 <= row.guidance_share <= 1.0
    assert row.comparison["expert_points"] == 54  # the expert pressed every segment-side
    rows = read_recording(app.station.recording).finger(0).data
    rows = rows[(rows["t"] >= since) & (rows["t"] <= since + row.duration_s + 1e-9)]  # its stretch
    force = np.linalg.norm(np.stack([rows["fr_x"], rows["fr_y"], rows["fr_z"]], 1), axis=1)
    pressed = np.stack([rows["proxy_x"], rows["proxy_y"], rows["proxy_z"]], 1)[
        rows["in_contact"].astype(bool) & (force >= 2.0)
    ]
    expert = Trace.from_rows(read_recording(follow_app.expert).finger(0).data).pressed_points()
    covered = sum(  # brute force: each expert point, any pressing row within 10 mm
        any(np.linalg.norm(p - q) < 0.010 for p in pressed) for q in expert
    )
    assert row.comparison["covered"] == covered
    page.get_by_text("Followed 06_healthy.toml", exact=False).first.wait_for(timeout=60000)
    page.get_by_text("Against the expert", exact=False).first.wait_for(timeout=60000)
    # her second session: the guidance has faded by a fifth
    page.get_by_role("button", name="Follow the expert").click(timeout=60000)
    wait_for(lambda: follower.following, what="following again")
    assert follower.session_gain_n_per_m == pytest.approx(80.0)
    wait_for(lambda: (g := link.guidance()) and g["asked_ns"] > 0, timeout=30, what="guided")
    page.get_by_role("button", name="Stop following").click(timeout=60000)
    wait_for(lambda: len(store.follows_of("ana")) == 2, what="the second session kept")
    assert store.follows_of("ana")[1].gain_n_per_m == pytest.approx(80.0)
    # "Feel the expert": the device leads the finger along the path, at the strongest gain
    page.get_by_role("button", name="Feel the expert").click(timeout=60000)
    wait_for(lambda: follower.following and follower.feel, what="feeling")
    assert follower.gain_now == 300.0 and follower.pace == "expert"
    wait_for(lambda: (g := link.guidance()) and g["asked_ns"] > 0, timeout=30, what="led")
    page.get_by_text("the device leads the finger", exact=False).first.wait_for(timeout=60000)
    page.get_by_role("button", name="Stop following").click(timeout=60000)
    wait_for(lambda: link.guidance() is None, timeout=30, what="the guide gone again")
    notes = [n["text"] for n in read_notes(app.station.recording) if n["kind"] == "follow"]
    assert [n.split(" the reference")[0] for n in notes] == ["following"] * 2 + ["feeling"]
    assert len(store.follows_of("ana")) == 2  # feeling the expert is not a session of hers
